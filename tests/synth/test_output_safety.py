"""`pidimt synth` never deletes or overwrites a file it did not write (issue 14, item 1).

It lists what it wrote in ``OUT/pidimt-synth-manifest.json`` (written ahead of every file); a folder holding anything
else is refused (exit 2) unless ``--force``, and then only its own files are replaced; a rerun into its own (even
partial) output gives the same bytes; bad arguments and unwritable folders are one-line errors (exit 2); failed work
exits non-zero.
"""
from __future__ import annotations

import hashlib
import json
import os

import pytest

from nuplan_pidimt.synth import benchmark
from nuplan_pidimt.synth.benchmark import MANIFEST_NAME, OutputDirError, generate_benchmark
from nuplan_pidimt.synth.cli import main
from nuplan_pidimt.synth.scenarios import LogConfig

SMALL = LogConfig(duration_s=30.0, warmup_s=2.0, num_scenes=10)
TINY = dict(seed=1, split_sizes={"val": 2}, log_config=SMALL, workers=1)


def _tree(root) -> dict:
    """relative path -> sha256 of every file under ``root`` (links: their target, marked)."""
    out = {}
    for d, dirs, names in os.walk(root):
        for n in names + [x for x in dirs if os.path.islink(os.path.join(d, x))]:
            p = os.path.join(d, n)
            rel = os.path.relpath(p, root).replace(os.sep, "/")
            if os.path.islink(p):
                out[rel] = "link:" + os.readlink(p)
            else:
                with open(p, "rb") as f:
                    out[rel] = hashlib.sha256(f.read()).hexdigest()
    return out


def _nuplan_layout(root) -> dict:
    """A downloaded nuPlan data root (as in the issue) and a maps json of real maps; returns its tree."""
    (root / "nuplan-v1.1" / "splits" / "trainval").mkdir(parents=True)
    (root / "nuplan-v1.1" / "splits" / "trainval" / "a.db").write_text("x\n")
    (root / "maps").mkdir()
    (root / "maps" / "nuplan-maps-v1.0.json").write_text('{"real":"maps"}\n')
    return _tree(root)


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err


def test_issue_repro_is_refused_and_nothing_is_touched(tmp_path, capsys):
    d = tmp_path / "D"
    before = _nuplan_layout(d)
    assert main(["--out", str(d), "--logs", "1"]) == 2
    err = _one_line_error(capsys)
    assert "nuplan-v1.1/splits/trainval/a.db" in err and "maps/nuplan-maps-v1.0.json" in err and "--force" in err
    assert _tree(d) == before  # no manifest either: nothing written, nothing removed
    # --force writes beside other files, never over one: the maps json is in the way
    assert main(["--out", str(d), "--logs", "1", "--force"]) == 2
    err = _one_line_error(capsys)
    assert "maps/nuplan-maps-v1.0.json" in err and "a.db" not in err
    assert _tree(d) == before


def test_force_writes_beside_foreign_files_and_replaces_only_its_own(tmp_path):
    d = tmp_path / "D"
    _nuplan_layout(d)
    os.remove(d / "maps" / "nuplan-maps-v1.0.json")
    (d / "notes.txt").write_text("mine\n")
    (d / "nuplan-v1.1" / "splits" / "val").mkdir()
    (d / "nuplan-v1.1" / "splits" / "val" / "my_log.db").write_text("y\n")  # in a folder the generator writes
    foreign = _tree(d)
    with pytest.raises(OutputDirError, match="notes.txt"):
        generate_benchmark(str(d), **dict(TINY, split_sizes={"val": 2, "gen": 1}))
    generate_benchmark(str(d), force=True, **dict(TINY, split_sizes={"val": 2, "gen": 1}))
    assert (d / "maps_gen").is_dir() and (d / "nuplan-v1.1" / "splits" / "gen").is_dir()
    (d / "config" / "scenario_filter" / "my_filter.yaml").write_text("{}\n")  # inside a folder it made
    foreign = dict(foreign, **{"config/scenario_filter/my_filter.yaml": _tree(d)["config/scenario_filter/"
                                                                                  "my_filter.yaml"]})
    # again without the gen split: its own stale files go, every other file stays byte for byte
    generate_benchmark(str(d), force=True, **TINY)
    tree = _tree(d)
    assert {k: tree[k] for k in foreign} == foreign
    assert not (d / "maps_gen").exists() and not (d / "nuplan-v1.1" / "splits" / "gen").exists()
    assert not (d / "config" / "scenario_filter" / "synth_gen.yaml").exists()
    manifest = json.loads((d / MANIFEST_NAME).read_text())
    assert manifest["complete"] is True
    own = {k: v for k, v in tree.items() if k not in foreign and k != MANIFEST_NAME}
    assert manifest["files"] == own  # every file it wrote, with its sha256, and only those
    # folders that were there before are not its own (never removed); those it made are listed
    assert "maps" not in manifest["dirs"] and "nuplan-v1.1/splits/val" not in manifest["dirs"]
    assert "config/scenario_filter" in manifest["dirs"]
    # its own files are those of a fresh run into an empty folder
    generate_benchmark(str(tmp_path / "fresh"), **TINY)
    fresh = _tree(tmp_path / "fresh")
    assert fresh == dict(own, **{MANIFEST_NAME: fresh[MANIFEST_NAME]})
    assert json.loads((tmp_path / "fresh" / MANIFEST_NAME).read_text())["files"] == own


