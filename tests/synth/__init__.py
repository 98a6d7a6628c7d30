"""Tests of ``nuplan_pidimt.synth``."""
