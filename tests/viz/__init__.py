"""Tests of ``nuplan_pidimt.viz``."""
