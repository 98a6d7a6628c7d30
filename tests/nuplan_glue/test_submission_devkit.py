"""Leaderboard submission end to end, with the devkit: ``submission/entrypoint.sh`` serves ``planner=pidimt`` as a
plain process on a free local port, ``nuplan run_simulation planner=remote_planner worker=sequential`` drives two
synthetic scenarios through it, and the result is compared with the same scenarios run in-process.

Checked: the remote simulations succeed; the CLS equals the in-process one within :data:`CLS_TOLERANCE` (the
returned trajectory travels as float32, see ``docs/submission.md`` for the measured difference); every step is
answered inside the devkit's 1 s deadline (measured on the client, ``submission/step_times.py``); SIGTERM stops
the server with exit code 0. A server given a bad checkpoint exits 2 and names it, before it opens its port.
The protobuf back-end: the devkit's ``challenge_pb2`` fails to import with protobuf >= 4 as installed, and works
through the ``nuplan`` command.

The processes run in subprocesses, so that the protobuf back-end is chosen by the command under test and not by
whatever this test process imported first.
"""
from __future__ import annotations

import glob
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

import pytest

pytest.importorskip("nuplan.planning.script")
pytest.importorskip("grpc")
pytest.importorskip("docker", reason="the devkit's remote_planner imports the docker package (pip install docker)")
pd = pytest.importorskip("pandas")

pytestmark = [pytest.mark.devkit, pytest.mark.slow]

REPO = Path(__file__).resolve().parents[2]
ENTRYPOINT = REPO / "submission" / "entrypoint.sh"
STEP_TIMES = REPO / "submission" / "step_times.py"
PY = "PROTOCOL_BUFFERS_PYTHON_IMPLEMENTATION"
# ComputeTrajectory's deadline (RemotePlanner.compute_trajectory_timeout, 1 s) and the rules' budget per step.
# PIDIMT_TEST_DEADLINE_S relaxes it on a machine too loaded to give the planner its CPU (then both the client's
# timeout and the check use it): a 2-core machine shared with a training run took 0.9 s per step in-process
DEADLINE_S = float(os.environ.get("PIDIMT_TEST_DEADLINE_S", "1.0"))
# |CLS remote - CLS in-process| per scenario. Measured on 8 synthetic val scenarios in all four cities
# (docs/submission.md): 0 to 0.029, all of it in ego_progress_along_expert_route (the float32 positions of the
# returned trajectory change what the LQR tracker drives; no multiplicative metric changed)
CLS_TOLERANCE = 0.05
REMOTE_PLANNER = ["planner=remote_planner"] + (
    [f"+planner.remote_planner.compute_trajectory_timeout={DEADLINE_S}"] if DEADLINE_S != 1.0 else [])
SERVER_START_S = 300.0  # [s] imports + checkpoint check + map factory, on a loaded 2-core machine
SCENARIOS = 2  # one per log (the first in which the ego moves): the first log is in Singapore (northing 1.4e5 m,
# float32 steps of 1.6 cm), the second in Boston (northing 4.7e6 m, float32 steps of 0.5 m)


def _env(**extra: str) -> Dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("NUPLAN_", "PIDIMT_", "SUBMISSION_"))}
    env.pop(PY, None)  # the command under test has to choose the back-end itself
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["OMP_NUM_THREADS"] = "1"
    env.update(extra)
    return env


def _free_port() -> int:
    skt = socket.socket()
    skt.bind(("127.0.0.1", 0))
    port = skt.getsockname()[1]
    skt.close()
    return port


def _listening(port: int) -> bool:
    with socket.socket() as skt:
        skt.settimeout(0.5)
        return skt.connect_ex(("127.0.0.1", port)) == 0


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> Dict:
    """A synthetic nuPlan-format val split (maps, logs, builder / filter configs) and the tokens of the first
    scenario of each of its first :data:`SCENARIOS` logs."""
    from nuplan_pidimt.synth.benchmark import generate_benchmark

    root = tmp_path_factory.mktemp("bench")
    split = generate_benchmark(str(root), 0, split_sizes={"val": 5}, workers=1)["val"]  # 4 in the first log
    first: Dict[str, str] = {}
    for log, token, scenario_type in split.scenarios:
        if scenario_type != "stationary_in_traffic":  # an ego that moves
            first.setdefault(log, token)
    tokens = list(first.values())[:SCENARIOS]
    assert len(tokens) == SCENARIOS, split.scenarios
    return {"root": root, "tokens": tokens}


