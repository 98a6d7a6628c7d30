"""Tests of ``nuplan_pidimt.refine``."""
