"""The JAX measurements of the benchmark, each run in its own process.

``python benchmarks/workers.py NAME CONFIG_JSON`` runs the worker ``NAME`` (one of
:data:`WORKERS`) and prints ``BENCH-RESULT {json}`` on its last line; the harness starts
each one in a fresh interpreter so that its ``XLA_FLAGS`` and caches are its own.
"""

from __future__ import annotations

import gc
import json
import os
import statistics
import sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import biglide_jax as bj
from problem import (
    DT_CANDIDATES, GRAD_REF_DT, HORIZON, ACCURACY, gain_batch, problem, rel_errors, solver_config,
)

RESULT = "BENCH-RESULT "


def _timeit(fn, reps: int):
    """(best wall, median wall, CPU time of the best) over ``reps`` calls."""
    walls, cpus = [], []
    for _ in range(reps):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    i = min(range(reps), key=walls.__getitem__)
    return walls[i], statistics.median(walls), cpus[i]


def w_select_dt(cfg):
    """The largest step of DT_CANDIDATES whose criteria meet ACCURACY, per fixed-step method."""
    _, _, plant, ctrl, traj, gains = problem(cfg["b_t"])
    run = eqx.filter_jit(bj.batched_rollout)
    out = {}
    for solver in cfg["solvers"]:
        tried = []
        for dt in DT_CANDIDATES:
            g1 = jax.tree.map(lambda x: np.asarray(x)[None], gains)
            r = run(plant, ctrl, g1, traj, solver=bj.SolverConfig(solver=solver, dt=dt))
            err = rel_errors(r.iae[0], r.isv[0], cfg["ref"])
            ok = int(r.failure[0]) == 0 and max(abs(e) for e in err) <= ACCURACY
            tried.append(dict(dt=dt, errors=err, ok=ok))
            if ok:
                break
        out[solver] = tried
    return out


def _default_path(plant, ctrl, traj, gains, solver):
    """A factory of batch-``n`` runs of the library's default path, ``bj.vmapped_rollout``."""
    def make(n):
        gb = gain_batch(gains, n)

        def stacked(tree):
            return jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (n,) + np.shape(x)), tree)

        args = (stacked(plant), ctrl, gb, stacked(traj))

        def run():
            return jax.tree.map(np.asarray, bj.vmapped_rollout(*args, solver=solver))
        return run
    return make


def w_throughput(cfg):
    """Throughput of the methods at the batch sizes (rollouts per second, compiled)."""
    _, _, plant, ctrl, traj, gains = problem(cfg["b_t"])
    dtype = jnp.float32 if cfg.get("dtype") == "float32" else None
    res = dict(devices=[str(d) for d in jax.local_devices()],
               xla_flags=os.environ.get("XLA_FLAGS", ""), methods=[])
    for method in cfg["methods"]:
        solver = solver_config(method)
        if method["solver"] == "default":
            make = _default_path(plant, ctrl, traj, gains, solver)
        else:
            runner = bj.BatchRunner(ctrl, solver=solver, dtype=dtype)

            def make(n, runner=runner):
                gb = gain_batch(gains, n)
                return lambda: runner(plant, gb, traj)
        rows = []
        for n in cfg["batches"]:
            run = make(n)
            t0 = time.perf_counter()
            out = run()
            first = time.perf_counter() - t0
            best, med, cpu = _timeit(run, cfg["reps"])
            if not isinstance(out, dict):
                out = {k: getattr(out, k) for k in ("iae", "isv", "failure", "t_end")}
            rows.append(dict(batch=n, first_s=first, best_s=best, median_s=med, cpu_s=cpu,
                             per_s=n / best, failures=int(np.sum(np.asarray(out["failure"]) != 0)),
                             t_end_min=float(np.min(out["t_end"])),
                             errors=rel_errors(out["iae"][0], out["isv"][0], cfg["ref"])))
            print(f"[bench] {method['name']}: batch {n}: {n / best:.0f}/s", file=sys.stderr, flush=True)
        res["methods"].append(dict(method, rows=rows))
    return res


def _gradient_modes(plant, ctrl, traj, unflat, method, v0):
    """(J, {mode: gradient function}) of sum(IAE) for one method; V has a member axis."""
    solver = solver_config(method)
    if method["solver"] == "default":
        fwd_solver = bj.SolverConfig(differentiation="forward")

        def J(v, s=solver):
            return jnp.sum(bj.rollout(plant, ctrl, unflat(v[0]), traj, solver=s).iae)

        def Jf(v):
            return J(v, fwd_solver)

        modes = {"reverse": jax.grad(J)}
    else:
        def J(v, adjoint="checkpoint"):
            return jnp.sum(bj.batched_rollout(plant, ctrl, unflat(v), traj, solver=solver,
                                              adjoint=adjoint).iae)

        Jf = J
        modes = {"reverse": jax.grad(J), "continuous": jax.grad(lambda v: J(v, "continuous"))}
    # forward mode: 8 tangents, one per gain entry, shared by the members
    modes["forward_mode"] = lambda V: jax.jacfwd(lambda d: Jf(V + d[None, :]))(jnp.zeros(v0.size))
    return J, modes


