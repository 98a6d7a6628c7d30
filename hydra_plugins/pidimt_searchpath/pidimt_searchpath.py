"""Put nuplan_pidimt's configs on every hydra app's search path.

Hydra imports every module under the ``hydra_plugins`` namespace package and calls each
:class:`SearchPathPlugin`. This one appends, in this order:

1. the per-user split registry (``file://<registry>``, see :mod:`nuplan_pidimt.splits`; once it exists): the
   scenario filters that ``pidimt splits import`` registered (``scenario_filter=val14`` / ``test14_hard`` / ...);
2. ``pkg://nuplan_pidimt.config_pkg``, so the devkit's own ``nuplan/planning/script/run_simulation.py`` resolves
   ``planner=pidimt`` (``config_pkg/planner/pidimt.yaml``) with no ``hydra.searchpath`` override - in editable
   and wheel installs alike (the YAMLs are package data). It also holds the shipped Test14-random definition
   and the placeholders that make ``scenario_filter=val14`` fail, before an import, with the command to run.

Appending never shadows the devkit's own groups; the registry comes before the package so that a registered
filter replaces its placeholder. Importing this module registers the placeholders' OmegaConf resolver.
"""
from __future__ import annotations

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

PROVIDER = "nuplan_pidimt"
REGISTRY_PROVIDER = "nuplan_pidimt_splits"
CONFIG_PACKAGE = "pkg://nuplan_pidimt.config_pkg"

try:
    from nuplan_pidimt import splits as _splits

    _splits.register_resolver()
except ImportError:  # a hydra_plugins folder on the path without its package: keep the plugin harmless
    _splits = None


class PiDiMTSearchPathPlugin(SearchPathPlugin):
    """Appends the split registry and :data:`CONFIG_PACKAGE` (each once) to the config search path."""

    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        present = {getattr(e, "path", None) for e in search_path.get_path()}
        if _splits is not None:
            folder = _splits.registry_dir()
            registry = f"file://{folder}"
            if registry not in present and folder.is_dir():  # hydra warns about a missing folder
                search_path.append(provider=REGISTRY_PROVIDER, path=registry)
        if CONFIG_PACKAGE not in present:
            search_path.append(provider=PROVIDER, path=CONFIG_PACKAGE)
