"""Leaderboard submissions: ``planner=pidimt`` served by the devkit's submission planner (gRPC).

``nuplan run_submission_planner planner=pidimt`` runs the devkit's own
``nuplan/planning/script/run_submission_planner.py`` (config ``simulation/default_submission_planner``): a gRPC
server (``nuplan.submission.submission_planner.SubmissionPlanner``, service ``DetectionTracksChallenge``) on
``$SUBMISSION_CONTAINER_PORT`` (default 50051), maps from ``$NUPLAN_DATA_ROOT/maps`` at ``$NUPLAN_MAP_VERSION``.
The evaluation side is ``run_simulation planner=remote_planner``; ``ComputeTrajectory`` has a 1 s deadline. The
devkit's servicer rebuilds the planner from its config on every ``InitializePlanner`` (no scenario is passed),
so ``PiDiMTPlanner`` loads its checkpoint once per scenario, as in-process.

What this module adds around the devkit's script (``nuplan_pidimt.nuplan.cli`` calls it; nothing here imports
the devkit or protobuf at import time):

* **protobuf.** The devkit's generated ``challenge_pb2.py`` predates protobuf 4 and does not import with its
  C / upb back-ends ("Descriptors cannot be created directly"). :func:`protobuf_environment` selects the
  pure-Python back-end (``PROTOCOL_BUFFERS_PYTHON_IMPLEMENTATION=python``) for the scripts that load the
  challenge protocol (``run_submission_planner``; ``run_simulation`` with ``remote_planner``) and for nothing
  else, unless the variable is already set. A protobuf bound (3.20.x) is not used: tensorboard, which the
  devkit's training needs, requires protobuf >= 6.31 in its current releases.
* **start-up checks** (:func:`preflight_submission`, before the server starts): exactly one planner, every
  ``PiDiMTPlanner``'s settings, device and checkpoint (read and built), the map folder, the port, the challenge
  protocol importable. Each failure is one line naming the problem; the command exits 2 and no server starts.
  (The devkit's servicer would only build the planner at the first ``InitializePlanner``.)
* **clean shutdown** (:func:`clean_shutdown`): SIGTERM / SIGINT stop the gRPC server with a grace period for the
  request in flight; the script then returns normally (exit 0) instead of dying on the signal.

Positions travel as proto ``float`` (float32) in the returned trajectory (the history goes the other way as
pickles, at full precision): at UTM northings of several million metres a resolution of 0.25-0.5 m, so a remote
run does not score exactly as an in-process one (``docs/submission.md`` has the measured difference).
"""
from __future__ import annotations

import contextlib
import errno
import logging
import os
import signal
import socket
import warnings
from pathlib import Path
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence

logger = logging.getLogger(__name__)

SCRIPT = "run_submission_planner"
CONFIG_NAME = "default_submission_planner"
PROTOBUF_ENV = "PROTOCOL_BUFFERS_PYTHON_IMPLEMENTATION"
PORT_ENV = "SUBMISSION_CONTAINER_PORT"
DEFAULT_PORT = 50051  # the devkit's default (submission_planner.py)
DEFAULT_MAP_VERSION = "nuplan-maps-v1.0"  # the devkit's default $NUPLAN_MAP_VERSION
REMOTE_PLANNER = "remote_planner"
REMOTE_PLANNER_TARGET = "nuplan.planning.simulation.planner.remote_planner.RemotePlanner"
PIDIMT_TARGET = "nuplan_pidimt.nuplan.planner.PiDiMTPlanner"
SHUTDOWN_GRACE_S = 5.0  # [s] a request in flight may finish (ComputeTrajectory's deadline is 1 s)
INFO_FLAGS = ("--help", "-h", "--cfg", "-c", "--info", "--hydra-help")


def _override_key(override: str) -> str:
    return override.lstrip("+~").split("=", 1)[0]


