"""Sweeps and evaluations on a Dask cluster, and sweeps that survive faults.

A local cluster of two worker processes gives the same files, byte for byte, as an
in-process run, also when one worker is killed in the middle of the run; a driver killed
by SIGKILL leaves only whole, recorded chunks, and a truncated one is found by its
checksum and recomputed; a second sweep on a directory is refused; a full disk or an
unwritable directory is a one-line error with exit code 2; and the README's shell recipe
(`dask scheduler`, two `dask worker`, `biglide sweep --scheduler`) gives the in-process
result. The sweeps are small (the rigid plant on T2, a few dozen samples in chunks of a
few), so that the compilations (one per process) are most of the time.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import operator
import os
import pathlib
import re
import signal
import socket
import subprocess
import sys
import time

import distributed
import pandas as pd
import pytest

import biglide_jax as bj
from biglide_jax.cli import main
from biglide_jax.cli._eval import write_table
from biglide_jax.io._files import directory_lock, output_error, sha256_file, write_atomic
from biglide_jax.studies import _sweep
from biglide_jax.studies._dask import cluster_client, map_chunks
from biglide_jax.studies._eval import evaluate, parse_gain_table
from biglide_jax.studies._sweep import run_sweep

ROOT = pathlib.Path(__file__).resolve().parents[1]
CONTROLLER = "pid-joint"
CONFIG = dict(plant="rigid", trajectories=["T2"], chunk=4)
SAMPLES, SEED = 24, 3
CONFIG_TOML = 'plant = "rigid"\ntrajectories = ["T2"]\n'
# pid-joint gain rows around its default at omega = 10 rad/s (gp 235, gd 23.5, gi 784 on both axes)
EVAL_TABLE = pd.DataFrame({"gp": ["235", "150", "9", "400", "300"], "gd": ["23.5", "15", "3", "40", "30"],
                           "gi": ["784", "500", "10", "1500", "900"]})


def _env(**extra) -> dict:
    """The environment of a child process: this checkout first on the path, CPU only."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in [env.get("PYTHONPATH")] if p])
    env["JAX_PLATFORMS"] = "cpu"
    env.update(extra)
    return env


def _sweep_argv(out, cfg_file, *extra, samples=SAMPLES, chunk=CONFIG["chunk"]):
    return ["sweep", "--controller", CONTROLLER, "--samples", str(samples), "--seed", str(SEED),
            "--config", str(cfg_file), "--chunk", str(chunk), "--no-progress", "--out", str(out), *extra]


@pytest.fixture(scope="module")
def cfg_file(tmp_path_factory):
    f = tmp_path_factory.mktemp("cfg") / "sweep.toml"
    f.write_text(CONFIG_TOML)
    return f


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The in-process sweep: the bytes of its results.parquet and of its chunks."""
    out = tmp_path_factory.mktemp("reference")
    run_sweep(CONTROLLER, out, samples=SAMPLES, seed=SEED, config=CONFIG, progress=False)
    return dict(results=(out / "results.parquet").read_bytes(),
                chunks={f.name: f.read_bytes() for f in sorted((out / "chunks").glob("part-*.parquet"))})


@pytest.fixture(scope="module")
def cluster():
    """The local cluster of ``--workers 2`` (two worker processes of one thread each),
    started by the library's own function, and the line it prints."""
    lines = []
    with cluster_client(workers=2, say=lines.append) as client:
        yield client, lines


@pytest.fixture
def client(cluster):
    return cluster[0]


def _results(out) -> bytes:
    return (pathlib.Path(out) / "results.parquet").read_bytes()


# --- on a cluster ----------------------------------------------------------------------

def test_cluster_sweep_is_byte_identical(client, reference, tmp_path):
    res = run_sweep(CONTROLLER, tmp_path, samples=SAMPLES, seed=SEED, config=CONFIG, progress=False,
                    scheduler=client)
    assert _results(tmp_path) == reference["results"]
    assert {f.name: f.read_bytes() for f in sorted((tmp_path / "chunks").glob("part-*.parquet"))} \
        == reference["chunks"]
    assert res.attrs["rollouts"] == SAMPLES
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert sorted(manifest["chunks"]) == sorted(reference["chunks"])


