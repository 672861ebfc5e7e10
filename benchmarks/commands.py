"""The commands as users run them: whole ``biglide`` processes, timed from outside.

Each command runs in a fresh process (``python -m biglide_jax.cli``, the same entry point
as ``biglide``) with the user's environment less ``XLA_FLAGS`` (the commands set their own),
and its wall time and peak resident memory (of the process and everything it waited for,
``getrusage(RUSAGE_CHILDREN)`` in a wrapper process of its own) are recorded:

* ``biglide eval`` over gain tables of 1,024 and 8,192 rows x T1 (no payload), after a
  first (cold) run of 1,024 rows has filled the compilation cache: the marginal rate
  ``(8192 - 1024) / (t_8192 - t_1024)`` (the medians of three interleaved pairs of runs)
  leaves out import, tracing and loading the programs, which both runs pay alike; and
  the rate the last 8,192-row run prints;
* ``biglide sweep --samples N`` over T1-T4 (``4 N`` rollouts), on the same parameters;
* ``biglide reproduce`` (the built-in paper parameters);
* ``biglide tune --controller smc-bs`` with its defaults;
* one gradient of the tuner's objective (8 scenarios) against its forward batch, in
  a process of its own through the library (``Objective.value`` and
  ``value_and_grad``, as ``biglide tune`` calls them).

The eval rows are those of the throughput benchmark (``problem.gain_batch``: smc-bs,
default gains with K and beta scaled by 1 +- 2 %, the elastic plant at joint damping ratio 0.6,
passed as a ``--params`` file), so the marginal rate compares with the C and SciPy
loops of the same run.
"""

from __future__ import annotations

import json
import os
import pathlib
import re
import shutil
import subprocess
import sys
import tempfile
import time

import jax
import numpy as np
import pandas as pd

import biglide_jax as bj
from biglide_jax.tuning import TuneConfig, build_problem
from problem import ZETA, gain_batch, problem

HERE = pathlib.Path(__file__).resolve().parent
RESULT = "BENCH-RESULT "

_WRAPPER = r"""
import json, resource, subprocess, sys, time
t0 = time.perf_counter()
proc = subprocess.run(sys.argv[1:], capture_output=True, text=True)
wall = time.perf_counter() - t0
rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss * 1024
print(json.dumps(dict(rc=proc.returncode, wall_s=wall, peak_rss_bytes=rss,
                      stdout=proc.stdout[-3000:], stderr=proc.stderr[-3000:])))
"""


def _env(cache=None) -> dict:
    """The user's environment less ``XLA_FLAGS`` and JAX's cache directory; ``cache``: the
    commands' compilation cache (``BIGLIDE_COMPILATION_CACHE``), off when None."""
    e = dict(os.environ)
    e.pop("XLA_FLAGS", None)
    e.pop("JAX_COMPILATION_CACHE_DIR", None)
    e["BIGLIDE_COMPILATION_CACHE"] = str(cache) if cache is not None else "off"
    return e