def uses_challenge_protos(script: str, overrides: Sequence[str]) -> bool:
    """True when ``script`` with ``overrides`` loads ``nuplan.submission.challenge_pb2``: the submission planner,
    or a simulation whose planners include ``remote_planner``."""
    if script == SCRIPT:
        return True
    if script != "run_simulation":
        return False
    for o in overrides:
        key, _, value = o.lstrip("+~").partition("=")
        if (key == "planner" or key.startswith("planner.")) and (REMOTE_PLANNER in value or REMOTE_PLANNER in key
                                                                  or REMOTE_PLANNER_TARGET in value):
            return True
    return False


def protobuf_environment(script: str, overrides: Sequence[str], environ: Mapping[str, str]) -> Dict[str, str]:
    """Environment the command sets before anything imports protobuf: the pure-Python back-end when the
    challenge protocol is loaded (see the module docstring) and the variable is not set already; else nothing."""
    if uses_challenge_protos(script, overrides) and not environ.get(PROTOBUF_ENV):
        return {PROTOBUF_ENV: "python"}
    return {}


def submission_overrides(overrides: Sequence[str], environ: Mapping[str, str]) -> List[str]:
    """``overrides`` with the one value the devkit's config leaves open: ``output_dir`` (hydra's run folder and
    config dump) defaults to ``$NUPLAN_EXP_ROOT/submission_planner`` (``~/nuplan/exp`` without it)."""
    out = list(overrides)
    if not any(_override_key(o) == "output_dir" for o in out):
        root = environ.get("NUPLAN_EXP_ROOT") or str(Path.home() / "nuplan" / "exp")
        out.insert(0, f"output_dir={Path(root).expanduser() / 'submission_planner'}")  # before any --flag
    return out


def submission_port(environ: Mapping[str, str]) -> int:
    """The port the devkit's server binds (``$SUBMISSION_CONTAINER_PORT``, default 50051).

    :raises ValueError: not an integer in 1..65535."""
    text = environ.get(PORT_ENV, str(DEFAULT_PORT))
    try:
        port = int(text)
    except (TypeError, ValueError):
        raise ValueError(f"{PORT_ENV}={text!r} is not a port number") from None
    if not 0 < port < 65536:
        raise ValueError(f"{PORT_ENV}={port} is not a port number (1..65535)")
    return port


def port_problem(port: int) -> Optional[str]:
    """Why the server could not bind ``port`` on every interface (the devkit binds ``[::]:<port>``), or None."""
    for family, address in ((socket.AF_INET, ("", port)), (socket.AF_INET6, ("::", port))):
        try:
            skt = socket.socket(family, socket.SOCK_STREAM)
        except OSError:  # no IPv6 on this machine: the IPv4 check is the one that counts
            continue
        try:
            skt.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as a server would: TIME_WAIT is no conflict
            if family == socket.AF_INET6:
                skt.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            skt.bind(address)
        except OSError as e:
            if family == socket.AF_INET6 and e.errno in (errno.EAFNOSUPPORT, errno.EADDRNOTAVAIL):  # no IPv6
                continue
            return f"port {port} ({PORT_ENV}) cannot be bound: {e.strerror or e}"
        finally:
            skt.close()
    return None


def map_problem(environ: Mapping[str, str]) -> Optional[str]:
    """Why the devkit's server would not find its maps (``$NUPLAN_DATA_ROOT/maps/$NUPLAN_MAP_VERSION.json``), or
    None."""
    data_root = environ.get("NUPLAN_DATA_ROOT", "~/nuplan/dataset")
    maps = Path(data_root).expanduser() / "maps"
    version = environ.get("NUPLAN_MAP_VERSION", DEFAULT_MAP_VERSION)
    if not (maps / f"{version}.json").is_file():
        found = sorted(p.name for p in maps.glob("*.json")) if maps.is_dir() else []
        return (f"no map metadata {maps / (version + '.json')} (the submission planner reads its maps from "
                f"$NUPLAN_DATA_ROOT/maps with $NUPLAN_MAP_VERSION; found there: {found or 'nothing'})")
    return None


