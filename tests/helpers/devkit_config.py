"""The devkit's simulation config composed as `nuplan run_simulation` composes it (its own config dir; the
pidimt search-path plugin adds ours). Imports the devkit when called: the tests that use it skip without one."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Optional, Sequence

_ENV = ("NUPLAN_DATA_ROOT", "NUPLAN_MAPS_ROOT", "NUPLAN_EXP_ROOT")


def compose_simulation(overrides: Sequence[str], env_root: Optional[Path] = None) -> Any:
    """``default_simulation`` with ``overrides``; the devkit's environment variables that are unset point at
    ``env_root`` (``/tmp`` when None) while composing and are unset again afterwards."""
    import nuplan.planning.script.run_simulation as devkit_run_simulation
    from hydra import compose, initialize_config_dir

    config_dir = str(Path(devkit_run_simulation.__file__).parent / "config" / "simulation")
    saved = {k: os.environ.get(k) for k in _ENV}
    for k, v in saved.items():
        if v is None:
            os.environ[k] = str(env_root or "/tmp")
    try:
        with initialize_config_dir(config_dir=config_dir, version_base=None):
            return compose("default_simulation", overrides=list(overrides))
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
