"""Tests of ``nuplan_pidimt.training``."""
