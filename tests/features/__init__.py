"""Tests of ``nuplan_pidimt.features``."""
