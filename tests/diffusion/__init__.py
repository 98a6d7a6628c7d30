"""Tests of ``nuplan_pidimt.diffusion``."""