def test_rerun_into_own_output_gives_the_same_bytes(tmp_path, capsys):
    d = str(tmp_path / "D")
    args = ["--out", d, "--seed", "1", "--logs", "1", "--split-sizes", "val=1,test=1"]
    assert main(args) == 0
    first = _tree(d)
    assert MANIFEST_NAME in first
    assert main(args) == 0  # no --force needed: everything there is its own
    assert _tree(d) == first
    assert main(args[:-1] + ["val=1"]) == 0  # other sizes: its own stale files go
    assert not os.path.exists(os.path.join(d, "nuplan-v1.1", "splits", "test"))
    assert not os.path.exists(os.path.join(d, "config", "scenario_filter", "synth_test.yaml"))


def test_changed_own_file_and_links_are_not_overwritten(tmp_path, capsys):
    d = tmp_path / "D"
    generate_benchmark(str(d), **TINY)
    flt = d / "config" / "scenario_filter" / "synth_val.yaml"
    flt.write_text(flt.read_text() + "# edited by hand\n")
    before = _tree(d)
    with pytest.raises(OutputDirError, match="changed since"):
        generate_benchmark(str(d), **TINY)
    with pytest.raises(OutputDirError, match="synth_val.yaml"):
        generate_benchmark(str(d), force=True, **TINY)
    assert _tree(d) == before
    # a link into real data where the generator writes: never followed, not even with --force
    real = tmp_path / "real"
    (real / "splits" / "val").mkdir(parents=True)
    (real / "splits" / "val" / "real.db").write_text("r\n")
    e = tmp_path / "E"
    e.mkdir()
    os.symlink(real, e / "nuplan-v1.1")
    for force in (False, True):
        with pytest.raises(OutputDirError, match="nuplan-v1.1"):
            generate_benchmark(str(e), force=force, **TINY)
    assert _tree(real) == {"splits/val/real.db": hashlib.sha256(b"r\n").hexdigest()}
    # a log DB named like its own but not written by it; a manifest it did not write
    f = tmp_path / "F"
    (f / "nuplan-v1.1" / "splits" / "val").mkdir(parents=True)
    (f / "nuplan-v1.1" / "splits" / "val" / "synth_val_s1_0000.db").write_text("z\n")
    with pytest.raises(OutputDirError, match="synth_val_s1_0000.db"):
        generate_benchmark(str(f), force=True, **TINY)
    g = tmp_path / "G"
    g.mkdir()
    (g / MANIFEST_NAME).write_text('{"files": {"../x": null}}\n')
    with pytest.raises(OutputDirError, match="not a manifest written by pidimt synth"):
        generate_benchmark(str(g), force=True, **TINY)
    assert os.listdir(f / "nuplan-v1.1" / "splits" / "val") == ["synth_val_s1_0000.db"] and os.listdir(g) == [
        MANIFEST_NAME]


def test_older_output_without_manifest_is_refused_with_a_hint(tmp_path, capsys):
    d = tmp_path / "D"
    generate_benchmark(str(d), **TINY)
    os.remove(d / MANIFEST_NAME)
    assert main(["--out", str(d), "--split-sizes", "val=1"]) == 2
    assert "older pidimt synth" in _one_line_error(capsys)


def _interrupt_second_log(monkeypatch):
    real = benchmark._simulate_and_write
    calls = []

    def stop(job):
        calls.append(job)
        if len(calls) == 2:  # killed while writing the second log: a temporary file is left behind
            with open(job[5] + ".tmp", "wb") as f:
                f.write(b"half a db")
            raise KeyboardInterrupt
        return real(job)

    monkeypatch.setattr(benchmark, "_simulate_and_write", stop)


