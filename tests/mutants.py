"""Mutation check: deliberate bugs, each of which the default test suite must catch.

Each mutant replaces one exact snippet of the package's source (the script stops with an
error if the snippet is not found exactly once, so a mutant cannot silently go stale) in
a copy of the repository in a temporary directory; the working tree is never edited.
The copy's suite is then run: first the test files most likely to catch the mutant
(``-x``, stopping at the first failure), and only if those pass, the whole default suite.
A mutant is *caught* when a run fails; the script prints one line per mutant and exits
non-zero if any was missed. The unmutated copy's first files are run once first (they
must pass, or a "caught" would mean nothing).

    python tests/mutants.py            # every mutant
    python tests/mutants.py --list     # the list
    python tests/mutants.py NAME ...   # some of them

Not part of the default run: pytest collects ``test_*.py`` files only.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
COPIED = ("biglide_jax", "tests", "benchmarks", "pyproject.toml")


@dataclasses.dataclass(frozen=True)
class Mutant:
    name: str
    what: str
    path: str  # relative to the repository root
    old: str
    new: str
    first: tuple  # test files (or node ids) run first


MUTANTS = (
    Mutant("N-sign", "a flipped sign in N (the velocity term of the first actuator)",
           "biglide_jax/model/_dynamics.py",
           "return (L.m11, f1, L.m21, f2), (L.c1 * v + p, L.c2 * v - p)",
           "return (L.m11, f1, L.m21, f2), (-L.c1 * v + p, L.c2 * v - p)",
           ("tests/test_reference_loops.py",)),
    Mutant("table-axes", "k_x and k_y swapped in the gain table parser",
           "biglide_jax/studies/_eval.py",
           'col = k if k in cols else f"{k}_{a}"',
           'col = k if k in cols else f"{k}_{AXES[1 - j]}"',
           ("tests/test_batch.py::test_eval_equals_simulate",)),
    Mutant("motor-is-link", "the link pose used where the motor measurement should be",
           "biglide_jax/plants/_elastic.py",
           'if self.measurement in ("link", "both"):',
           'if self.measurement in ("link", "both", "motor"):',
           ("tests/test_reference_loops.py",)),
    Mutant("quantum-step", "a wrong quantisation step (twice the quantum)",
           "biglide_jax/plants/_sensed.py",
           "jnp.round(v / safe) * quantum",
           "jnp.round(v / (2.0 * safe)) * (2.0 * quantum)",
           ("tests/test_sensor_loop.py",)),
    Mutant("capacity-bound", "the capacity search returns its upper bound, one step too far",
           "biglide_jax/studies/_capacity.py",
           "cap = np.where(ends[n:], dm_max, lo)",
           "cap = np.where(ends[n:], dm_max, hi)",
           ("tests/test_capacity_claims.py",)),
    Mutant("friction-velocity", "the friction law fed the link-side joint velocity, not the cart's",
           "biglide_jax/plants/_elastic.py",
           'ddqa = each(lambda a, v: (a - law(k["friction"], v, a)) * k["ima"], applied, dqa)',
           'ddqa = each(lambda a, v: (a - law(k["friction"], v, a)) * k["ima"], applied, dq)',
           ("tests/test_reference_loops.py",)),
    Mutant("zoh-instant", "the sampled controller given the reference one sample late",
           "biglide_jax/sim/_closedloop.py",
           "ref, F, dc = loop.outputs(k, t0, rows(x), rows(c))",
           "ref, F, dc = loop.outputs(k, t0 + h, rows(x), rows(c))",
           ("tests/test_reference_loops.py",)),
    Mutant("zoh-euler", "the sampled controller's integrator advanced by half a sample",
           "biglide_jax/sim/_closedloop.py",
           "c1 = c + h * stack_rows(dc) if dc else c",
           "c1 = c + 0.5 * h * stack_rows(dc) if dc else c",
           ("tests/test_reference_loops.py",)),
    Mutant("iae-signed", "the IAE integrand without the absolute value on x",
           "biglide_jax/sim/_closedloop.py",
           "return (jnp.abs(P_ref[0] - P[0]), jnp.abs(P_ref[1] - P[1])",
           "return ((P_ref[0] - P[0]), jnp.abs(P_ref[1] - P[1])",
           ("tests/test_reference_loops.py",)),
    Mutant("pid-poles", "the PID design poles from a polynomial with gp and gd swapped",
           "biglide_jax/controllers/_pid.py",
           "float(gains.gd[i]), float(gains.gp[i])",
           "float(gains.gp[i]), float(gains.gd[i])",
           ("tests/test_poles.py",)),
    Mutant("eig-plant-only", "linearised_eigenvalues drops the controller's states",
           "biglide_jax/sim/_closedloop.py",
           "return jnp.linalg.eigvals(A), flag",
           "return jnp.linalg.eigvals(A[:n, :n]), flag",
           ("tests/test_poles.py",)),
    Mutant("noise-shared", "one noise draw shared by every measured coordinate",
           "biglide_jax/plants/_sensed.py",
           "for v, n_ in zip(m.P + m.q, n)]",
           "for v, n_ in zip(m.P + m.q, (n[0],) * 4)]",
           ("tests/test_sensor_loop.py",)),
    Mutant("eval-payloads", "batch evaluation pairs the payloads by trajectory index",
           "biglide_jax/studies/_eval.py",
           "plants = make_plants(task.params, task.plant, np.asarray(task.dms, dtype=float)[np.asarray(di)],",
           "plants = make_plants(task.params, task.plant, np.asarray(task.dms, dtype=float)[np.asarray(ti)],",
           ("tests/test_batch.py::test_eval_equals_simulate",)),
    Mutant("claims-pid-overshoot", "the PID overshoot claim compared without its factor of two",
           "biglide_jax/studies/_reproduce.py",
           "pid_ov > 2 * other_ov",
           "pid_ov > other_ov",
           ("tests/test_capacity_claims.py",)),
    Mutant("checksum-unread", "a resumed sweep trusts every recorded chunk file without its checksum",
           "biglide_jax/studies/_sweep.py",
           'if (isinstance(rec, dict) and f.stat().st_size == rec.get("bytes")\n'
           '                    and sha256_file(f) == rec.get("sha256")):',
           "if isinstance(rec, dict):",
           ("tests/test_dask.py::test_driver_killed_then_truncated_chunk_is_recomputed",)),
    Mutant("lock-shared", "the lock of a sweep's directory taken shared, so two sweeps both get it",
           "biglide_jax/io/_files.py",
           "fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)",
           "fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)",
           ("tests/test_dask.py::test_atomic_write_and_lock",)),
    Mutant("x64-unchecked", "the driver accepts results from a worker computing in float32",
           "biglide_jax/studies/_dask.py",
           "if worker_x64 != x64:",
           "if False:",
           ("tests/test_dask.py::test_worker_in_float32_is_refused",)),
)


def _copy(dest: pathlib.Path):
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache", ".hypothesis")
    for name in COPIED:
        src = ROOT / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=ignore)
        else:
            shutil.copy2(src, dest / name)


def _apply(dest: pathlib.Path, m: Mutant):
    f = dest / m.path
    text = f.read_text()
    count = text.count(m.old)
    if count != 1:
        raise SystemExit(f"mutant {m.name}: the snippet occurs {count} times in {m.path} "
                         f"(expected once): {m.old!r}")
    f.write_text(text.replace(m.old, m.new))


def _pytest(dest: pathlib.Path, args, log: pathlib.Path) -> tuple[int, str]:
    """Run pytest in the copy (its package first on the path); returns (rc, last lines)."""
    env = dict(os.environ, PYTHONPATH=str(dest), PYTHONHASHSEED="0")
    cmd = [sys.executable, "-m", "pytest", "-p", "no:cacheprovider", "-q", *args]
    with open(log, "w") as fh:
        rc = subprocess.run(cmd, cwd=dest, env=env, stdout=fh, stderr=subprocess.STDOUT).returncode
    lines = log.read_text().strip().splitlines()
    failed = [ln for ln in lines if ln.startswith(("FAILED", "ERROR"))]
    return rc, (failed[0] if failed else (lines[-1] if lines else ""))


def run(mutants, keep: bool = False) -> int:
    work = pathlib.Path(tempfile.mkdtemp(prefix="biglide-mutants-"))
    print(f"copies under {work}", flush=True)
    try:
        base = work / "baseline"
        _copy(base)
        # the copy's package must be the one imported (not an installed or editable one)
        where = subprocess.run([sys.executable, "-c", "import biglide_jax; print(biglide_jax.__file__)"],
                               cwd=base, env=dict(os.environ, PYTHONPATH=str(base)),
                               capture_output=True, text=True, check=True).stdout.strip()
        if not pathlib.Path(where).resolve().is_relative_to(base.resolve()):
            raise SystemExit(f"the copy imports biglide_jax from {where}, not from {base}")
        firsts = sorted({f for m in mutants for f in m.first})
        t0 = time.perf_counter()
        rc, last = _pytest(base, ["-n0", *firsts], work / "baseline.log")
        print(f"baseline ({len(firsts)} targets, {time.perf_counter() - t0:.0f} s): "
              f"{'pass' if rc == 0 else 'FAIL'} ({last})", flush=True)
        if rc != 0:
            print("the unmutated copy fails its own first tests; see baseline.log")
            return 2
        missed = []
        for m in mutants:
            dest = work / m.name
            _copy(dest)
            _apply(dest, m)
            t0 = time.perf_counter()
            rc, last = _pytest(dest, ["-n0", "-x", *m.first], work / f"{m.name}.log")
            stage = "first files"
            if rc == 0:
                rc, last = _pytest(dest, ["-x"], work / f"{m.name}-full.log")
                stage = "whole default suite"
            caught = rc != 0
            print(f"{'caught' if caught else 'MISSED'}  {m.name:22s} {m.what} "
                  f"[{stage}, {time.perf_counter() - t0:.0f} s] {last}", flush=True)
            if not caught:
                missed.append(m.name)
            if not keep:
                shutil.rmtree(dest)
        print(f"{len(mutants) - len(missed)} of {len(mutants)} mutants caught"
              + (f"; missed: {', '.join(missed)}" if missed else ""))
        return 1 if missed else 0
    finally:
        if not keep:
            shutil.rmtree(work, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", help="mutants to run (default: all)")
    ap.add_argument("--list", action="store_true", help="list the mutants and exit")
    ap.add_argument("--keep", action="store_true", help="keep the copies and logs")
    a = ap.parse_args(argv)
    if a.list:
        for m in MUTANTS:
            print(f"{m.name:22s} {m.what}  ({m.path})")
        return 0
    by_name = {m.name: m for m in MUTANTS}
    unknown = [n for n in a.names if n not in by_name]
    if unknown:
        ap.error(f"unknown mutant(s) {', '.join(unknown)}; --list shows them")
    return run([by_name[n] for n in a.names] if a.names else list(MUTANTS), keep=a.keep)


if __name__ == "__main__":
    sys.exit(main())