@pytest.mark.slow  # 20 s; the cluster path (tasks, ordering, bytes) is checked by default on the sweep above
def test_cluster_eval_is_byte_identical(client, tmp_path):
    table = parse_gain_table(EVAL_TABLE, CONTROLLER)
    kw = dict(trajectories=("T2", "T3"), dms=(0.0, 0.4), plant="rigid")
    here = evaluate(CONTROLLER, table, **kw)
    there = evaluate(CONTROLLER, table, **kw, scheduler=client, chunk=3)  # 20 rollouts in 7 tasks
    for suffix in (".parquet", ".csv"):
        write_table(here, tmp_path / f"here{suffix}")
        write_table(there, tmp_path / f"there{suffix}")
        assert (tmp_path / f"here{suffix}").read_bytes() == (tmp_path / f"there{suffix}").read_bytes()
    assert there.attrs["rollouts"] == 20


def test_local_cluster_says_where_its_dashboard_is(cluster):
    client, lines = cluster
    assert len(lines) == 1 and re.fullmatch(r"dask: 2 worker\(s\), 2 thread\(s\) at tcp://\S+; "
                                            r"dashboard http://\S+/status", lines[0]), lines
    assert client.dashboard_link in lines[0]


def test_worker_in_float32_is_refused(client):
    """A worker whose JAX computes in float32 would give other numbers: the run stops.
    (The package imported first: importing it turns float64 on, as on a worker started
    without JAX_ENABLE_X64; with JAX_ENABLE_X64=0 the package leaves it off.)"""
    client.run(lambda: (__import__("biglide_jax"), __import__("jax").config.update("jax_enable_x64", False)))
    try:
        with pytest.raises(bj.ClusterError, match="computes in float32 and this process in float64"):
            list(map_chunks(client, operator.add, [(1, 2)], name="probe"))
    finally:
        client.run(lambda: __import__("jax").config.update("jax_enable_x64", True))
    assert list(map_chunks(client, operator.add, [(1, 2), (3, 4)], name="probe")) in ([(0, 3), (1, 7)],
                                                                                     [(1, 7), (0, 3)])


def test_worker_killed_mid_sweep_still_identical(client, reference, tmp_path):
    """One worker SIGKILLs itself while it runs a chunk (after writing down which); its
    nanny starts a new one, the scheduler gives the chunk to a live worker, and the files
    are the same."""
    client.wait_for_workers(2)
    victim = sorted(client.scheduler_info()["workers"])[0]
    marker = tmp_path / "killed-during"

    def arm(dask_worker, marker=str(marker)):  # defined here: pickled by value, not by module name
        import os as _os
        import signal as _signal
        import threading
        import time as _time

        def running():
            return [k for k, ts in list(dask_worker.state.tasks.items()) if ts.state == "executing"]

        def watch():
            while True:
                if running():
                    _time.sleep(0.02)
                    keys = running()
                    if keys:  # still in the middle of that chunk
                        with open(marker, "w") as f:
                            f.write(str(keys[0]))
                            f.flush()
                            _os.fsync(f.fileno())
                        _os.kill(_os.getpid(), _signal.SIGKILL)
                _time.sleep(0.005)

        threading.Thread(target=watch, daemon=True).start()

    client.run(arm, workers=[victim])
    out = tmp_path / "sweep"
    run_sweep(CONTROLLER, out, samples=SAMPLES, seed=SEED, config=CONFIG, progress=False, scheduler=client)
    assert marker.read_text().startswith("sweep-chunk-"), "the worker was not killed during a chunk"
    assert victim not in client.scheduler_info()["workers"]
    assert _results(out) == reference["results"]


@pytest.mark.slow
def test_local_cluster_from_the_command_line(reference, cfg_file, tmp_path, capsys):
    """``--workers 2`` starts (and stops) a local cluster of its own (slow: two more
    processes to start and compile in)."""
    assert main(_sweep_argv(tmp_path, cfg_file, "--workers", "2")) == 0
    assert _results(tmp_path) == reference["results"]
    err = capsys.readouterr().err
    assert re.search(r"dask: 2 worker\(s\), 2 thread\(s\) at tcp://\S+; dashboard http://\S+", err), err


# --- faults ----------------------------------------------------------------------------

# `biglide` (its main) with a thread that, once the run has recorded its first chunk (all
# its imports done), writes the Dask modules loaded to the file argv[1].
WATCHED_MAIN = """
import json, pathlib, sys, threading, time
from biglide_jax.cli import main
record, argv = pathlib.Path(sys.argv[1]), sys.argv[2:]
manifest = pathlib.Path(argv[argv.index("--out") + 1]) / "manifest.json"
def watch():
    while True:
        try:
            if json.loads(manifest.read_text())["chunks"]:
                break
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.01)
    loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("dask", "distributed"))
    record.write_text(json.dumps(loaded))
threading.Thread(target=watch, daemon=True).start()
sys.exit(main(argv))
"""