def _simulate(bench: Dict, exp_root: Path, uid: str, planner: List[str], port: Optional[int] = None,
              scenarios: int = SCENARIOS) -> Dict:
    """``nuplan run_simulation`` (NR, sequential) on the first ``scenarios`` of ``bench``'s tokens; per-scenario
    scores and step times."""
    steps = exp_root / f"{uid}_steps.jsonl"
    root = bench["root"]
    tokens = ",".join(f"'{t}'" for t in bench["tokens"][:scenarios])
    args = [sys.executable, str(STEP_TIMES), str(steps), "scenario_builder=synth_val", "scenario_filter=synth_val",
            f"scenario_filter.scenario_tokens=[{tokens}]",
            "hydra.searchpath=[pkg://nuplan.planning.script.config.common,pkg://nuplan.planning.script.experiments,"
            f"file://{root / 'config'}]", "worker=sequential", "+simulation=closed_loop_nonreactive_agents",
            f"experiment_uid={uid}", *planner]
    env = _env(NUPLAN_DATA_ROOT=str(root), NUPLAN_MAPS_ROOT=str(root / "maps"), NUPLAN_EXP_ROOT=str(exp_root),
               NUPLAN_DATA_STORE="local")
    if port is not None:
        env["SUBMISSION_CONTAINER_PORT"] = str(port)
    r = subprocess.run(args, env=env, cwd=str(exp_root), capture_output=True, text=True, timeout=3600)
    assert r.returncode == 0, f"{uid} failed (exit {r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    parquets = glob.glob(str(exp_root / "**" / uid / "aggregator_metric" / "*.parquet"), recursive=True)
    assert len(parquets) == 1, parquets
    df = pd.read_parquet(parquets[0])
    runs = [json.loads(line) for line in steps.read_text().splitlines()]
    return {"scores": {row.scenario: float(row.score) for row in df.itertuples() if row.log_name is not None},
            "final": float(df[df["scenario"] == "final_score"]["score"].iloc[0]), "runs": runs, "stdout": r.stdout}


@pytest.fixture(scope="module")
def in_process(bench, tmp_path_factory) -> Dict:
    return _simulate(bench, tmp_path_factory.mktemp("exp_local"), "local",
                     ["planner=pidimt", "planner.pidimt.num_threads=1"])


def _start_server(tmp: Path, port: int, *overrides: str, **env: str) -> subprocess.Popen:
    log = (tmp / "server.log").open("w")
    planner = env.get("PIDIMT_PLANNER", "pidimt")
    return subprocess.Popen(["bash", str(ENTRYPOINT), f"planner.{planner}.num_threads=1", *overrides],
                            env=_env(NUPLAN_DATA_ROOT=str(tmp / "data"), SUBMISSION_CONTAINER_PORT=str(port),
                                     PIDIMT_OUTPUT_DIR=str(tmp / "out"), NUPLAN_EXP_ROOT=str(tmp / "exp"), **env),
                            cwd=str(tmp), stdout=log, stderr=subprocess.STDOUT, text=True)


def _wait_until_serving(proc: subprocess.Popen, port: int, log: Path) -> None:
    deadline = time.monotonic() + SERVER_START_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"the submission server exited ({proc.returncode}) before serving:\n{log.read_text()[-3000:]}")
        if _listening(port):
            return
        time.sleep(0.5)
    proc.kill()
    pytest.fail(f"the submission server did not open port {port} in {SERVER_START_S} s:\n{log.read_text()[-3000:]}")


def _stop(proc: subprocess.Popen, log: Path) -> int:
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail(f"the submission server ignored SIGTERM for 60 s:\n{log.read_text()[-3000:]}")
    return -1


def _assert_steps(runs: List[Dict], planner_name: str, scenarios: int, deadline_s: Optional[float]) -> None:
    assert len(runs) == scenarios and all(r["succeeded"] and r["planner"] == planner_name for r in runs), runs
    assert all(len(r["runtimes_s"]) > 100 for r in runs)  # 15 s scenarios at 10 Hz: every step was asked for
    if deadline_s is not None:
        worst = max(max(r["runtimes_s"]) for r in runs)
        assert worst < deadline_s, f"slowest step {worst:.3f} s"