def w_grad(cfg):
    """Cost of one gradient of sum(IAE) w.r.t. the 8 gains relative to one forward run."""
    _, _, plant, ctrl, traj, gains = problem(cfg["b_t"])
    keys = gains.KEYS
    v0 = jnp.concatenate([jnp.asarray(getattr(gains, k)) for k in keys])

    def unflat(v):
        return gains.replace(**{k: v[..., 2 * i:2 * i + 2] for i, k in enumerate(keys)})

    out = {}
    reps = cfg["reps"]
    # The reference gradient: the exact derivative of fixed-step Tsit5 at a step 32 times
    # finer than the throughput path's (its own uncertainty: the distance to the
    # continuous adjoint at that step, reported beside it).
    n_ref = int(np.ceil(HORIZON / GRAD_REF_DT)) + 10
    ref_solver = bj.SolverConfig(solver="tsit5", dt=GRAD_REF_DT, max_steps=n_ref)
    ref_run = bj.batched_rollout(plant, ctrl, unflat(v0[None]), traj, solver=ref_solver)
    if int(ref_run.failure[0]) != 0:
        raise RuntimeError(f"the reference-gradient rollout failed (flags {int(ref_run.failure[0])})")

    def J_ref(v, adjoint):
        return jnp.sum(bj.batched_rollout(plant, ctrl, unflat(v), traj, solver=ref_solver,
                                          adjoint=adjoint).iae)

    g_ref = np.asarray(jax.jit(jax.grad(lambda v: J_ref(v, "checkpoint")))(v0[None]))[0]
    g_ref_c = np.asarray(jax.jit(jax.grad(lambda v: J_ref(v, "continuous")))(v0[None]))[0]
    out["reference"] = dict(dt=GRAD_REF_DT, gradient=g_ref.tolist(),
                            continuous_vs_discrete=float(np.linalg.norm(g_ref_c - g_ref)
                                                         / np.linalg.norm(g_ref)))

    def rel_err(g):
        return float(np.linalg.norm(np.asarray(g) - g_ref) / np.linalg.norm(g_ref))

    for method in cfg["methods"]:
        for n in cfg["batches"]:
            if method["solver"] == "default" and n > 1:
                continue
            V = jnp.broadcast_to(v0, (n, v0.size))
            J, modes = _gradient_modes(plant, ctrl, traj, unflat, method, v0)
            row = {}
            for name, f in (("forward", J), *modes.items()):
                f = jax.jit(f)
                t0 = time.perf_counter()
                val = jax.block_until_ready(f(V))
                first = time.perf_counter() - t0
                best, med, _ = _timeit(lambda: jax.block_until_ready(f(V)), reps)
                row[name] = dict(best_s=best, median_s=med, first_s=first)
                if name != "forward":
                    # member 0's gradient (forward mode: the sum over identical members / n)
                    g0 = (np.asarray(val) / n if name == "forward_mode"
                          else np.asarray(val).reshape(n, -1)[0])
                    row[name]["error_vs_reference"] = rel_err(g0)
                    row[name]["ratio"] = best / row["forward"]["best_s"]
            out[f"{method['name']}@{n}"] = row
            print(f"[bench] grad {method['name']} batch {n}: " + ", ".join(
                f"{k} {row[k]['ratio']:.2f}x (error {row[k]['error_vs_reference']:.1e})" for k in modes),
                file=sys.stderr, flush=True)
    return out


def _rss_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return -1


def w_memory(cfg):
    """Peak resident memory added by a batch of ``n`` rollouts, metrics only."""
    _, _, plant, ctrl, traj, gains = problem(cfg["b_t"])
    n = cfg["batch"]
    runner = bj.BatchRunner(ctrl, solver=solver_config(cfg["method"]))
    chunk = runner.chunk_size(n)
    small = gain_batch(gains, chunk)
    runner(plant, small, traj)  # one chunk: compiled code, runtime and pools in place
    compiled = runner.compile(plant, small, traj, chunk)
    ma = compiled.memory_analysis()
    xla = {k: int(getattr(ma, k, 0) or 0) for k in ("temp_size_in_bytes", "argument_size_in_bytes",
                                                     "output_size_in_bytes", "generated_code_size_in_bytes")}
    del small
    gc.collect()
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # reset the peak resident set size (VmHWM) to the current one
        reset = True
    except OSError:
        reset = False
    before = _rss_kib("VmRSS")
    out = runner(plant, gain_batch(gains, n), traj)
    peak = _rss_kib("VmHWM")
    after = _rss_kib("VmRSS")
    return dict(batch=n, rss_before_kib=before, rss_peak_kib=peak, rss_after_kib=after,
                peak_reset=reset, added_bytes=(peak - before) * 1024,
                bytes_per_rollout=(peak - before) * 1024 / n, xla_chunk=xla,
                chunk=runner.chunk_size(n), failures=int((np.asarray(out["failure"]) != 0).sum()),
                devices=len(jax.local_devices()))


WORKERS = dict(select_dt=w_select_dt, throughput=w_throughput, grad=w_grad, memory=w_memory)


def main(argv) -> int:
    name, cfg = argv[0], json.loads(argv[1])
    print(RESULT + json.dumps(WORKERS[name](cfg)), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