def test_interrupted_output_is_its_own_and_the_embedded_default_regenerates(tmp_path, monkeypatch):
    """The embedded default of `nuplan run_simulation` generates into a cache folder and, with no `.complete`
    marker there, generates again into the same folder: after an interrupted first try that must work."""
    from nuplan_pidimt import synth
    from nuplan_pidimt.nuplan import cli as nuplan_cli

    monkeypatch.setenv("NUPLAN_PIDIMT_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(synth, "generate_benchmark",
                        lambda out, seed, **kw: generate_benchmark(out, seed, split_sizes={"val": 2},
                                                                   log_config=SMALL, workers=1), raising=False)
    with monkeypatch.context() as m:
        _interrupt_second_log(m)
        with pytest.raises(KeyboardInterrupt):
            nuplan_cli.synthetic_benchmark(1)
    (partial,) = (tmp_path / "cache").iterdir()
    manifest = json.loads((partial / MANIFEST_NAME).read_text())
    assert manifest["complete"] is False and any(v is None for v in manifest["files"].values())
    assert any(p.name.endswith(".db.part.tmp") for p in partial.rglob("*"))
    root = nuplan_cli.synthetic_benchmark(1)
    assert root == partial and (root / ".complete").is_file()
    generate_benchmark(str(tmp_path / "fresh"), **TINY)
    tree = _tree(root)
    del tree[".complete"]  # the embedded default's own marker
    assert tree == _tree(tmp_path / "fresh")


def test_bad_arguments_and_unwritable_folders_are_one_line_errors(tmp_path, capsys, monkeypatch):
    out = tmp_path / "x"
    for args, msg in ((["--split-sizes", "train=0,val=0,test=0"], "nothing to write"),
                      (["--split-sizes", "train=0,val=0,test=0", "--logs", "1"], "nothing to write"),
                      (["--split-sizes", "gen=0"], "nothing to write"),
                      (["--seed", "-1"], "--seed must be >= 0")):
        assert main(["--out", str(out)] + args) == 2
        assert msg in _one_line_error(capsys)
        assert not out.exists()
    with pytest.raises(ValueError, match="nothing to write"):
        generate_benchmark(str(out), split_sizes={"train": 0, "val": 0, "test": 0})
    with pytest.raises(ValueError, match="seed"):
        generate_benchmark(str(out), seed=-1)
    a_file = tmp_path / "file"
    a_file.write_text("keep\n")
    assert main(["--out", str(a_file), "--split-sizes", "val=1"]) == 2
    assert "not a folder" in _one_line_error(capsys)
    assert main(["--out", str(a_file / "sub"), "--split-sizes", "val=1"]) == 2
    assert "cannot write" in _one_line_error(capsys)
    assert a_file.read_text() == "keep\n"
    # a folder it may not write into: refused before anything of its earlier output is removed
    d = tmp_path / "D"
    generate_benchmark(str(d), **TINY)
    before = _tree(d)

    def read_only(self, complete=False):
        raise PermissionError(13, "Permission denied", str(d / MANIFEST_NAME))

    with monkeypatch.context() as m:
        m.setattr(benchmark._OutputDir, "flush", read_only)
        assert main(["--out", str(d), "--split-sizes", "val=1"]) == 2
        assert "cannot write" in _one_line_error(capsys)
    assert _tree(d) == before


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root writes into read-only folders")
def test_read_only_folder(tmp_path, capsys):
    d = tmp_path / "ro"
    d.mkdir()
    d.chmod(0o555)
    try:
        assert main(["--out", str(d), "--split-sizes", "val=1"]) == 2
        assert "cannot write" in _one_line_error(capsys)
        assert main(["--out", str(d / "sub"), "--split-sizes", "val=1"]) == 2
        assert "cannot write" in _one_line_error(capsys)
    finally:
        d.chmod(0o755)


def test_failed_work_exits_non_zero(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(os, "cpu_count", lambda: 1)  # logs simulated in this process (patched functions apply)

    def disk_full(path, log):
        raise OSError(28, "No space left on device", path)

    with monkeypatch.context() as m:
        m.setattr(benchmark, "write_log_db", disk_full)
        assert main(["--out", str(tmp_path / "a"), "--logs", "1", "--split-sizes", "val=1"]) == 1
        assert "No space left on device" in _one_line_error(capsys)
    real = benchmark.simulate_log

    def no_tags(*args, **kwargs):
        log, extra, _ = real(*args, **kwargs)
        return log, extra, []

    with monkeypatch.context() as m:
        m.setattr(benchmark, "simulate_log", no_tags)
        assert main(["--out", str(tmp_path / "b"), "--logs", "1", "--split-sizes", "val=1"]) == 1
        assert "no scenario in split val" in capsys.readouterr().err
