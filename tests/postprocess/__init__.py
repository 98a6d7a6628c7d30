"""Tests of ``nuplan_pidimt.postprocess``."""