def protocol_problem() -> Optional[str]:
    """Why ``nuplan.submission.challenge_pb2`` does not import, or None."""
    try:
        import nuplan.submission.challenge_pb2  # noqa: F401
    except Exception as e:  # noqa: BLE001 - protobuf raises TypeError; anything else is reported as well
        try:
            from google.protobuf import __version__ as version
        except Exception:  # noqa: BLE001
            version = "?"
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        return (f"the devkit's challenge protocol does not import with protobuf {version} "
                f"({PROTOBUF_ENV}={os.environ.get(PROTOBUF_ENV, '')!r}): {first}; set {PROTOBUF_ENV}=python "
                f"before Python starts")
    return None


def _compose(config_dir: Path, overrides: Sequence[str]) -> Dict[str, Any]:
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    with warnings.catch_warnings():  # the devkit's config lacks `_self_`: hydra warns again when the script runs
        warnings.simplefilter("ignore", UserWarning)
        with initialize_config_dir(config_dir=str(config_dir), version_base=None):
            cfg = compose(CONFIG_NAME, overrides=[o for o in overrides if not o.startswith("-")])
    planners = cfg.get("planner")
    return OmegaConf.to_container(planners, resolve=True) if planners is not None else {}


def preflight_submission(overrides: Sequence[str], config_dir: Optional[Path],
                         environ: Optional[Mapping[str, str]] = None) -> Optional[str]:
    """Everything the devkit's server would fail on later, checked before it starts (see the module docstring).
    Returns the first problem (one line) or None. A config that does not compose is left to hydra to report."""
    from nuplan_pidimt.nuplan.planner import check_planner_setup

    env = os.environ if environ is None else environ
    if config_dir is not None:
        try:
            planners = _compose(config_dir, overrides)
        except Exception as e:  # noqa: BLE001 - a missing `planner=` is the common case: say so
            if not any(_override_key(o) == "planner" for o in overrides):
                return "no planner given (planner=pidimt or planner=pidimt_refine)"
            logger.debug("submission config does not compose: %s", e)
            return None  # hydra says what is wrong with the overrides when the script composes them
        if planners is not None:
            if len(planners) != 1:
                return (f"the submission planner serves exactly one planner; the config builds {len(planners)} "
                        f"({sorted(planners)})")
            for name, node in planners.items():
                if isinstance(node, dict) and node.get("_target_") == PIDIMT_TARGET:
                    kwargs = {k: v for k, v in node.items() if not k.startswith("_")}
                    try:
                        check_planner_setup(**kwargs)
                    except Exception as e:  # noqa: BLE001 - what initialize() would fail on, reported now
                        return f"planner.{name} cannot run ({type(e).__name__}): {e}"
    problem = map_problem(env)
    if problem is not None:
        return problem
    try:
        problem = port_problem(submission_port(env))
    except ValueError as e:
        problem = str(e)
    return problem if problem is not None else protocol_problem()


@contextlib.contextmanager
def clean_shutdown(grace_s: float = SHUTDOWN_GRACE_S) -> Iterator[None]:
    """While active, the devkit's ``SubmissionPlanner.serve`` stops its gRPC server on SIGTERM / SIGINT (the
    request in flight gets ``grace_s``) and returns, so the script ends normally instead of dying on the signal."""
    from nuplan.submission.submission_planner import SubmissionPlanner

    original = SubmissionPlanner.serve

    def serve(self: Any) -> None:
        def stop(signum: int, _frame: Any) -> None:
            logger.info("%s received: stopping the submission planner (grace %.1f s)",
                        signal.Signals(signum).name, grace_s)
            print(f"nuplan: {signal.Signals(signum).name} received, stopping the submission planner", flush=True)
            self.server.stop(grace_s)

        previous = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            original(self)
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)
        print("nuplan: submission planner stopped", flush=True)

    SubmissionPlanner.serve = serve  # type: ignore[method-assign]
    try:
        yield
    finally:
        SubmissionPlanner.serve = original  # type: ignore[method-assign]
