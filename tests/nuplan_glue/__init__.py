"""Tests of ``nuplan_pidimt.nuplan``, the nuPlan devkit glue (planner, CLI, submission, tables); the folder is not
named ``nuplan`` so that it can never shadow the devkit's package."""