def test_remote_planner_scores_as_in_process_within_float32_tolerance(bench, in_process, tmp_path):
    port = _free_port()
    # the entrypoint copies the maps as from /mnt/data, into the folder the server reads ($NUPLAN_DATA_ROOT/maps)
    server = _start_server(tmp_path, port, PIDIMT_MAPS_SOURCE=str(bench["root"] / "maps"))
    log = tmp_path / "server.log"
    try:
        _wait_until_serving(server, port, log)
        remote = _simulate(bench, tmp_path, "remote", REMOTE_PLANNER, port=port)
    finally:
        code = _stop(server, log) if server.poll() is None else server.returncode
    text = log.read_text()
    assert code == 0 and "submission planner stopped" in text, text[-3000:]
    assert text.count("Initialization request received") == SCENARIOS

    assert set(remote["scores"]) == set(in_process["scores"]) and len(remote["scores"]) == SCENARIOS
    for token, score in in_process["scores"].items():
        assert abs(remote["scores"][token] - score) <= CLS_TOLERANCE, (token, remote["scores"][token], score)
    assert abs(remote["final"] - in_process["final"]) <= CLS_TOLERANCE
    _assert_steps(remote["runs"], "RemotePlanner", SCENARIOS, DEADLINE_S)
    _assert_steps(in_process["runs"], "PiDiMTPlanner", SCENARIOS, None)  # in-process: no deadline


def test_refine_planner_is_served(bench, tmp_path):
    """``planner=pidimt_refine`` through the same path: one scenario, every step inside the deadline."""
    port = _free_port()
    server = _start_server(tmp_path, port, PIDIMT_PLANNER="pidimt_refine",
                           PIDIMT_MAPS_SOURCE=str(bench["root"] / "maps"))
    log = tmp_path / "server.log"
    try:
        _wait_until_serving(server, port, log)
        remote = _simulate(bench, tmp_path, "remote_refine", REMOTE_PLANNER, port=port, scenarios=1)
    finally:
        code = _stop(server, log) if server.poll() is None else server.returncode
    assert code == 0, log.read_text()[-3000:]
    _assert_steps(remote["runs"], "RemotePlanner", 1, DEADLINE_S)


@pytest.mark.parametrize("checkpoint", ["missing", "truncated"])
def test_bad_checkpoint_server_exits_with_the_reason(tmp_path, checkpoint):
    if checkpoint == "missing":
        path = tmp_path / "no_such_checkpoint.pt"
    else:
        from nuplan_pidimt.checkpoint import resolve_checkpoint_path

        path = tmp_path / "truncated.pt"
        path.write_bytes(resolve_checkpoint_path(None).read_bytes()[:4096])
    port = _free_port()
    server = _start_server(tmp_path, port, PIDIMT_CHECKPOINT=str(path))
    try:
        code = server.wait(timeout=300)
    finally:
        if server.poll() is None:
            server.kill()
    text = (tmp_path / "server.log").read_text()
    assert code == 2, text[-3000:]
    assert str(path) in text and "planner.pidimt cannot run" in text and "was not started" in text, text[-3000:]
    assert "Server started" not in text


def test_challenge_protocol_imports_through_the_nuplan_command():
    plain = subprocess.run([sys.executable, "-c", "import nuplan.submission.challenge_pb2"], env=_env(),
                           capture_output=True, text=True, timeout=300)
    import importlib.metadata as md

    if int(md.version("protobuf").split(".")[0]) >= 4:  # the incompatibility this package works around
        assert plain.returncode != 0 and "Descriptors cannot be created directly" in plain.stderr
    # `--help` imports the devkit's script, hence its gRPC servicer and challenge_pb2, and starts nothing
    r = subprocess.run([sys.executable, "-m", "nuplan_pidimt.nuplan.cli", "run_submission_planner", "planner=pidimt",
                        "--help"],
                       env=_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "nuplan_pidimt.nuplan.planner.PiDiMTPlanner" in r.stdout  # the composed config, printed by --help
