"""Tests of ``nuplan_pidimt.physics``."""
