"""Shared test set-up: the fixtures every test gets. Helpers several test files share are plain functions in
``tests/helpers`` (``from tests.helpers.<module> import ...``); no test file imports another."""
from __future__ import annotations

import pytest
import torch

# The town checks of tests/helpers/town_checks.py are collected as tests: their asserts get pytest's messages too.
pytest.register_assert_rewrite("tests.helpers")


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """One intra-op thread: on a shared 2-core machine, OpenMP spin-waiting under contention is ~10x slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