@pytest.fixture(scope="module")
def killed_driver(tmp_path_factory, cfg_file):
    """The sweep of ``reference`` in chunks of 2 samples, run by the command in a child
    process and SIGKILLed once it has recorded 3 chunks; while it runs, a second sweep on
    its directory is tried here."""
    out = tmp_path_factory.mktemp("killed")
    argv = _sweep_argv(out, cfg_file, chunk=2)
    modules = out.parent / f"{out.name}-modules.json"
    proc = subprocess.Popen([sys.executable, "-c", WATCHED_MAIN, str(modules), *argv], env=_env(), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        recorded = []
        deadline = time.monotonic() + 240
        while len(recorded) < 3 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
            with contextlib.suppress(OSError, ValueError, KeyError):
                recorded = json.loads((out / "manifest.json").read_text())["chunks"]
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            second = main(argv)
        running = proc.poll() is None
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    return dict(out=out, argv=argv, running=running, second=(second, err.getvalue()),
                modules=json.loads(modules.read_text()) if modules.exists() else None,
                recorded=sorted(json.loads((out / "manifest.json").read_text())["chunks"]))


def test_second_sweep_on_a_directory_is_refused(killed_driver):
    assert killed_driver["running"], "the first sweep finished before the second one was tried"
    code, err = killed_driver["second"]
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "is in use by another sweep (pid" in lines[0] and "sweep.lock" in lines[0], err


def test_driver_killed_then_truncated_chunk_is_recomputed(killed_driver, reference, capsys):
    """Only whole chunks are left, each recorded with its checksum; one truncated by hand is
    found and recomputed, and the result is that of the uninterrupted run (``reference``:
    the same sweep in chunks of 4, which gives the same bytes)."""
    out, argv = killed_driver["out"], killed_driver["argv"]
    n_total = SAMPLES // 2
    recorded = killed_driver["recorded"]
    assert 3 <= len(recorded) < n_total, recorded
    assert not (out / "results.parquet").exists()
    for name, rec in json.loads((out / "manifest.json").read_text())["chunks"].items():
        assert sha256_file(out / "chunks" / name) == rec["sha256"], name
    victim = out / "chunks" / recorded[1]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])
    # What a kill at the two other moments would leave: a chunk written but not yet
    # recorded (its record removed here), and a temporary file cut short.
    manifest = json.loads((out / "manifest.json").read_text())
    del manifest["chunks"][recorded[2]]
    (out / "manifest.json").write_text(json.dumps(manifest))
    (out / "chunks" / "part-000009.parquet.tmp").write_bytes(b"PAR1 cut")
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert f"do not match their checksum in the manifest (corrupt or truncated): {victim.name}; " \
           "recomputing them" in err, err
    assert "have no checksum in the manifest" in err and recorded[2] in err, err
    assert _results(out) == reference["results"]
    assert len(json.loads((out / "manifest.json").read_text())["chunks"]) == n_total
    assert not list((out / "chunks").glob("*.tmp"))


def test_full_disk_is_one_line_exit_2_and_keeps_finished_chunks(monkeypatch, reference, cfg_file,
                                                                tmp_path, capsys):
    real = _sweep.write_atomic

    def full_at_second_chunk(path, data):
        if pathlib.Path(path).name == "part-000001.parquet":
            raise output_error(path, OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)))
        return real(path, data)

    monkeypatch.setattr(_sweep, "write_atomic", full_at_second_chunk)
    argv = _sweep_argv(tmp_path, cfg_file, samples=8)
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"biglide sweep: error: cannot write {tmp_path}/chunks/part-000001.parquet: "
                               "No space left on device")
    assert "1 finished chunk(s) kept" in lines[0]
    assert sorted(json.loads((tmp_path / "manifest.json").read_text())["chunks"]) == ["part-000000.parquet"]
    monkeypatch.setattr(_sweep, "write_atomic", real)
    assert main(argv) == 0  # the space is back: it resumes from the kept chunk
    assert capsys.readouterr().err == ""
    whole = pd.read_parquet(io.BytesIO(reference["results"]))
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "results.parquet"),
                                  whole[whole["sample"] < 8].reset_index(drop=True), check_exact=True)


