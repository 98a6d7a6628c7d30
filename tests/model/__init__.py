"""Tests of ``nuplan_pidimt.model``."""
