"""Hydra configs shipped with the package (package data), put on hydra's search path by
``hydra_plugins/pidimt_searchpath``. The repository-level ``config/*/*.yaml`` are links to these files.

Groups: ``planner/`` (``planner=pidimt``, ...), matching the devkit's simulation config groups, each file the shared
run-time base ``planner_base/pidimt.yaml`` (through a defaults entry) plus what that planner changes.
"""