def test_unwritable_directory_is_one_line_exit_2(cfg_file, tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert main(_sweep_argv(blocker / "sweep", cfg_file)) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"biglide sweep: error: cannot write {blocker}/sweep"), lines
    gains = tmp_path / "g.csv"
    EVAL_TABLE.iloc[:1].to_csv(gains, index=False)
    assert main(["eval", "--controller", CONTROLLER, "--gains", str(gains), "--trajectories", "T2",
                 "--dm", "0", "--plant", "rigid", "--no-progress", "--out", str(blocker / "e.csv")]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"biglide eval: error: cannot write {blocker}/e.csv"), lines


def test_atomic_write_and_lock(tmp_path):
    """A failed write leaves the old file whole and no temporary file; the lock is exclusive
    within a process too, and free again once released."""
    target = tmp_path / "f.bin"
    write_atomic(target, b"old")
    with pytest.raises(bj.OutputError, match=re.escape(f"cannot write {tmp_path / 'nodir' / 'f.bin'}")):
        write_atomic(tmp_path / "nodir" / "f.bin", b"new")
    assert target.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["f.bin"]
    with directory_lock(tmp_path, "sweep"):
        with pytest.raises(bj.ConfigError, match=f"in use by another sweep \\(pid {os.getpid()}\\)"):
            with directory_lock(tmp_path, "sweep"):
                pass
    with directory_lock(tmp_path, "sweep"):
        pass


# --- the command line and the imports --------------------------------------------------

def test_cluster_options_are_exclusive_and_checked(cfg_file, tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(_sweep_argv(tmp_path, cfg_file, "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"))
    assert info.value.code == 2 and "not allowed with argument" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(_sweep_argv(tmp_path, cfg_file, "--workers", "0"))
    assert "must be at least 1" in capsys.readouterr().err
    with pytest.raises(bj.ConfigError, match="exclude each other"):
        run_sweep(CONTROLLER, tmp_path, samples=1, scheduler="tcp://127.0.0.1:1", workers=2)
    with pytest.raises(SystemExit):
        main(["sweep", "--help"])
    text = capsys.readouterr().out
    assert "--scheduler ADDRESS" in text and "--workers N" in text and "dask worker ADDRESS" in text


def test_in_process_run_imports_no_dask(killed_driver):
    """The command without --scheduler/--workers (the killed driver, seen in mid-run)."""
    assert killed_driver["modules"] == []


# --- the README's recipe ---------------------------------------------------------------

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def readme_recipe() -> list[str]:
    """The shell lines of the README's cluster recipe (the block after its marker)."""
    text = (ROOT / "README.md").read_text()
    block = text.split("<!-- recipe: tests/test_dask.py -->", 1)[1].split("```bash\n", 1)[1].split("```", 1)[0]
    return [ln for ln in block.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]


@pytest.mark.slow
def test_readme_cluster_recipe(tmp_path):
    """`dask scheduler`, two `dask worker` and `biglide sweep --scheduler` run as a user types
    them (on free ports), against the same sweep in this process."""
    port, dash = _free_port(), _free_port()
    lines = [ln.replace("8786", str(port)).replace("8787", str(dash)) for ln in readme_recipe()]
    assert [ln.split()[:2] for ln in lines] == [["dask", "scheduler"], ["dask", "worker"], ["dask", "worker"],
                                                ["biglide", "sweep"]]
    bindir = pathlib.Path(sys.executable).parent
    env = _env(PATH=f"{bindir}{os.pathsep}{os.environ.get('PATH', '')}")
    background = []
    try:
        for line in lines[:-1]:
            assert line.endswith("&")
            background.append(subprocess.Popen(["bash", "-c", "exec " + line.rstrip("&").strip()], env=env,
                                               cwd=tmp_path, stdout=subprocess.DEVNULL,
                                               stderr=subprocess.DEVNULL, start_new_session=True))
        sweep = subprocess.run(["bash", "-c", lines[-1]], env=env, cwd=tmp_path, capture_output=True,
                               text=True, timeout=400)
    finally:
        for p in background:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
        for p in background:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
    assert sweep.returncode == 0, sweep.stderr
    assert f"dashboard http://127.0.0.1:{dash}/status" in sweep.stderr
    argv = lines[-1].split()[1:]
    out = argv[argv.index("--out") + 1]
    i = argv.index("--scheduler")
    assert main([*argv[:i], *argv[i + 2:argv.index("--out")], "--no-progress", "--out", str(tmp_path / "here")]) == 0
    assert (tmp_path / out / "results.parquet").read_bytes() == (tmp_path / "here" / "results.parquet").read_bytes()