def timed(argv: list[str], *, timeout: float = 3600.0, cwd=None, cache=None) -> dict:
    """One command in a fresh process: its exit status, wall time and peak RSS."""
    proc = subprocess.run([sys.executable, "-c", _WRAPPER, *argv], capture_output=True, text=True,
                          env=_env(cache), timeout=timeout, cwd=cwd)
    if proc.returncode != 0 or not proc.stdout.strip():
        raise RuntimeError(f"the timing wrapper failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["argv"] = argv
    if out["rc"] != 0:
        raise RuntimeError(f"{' '.join(argv)} failed (exit {out['rc']}):\n{out['stderr']}")
    return out


def biglide(*args: str) -> list[str]:
    return [sys.executable, "-m", "biglide_jax.cli", *args]


def _gain_table(path: pathlib.Path, n: int):
    """``n`` smc-bs gain rows of the throughput benchmark (``problem.gain_batch``), as the
    per-axis columns ``biglide eval`` reads."""
    g = gain_batch(problem()[5], n)
    pd.DataFrame({f"{name}_{axis}": np.asarray(getattr(g, name))[:, i]
                  for name in g.KEYS for i, axis in enumerate("xy")}).to_csv(path, index=False)


def _params_file(path: pathlib.Path, b_t: float):
    p = bj.paper_params().replace(zeta_t=ZETA, b_t=b_t)
    path.write_text(json.dumps({k: float(getattr(p, k)) for k in bj.PARAM_NAMES}))


def eval_argv(table, params, out, dtype: str = "float64") -> list[str]:
    """The benchmark's ``biglide eval``: the smc-bs gain rows of ``table`` x T1, no
    payload, on the parameters of ``params``, its table written to ``out``."""
    return biglide("eval", "--controller", "smc-bs", "--gains", str(table), "--trajectories", "T1",
                   "--dm", "0", "--params", str(params), "--no-progress", "--out", str(out),
                   "--dtype", dtype)


def _printed_rate(stdout: str):
    """The marginal rate a command printed ("marginal throughput N rollouts/s"), or None."""
    m = re.search(r"marginal throughput (\d+) rollouts/s", stdout)
    return float(m.group(1)) if m else None


def run_commands(*, b_t: float, samples: int = 100_000, eval_rows=(1024, 8192), log=print,
                 tune: bool = True, reproduce: bool = True, eval_repeats: int = 3) -> dict:
    """Every command figure of the benchmark (the dict ``report.py`` renders).

    The commands share one compilation cache, empty at the start (a fresh machine):
    the first eval and the sweep, reproduce and tune compile their programs ("cold"),
    later runs of the same programs load them; reproduce and tune are run a second time
    ("warm"), as a user's next run would be."""
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        cache = tmp / "xla-cache"
        params = tmp / "params.json"
        _params_file(params, b_t)

        def run_eval(n, dtype="float64"):
            table = tmp / f"gains{n}.csv"
            _gain_table(table, n)
            out = tmp / f"eval{n}-{dtype}.csv"
            r = timed(eval_argv(table, params, out, dtype), cache=cache)
            frame = pd.read_csv(out)
            return dict(r, rows=n, printed_marginal_per_s=_printed_rate(r["stdout"]),
                        stable=int(frame["stable"].sum()),
                        engines={str(k): int(v) for k, v in frame["engine"].value_counts().items()})

        lo, hi = min(eval_rows), max(eval_rows)
        for dtype, key in (("float64", "eval"), ("float32", "eval_float32")):
            # A first run fills the cache, so that both runs of the difference load the
            # same programs (a cold one would put its compilation into the difference).
            log(f"[bench] biglide eval --dtype {dtype}, {lo} rows x T1, cold ...")
            cold = run_eval(lo, dtype)
            # The difference of two whole processes is a second or two, and one process's
            # start (interpreter, import, loading the programs) moves by about a second on
            # these shared machines (3.4-6.4 s for the same 1,024-row run, BENCHMARKS.md,
            # log row 89): so pairs of runs, interleaved, and the medians of their times.
            walls, ev = {n: [] for n in eval_rows}, {}
            for rep in range(eval_repeats):
                for n in eval_rows:
                    log(f"[bench] biglide eval --dtype {dtype}, {n} rows x T1 ({rep + 1}/{eval_repeats}) ...")
                    ev[n] = run_eval(n, dtype)
                    walls[n].append(ev[n]["wall_s"])
            extra = float(np.median(walls[hi]) - np.median(walls[lo]))
            pairs = [(hi - lo) / (b - a) for a, b in zip(walls[lo], walls[hi]) if b > a]
            res[key] = dict(runs={str(k): v for k, v in ev.items()}, cold=cold,
                            walls={str(k): v for k, v in walls.items()},
                            marginal_per_s=(hi - lo) / extra if extra > 0 else None,
                            marginal_pairs_per_s=pairs)
        log(f"[bench] biglide sweep --samples {samples} ...")
        res["sweep"] = timed(biglide("sweep", "--controller", "smc-bs", "--samples", str(samples),
                                     "--params", str(params), "--no-progress", "--out", str(tmp / "sweep")),
                             cache=cache)
        res["sweep"]["summary"] = json.loads((tmp / "sweep" / "summary.json").read_text())
        res["sweep"]["samples"] = samples
        if reproduce:
            for key in ("reproduce", "reproduce_warm"):
                log(f"[bench] biglide reproduce ({key}) ...")
                shutil.rmtree(tmp / "repro", ignore_errors=True)
                res[key] = timed(biglide("reproduce", "--no-progress", "--out", str(tmp / "repro")), cache=cache)
        if tune:
            for key in ("tune", "tune_warm"):
                log(f"[bench] biglide tune --controller smc-bs ({key}) ...")
                shutil.rmtree(tmp / "tune", ignore_errors=True)
                res[key] = timed(biglide("tune", "--controller", "smc-bs", "--no-progress",
                                         "--out", str(tmp / "tune")), cache=cache)
        log("[bench] the tuner's gradient against its forward batch ...")
        proc = subprocess.run([sys.executable, str(HERE / "commands.py"), "gradient"],
                              capture_output=True, text=True, env=_env(), timeout=1800)
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(RESULT)]
        if not lines:
            raise RuntimeError(f"the gradient worker failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
        res["tune_gradient"] = json.loads(lines[-1][len(RESULT):])
    return res


def gradient_worker(reps: int = 3) -> dict:
    """The tuner's objective (its default config) at its starting point: the best of
    ``reps`` forward batches and of ``reps`` gradients in the tuner's default mode, after
    one compiling call each."""
    cfg = TuneConfig(controller="smc-bs")
    problem = build_problem(cfg, None)
    obj = problem.objective
    raw, eps = problem.raw0, problem.eps_at(0)

    def best(fn):
        jax.block_until_ready(fn())
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times.append(time.perf_counter() - t0)
        return min(times)

    fwd = best(lambda: obj.value(raw, eps)[0])
    grad = best(lambda: obj.value_and_grad(raw, eps, cfg.grad_mode)[1])
    return dict(scenarios=obj.n, forward_s=fwd, gradient_s=grad, ratio=grad / fwd)


if __name__ == "__main__":
    if sys.argv[1:] == ["gradient"]:
        print(RESULT + json.dumps(gradient_worker()))
    else:
        sys.exit("usage: python benchmarks/commands.py gradient   (run.py runs the rest)")
