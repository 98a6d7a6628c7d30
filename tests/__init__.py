"""The tests of nuplan_pidimt (``python -m pytest -q tests``), one folder per package; shared helpers in
``tests/helpers``, fixtures in ``tests/conftest.py``."""
