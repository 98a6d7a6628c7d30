"""Leaderboard submission without the devkit: the protobuf environment rule, start-up checks that need no devkit
(port, maps, output folder), the entrypoint as a plain process (with a stand-in ``nuplan`` command), the image
recipe. The end-to-end test with the devkit is tests/nuplan_glue/test_submission_devkit.py."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from nuplan_pidimt.nuplan import cli, submission

REPO = Path(__file__).resolve().parents[2]
ENTRYPOINT = REPO / "submission" / "entrypoint.sh"
DOCKERFILE = REPO / "submission" / "Dockerfile"
PY = "PROTOCOL_BUFFERS_PYTHON_IMPLEMENTATION"


@pytest.mark.parametrize("script, overrides, expected", [
    ("run_submission_planner", ["planner=pidimt"], True),
    ("run_submission_planner", [], True),
    ("run_simulation", ["planner=remote_planner"], True),
    ("run_simulation", ["planner=[pidimt,remote_planner]"], True),
    ("run_simulation", ["+planner=remote_planner"], True),
    ("run_simulation", ["planner.remote_planner.compute_trajectory_timeout=2"], True),
    ("run_simulation", ["planner=pidimt", "worker=sequential"], False),
    ("run_simulation", [], False),
    ("run_training", ["planner=remote_planner"], False),
    ("run_nuboard", [], False),
])
def test_protobuf_backend_only_where_the_challenge_protocol_is_loaded(script, overrides, expected):
    env = submission.protobuf_environment(script, overrides, {})
    assert env == ({PY: "python"} if expected else {})
    assert submission.uses_challenge_protos(script, overrides) is expected


def test_protobuf_backend_set_by_the_user_is_kept():
    assert submission.protobuf_environment("run_submission_planner", [], {PY: "upb"}) == {}
    assert submission.protobuf_environment("run_submission_planner", [], {PY: ""}) == {PY: "python"}


def test_output_dir_defaults_under_the_experiment_root(tmp_path):
    out = submission.submission_overrides(["planner=pidimt"], {"NUPLAN_EXP_ROOT": str(tmp_path)})
    assert out == [f"output_dir={tmp_path / 'submission_planner'}", "planner=pidimt"]
    given = ["planner=pidimt", "output_dir=/x"]
    assert submission.submission_overrides(given, {"NUPLAN_EXP_ROOT": str(tmp_path)}) == given


def test_port_from_the_environment():
    assert submission.submission_port({}) == 50051
    assert submission.submission_port({"SUBMISSION_CONTAINER_PORT": "50123"}) == 50123
    for bad in ("http", "0", "70000", "5.5"):
        with pytest.raises(ValueError, match="SUBMISSION_CONTAINER_PORT"):
            submission.submission_port({"SUBMISSION_CONTAINER_PORT": bad})


def test_a_port_in_use_is_reported():
    skt = socket.socket()
    skt.bind(("127.0.0.1", 0))
    skt.listen()
    port = skt.getsockname()[1]
    try:
        problem = submission.port_problem(port)
        assert problem is not None and f"port {port}" in problem
    finally:
        skt.close()
    assert submission.port_problem(port) is None


def test_maps_are_looked_up_where_the_server_reads_them(tmp_path):
    problem = submission.map_problem({"NUPLAN_DATA_ROOT": str(tmp_path)})
    assert problem is not None and str(tmp_path / "maps" / "nuplan-maps-v1.0.json") in problem
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / "other.json").write_text("{}")
    assert "other.json" in submission.map_problem({"NUPLAN_DATA_ROOT": str(tmp_path)})
    assert submission.map_problem({"NUPLAN_DATA_ROOT": str(tmp_path), "NUPLAN_MAP_VERSION": "other"}) is None


def test_submission_planner_without_the_devkit_says_so(monkeypatch, capsys):
    monkeypatch.setenv(PY, "python")  # main() would set it for this process otherwise
    for name in [m for m in sys.modules if m == "nuplan" or m.startswith("nuplan.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "nuplan", None)  # import nuplan -> ImportError
    assert cli.main(["run_submission_planner", "planner=pidimt"]) == 2
    assert "nuplan-devkit is not installed" in capsys.readouterr().err


# --- the entrypoint as a plain process, with a stand-in `nuplan` that prints its arguments ----------------------
@pytest.fixture
def fake_nuplan(tmp_path) -> Path:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    stub = bin_dir / "nuplan"
    stub.write_text('#!/usr/bin/env bash\nprintf "%s\\n" "$@"\n')
    stub.chmod(0o755)
    return bin_dir


def _entrypoint(env_extra, args=(), bin_dir=None):
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PIDIMT_", "NUPLAN_"))}
    if bin_dir is not None:
        env["PATH"] = f"{bin_dir}{os.pathsep}{env.get('PATH', '')}"
    env.update(env_extra)
    return subprocess.run(["bash", str(ENTRYPOINT), *args], env=env, capture_output=True, text=True, timeout=60)


def test_entrypoint_copies_the_maps_and_serves_pidimt(tmp_path, fake_nuplan):
    source = tmp_path / "mnt" / "maps"
    (source / "us-nv-las-vegas-strip").mkdir(parents=True)
    (source / "nuplan-maps-v1.0.json").write_text("{}")
    (source / "us-nv-las-vegas-strip" / "map.gpkg").write_text("x")
    root = tmp_path / "data"
    r = _entrypoint({"NUPLAN_DATA_ROOT": str(root), "PIDIMT_MAPS_SOURCE": str(source),
                     "PIDIMT_OUTPUT_DIR": str(tmp_path / "out")}, ["planner.pidimt.num_threads=1"], fake_nuplan)
    assert r.returncode == 0, r.stderr
    assert (root / "maps" / "nuplan-maps-v1.0.json").is_file()
    assert (root / "maps" / "us-nv-las-vegas-strip" / "map.gpkg").is_file()
    args = [line for line in r.stdout.splitlines() if not line.startswith("entrypoint:")]
    assert args == ["run_submission_planner", "planner=pidimt", f"output_dir={tmp_path / 'out'}",
                    "planner.pidimt.num_threads=1"]


def test_entrypoint_planner_and_checkpoint_choice(tmp_path, fake_nuplan):
    r = _entrypoint({"NUPLAN_DATA_ROOT": str(tmp_path), "PIDIMT_PLANNER": "pidimt_refine",
                     "PIDIMT_CHECKPOINT": "/opt/ckpt.pt", "PIDIMT_MAPS_SOURCE": ""}, [], fake_nuplan)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert "planner=pidimt_refine" in lines and "planner.pidimt_refine.checkpoint_path=/opt/ckpt.pt" in lines
    assert not (tmp_path / "maps").exists()  # no /mnt/data here: nothing copied


@pytest.mark.parametrize("env, reason", [
    ({"PIDIMT_PLANNER": "simple_planner"}, "PIDIMT_PLANNER=simple_planner"),
    ({"NUPLAN_DATA_ROOT": ""}, "NUPLAN_DATA_ROOT is not set"),
    ({"PIDIMT_MAPS_SOURCE": "/nonexistent/maps"}, "PIDIMT_MAPS_SOURCE=/nonexistent/maps is not a folder"),
])
def test_entrypoint_refuses_bad_settings(tmp_path, fake_nuplan, env, reason):
    r = _entrypoint({"NUPLAN_DATA_ROOT": str(tmp_path), **env}, [], fake_nuplan)
    assert r.returncode == 2 and reason in r.stderr
    assert "run_submission_planner" not in r.stdout


def test_image_recipe():
    text = DOCKERFILE.read_text()
    assert text.count("FROM ") >= 2 and "nvidia/cuda:" in text and "-runtime-" in text
    assert "[nuplan]" in text and "pip install --no-deps -e /nuplan_devkit" in text
    assert "pip wheel" in text and "torch==" in text
    assert 'CMD ["/opt/pidimt/entrypoint.sh"]' in text
    assert "COPY submission/entrypoint.sh /opt/pidimt/entrypoint.sh" in text
    assert "/mnt/data/nuplan-v1.1/maps" in ENTRYPOINT.read_text()  # the devkit entrypoint's map copy
    # every path the image copies from the context passes its ignore file (the rest stays out of the context)
    allowed = [line[1:] for line in (REPO / "submission" / "Dockerfile.dockerignore").read_text().split()
               if line.startswith("!")]
    sources = [line.split()[1:-1] for line in text.splitlines() if line.startswith("COPY ") and "--from" not in line]
    assert sources
    for group in sources:
        for path in group:
            assert path in allowed and (REPO / path).exists(), path
    # the checkpoint is baked in through the wheel: shipped checkpoints are package data
    pyproject = (REPO / "pyproject.toml").read_text()
    assert '"nuplan_pidimt.checkpoints" = ["*.pt"]' in pyproject
    assert list((REPO / "nuplan_pidimt" / "checkpoints").glob("*.pt"))


def test_nuplan_extra_declares_what_the_remote_path_imports():
    pyproject = (REPO / "pyproject.toml").read_text()
    extra = pyproject.split("nuplan = [", 1)[1].split("]\n", 1)[0]
    for package in ('"grpcio', '"docker', '"protobuf'):
        assert package in extra, package
