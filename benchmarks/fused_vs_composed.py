#!/usr/bin/env python
"""A/B of the redesign: the deleted fused field against the composed one, in one process.

Until the redesign the fixed-step driver integrated a second, hand-fused copy of the
physics (``biglide_jax/_fastloop.py``). It was deleted only after this script measured the
field composed from the plant's, controller's and reference's own code at >= 90 % of its
throughput and gradient speed. The fused copy is loaded from git history (``--commit``,
the last commit that had it), its imports pointed at today's package, and both drivers
run the same problem as ``benchmarks/run.py`` (smc-bs, elastic plant at damping ratio
0.6, T1, Tsit5 at 2 ms), interleaved, in this process:

    python benchmarks/fused_vs_composed.py                  # plain process (one device)
    python benchmarks/fused_vs_composed.py --all-cores      # both cores as devices

Prints one line per measurement and a JSON summary as the last line.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys
import time
import types

ROOT = pathlib.Path(__file__).resolve().parent.parent
FUSED_COMMIT = "d1bb6f9"
FUSED_PATH = "biglide_jax/sim/_fastloop.py"
IMPORTS = {  # the fused module's relative imports, pointed at today's modules
    "from ._closedloop import (\n    FLAG_SOLVER, Rollout, SolverConfig, ClosedLoop, initial_state,\n)":
        "from biglide_jax._failure import FLAG_SOLVER\n"
        "from biglide_jax.sim import Rollout, SolverConfig, ClosedLoop, initial_state",
    "from ..controllers import": "from biglide_jax.controllers import",
    "from .._errors import": "from biglide_jax._errors import",
    "from ..model._kinematics import FLAG_HIGH, FLAG_LOW, FLAG_STROKE, _TINY":
        "from biglide_jax._failure import FLAG_HIGH, FLAG_LOW, FLAG_STROKE\n"
        "from biglide_jax.model._kinematics import _TINY",
    "from ..plants import": "from biglide_jax.plants import",
    "from ..plants._base import FLAG_NONFINITE": "from biglide_jax._failure import FLAG_NONFINITE",
    "from ..plants._friction import": "from biglide_jax.plants._friction import",
    "from ..trajectories._trajectories import": "from biglide_jax.trajectories import",
    "        from ._closedloop import rollout": "        from biglide_jax.sim import rollout",
}


def load_fused(commit: str):
    src = subprocess.run(["git", "show", f"{commit}:{FUSED_PATH}"], cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout
    for old, new in IMPORTS.items():
        if old not in src:
            raise SystemExit(f"the fused module at {commit} has no line {old!r}")
        src = src.replace(old, new)
    mod = types.ModuleType("fused_reference")
    sys.modules[mod.__name__] = mod  # dataclasses look their module up there
    exec(compile(src, f"{commit}:{FUSED_PATH}", "exec"), mod.__dict__)
    return mod


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--all-cores", action="store_true", help="both cores as JAX devices (XLA_FLAGS)")
    ap.add_argument("--commit", default=FUSED_COMMIT, help="the commit holding the fused field")
    ap.add_argument("--reps", type=int, default=5, help="interleaved repetitions (default 5)")
    ap.add_argument("--batches", default="1024,8192", help="throughput batch sizes")
    ap.add_argument("--grad-batches", default="1,8,256", help="gradient batch sizes")
    args = ap.parse_args(argv)
    if args.all_cores and "XLA_FLAGS" not in os.environ:
        sys.path.insert(0, str(ROOT))
        import biglide_jax as bj_probe  # noqa: F401  (only for cpu_xla_flags, before JAX starts)
        env = dict(os.environ, XLA_FLAGS=bj_probe.cpu_xla_flags())
        os.execve(sys.executable, [sys.executable, __file__] + (argv or sys.argv[1:]), env)

    import jax
    import jax.numpy as jnp
    import numpy as np

    import biglide_jax as bj

    fused = load_fused(args.commit)
    p = bj.paper_params()
    plant = bj.ElasticPlant(p.replace(zeta_t=0.6, b_t=bj.calibrate_damping(p, 0.6)), 0.0)
    ctrl = bj.make_controller("smc-bs", p)
    traj = bj.paper_trajectory("T1")
    g0 = ctrl.default_gains(10.0, traj.start)
    solver = bj.SolverConfig(solver="tsit5", dt=2e-3)

    def gains_of(n):
        rng = np.random.default_rng(0)
        s = 1.0 + 0.02 * rng.uniform(-1.0, 1.0, (n, 2, 2))
        s[0] = 1.0
        return type(g0)(k=np.asarray(g0.k)[None] * s[:, 0], beta=np.asarray(g0.beta)[None] * s[:, 1],
                        gamma=np.broadcast_to(np.asarray(g0.gamma), (n, 2)).copy(),
                        eps=np.broadcast_to(np.asarray(g0.eps), (n, 2)).copy())

    drivers = {"fused": fused, "composed": bj.sim}
    out = dict(devices=len(jax.local_devices()), xla_flags=os.environ.get("XLA_FLAGS", ""),
               load_start=os.getloadavg(), throughput={}, gradient={})

    def timed(fn, *a):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*a))
        return time.perf_counter() - t0

    # throughput through each driver's BatchRunner, as the benchmark runs it
    for n in [int(v) for v in args.batches.split(",")]:
        g = gains_of(n)
        runners = {k: m.BatchRunner(ctrl, solver=solver) for k, m in drivers.items()}
        first = {k: r(plant, g, traj) for k, r in runners.items()}  # compile
        diff = max(float(np.max(np.abs(first["fused"][c] - first["composed"][c])
                                / np.abs(first["fused"][c]))) for c in ("iae", "isv"))
        times = {k: [] for k in drivers}
        for _ in range(args.reps):
            for k, r in runners.items():
                times[k].append(timed(lambda: r(plant, g, traj)))
        row = {k: dict(best=min(v), median=statistics.median(v), per_s=n / min(v)) for k, v in times.items()}
        row["ratio_best"] = row["fused"]["best"] / row["composed"]["best"]
        row["ratio_median"] = row["fused"]["median"] / row["composed"]["median"]
        row["max_rel_diff"] = diff
        out["throughput"][n] = row
        print(f"batch {n}: fused {row['fused']['per_s']:.0f}/s, composed {row['composed']['per_s']:.0f}/s, "
              f"composed/fused speed {row['ratio_best']:.3f} (median {row['ratio_median']:.3f}); "
              f"criteria differ by {diff:.1e}", flush=True)

    # gradient of the summed IAE, continuous adjoint, against each driver's own forward batch
    for n in [int(v) for v in args.grad_batches.split(",")]:
        g = jax.tree.map(jnp.asarray, gains_of(n))
        fns = {}
        for k, m in drivers.items():
            fwd = jax.jit(lambda g, m=m: m.batched_rollout(plant, ctrl, g, traj, solver=solver).iae)
            grad = jax.jit(jax.grad(lambda g, m=m: m.batched_rollout(
                plant, ctrl, g, traj, solver=solver, adjoint="continuous").iae.sum()))
            jax.block_until_ready(fwd(g)), jax.block_until_ready(grad(g))
            fns[k] = (fwd, grad)
        times = {k: dict(fwd=[], grad=[]) for k in drivers}
        for _ in range(args.reps):
            for k, (fwd, grad) in fns.items():
                times[k]["fwd"].append(timed(fwd, g))
                times[k]["grad"].append(timed(grad, g))
        gf, gc = fns["fused"][1](g), fns["composed"][1](g)
        gdiff = float(max(np.max(np.abs(np.asarray(a) - np.asarray(b))) / (np.max(np.abs(np.asarray(a))) + 1e-300)
                          for a, b in zip(jax.tree.leaves(gf), jax.tree.leaves(gc))))
        row = {k: dict(fwd=min(v["fwd"]), grad=min(v["grad"]), grad_median=statistics.median(v["grad"]),
                       ratio=min(v["grad"]) / min(v["fwd"])) for k, v in times.items()}
        row["speed_best"] = row["fused"]["grad"] / row["composed"]["grad"]
        row["speed_median"] = row["fused"]["grad_median"] / row["composed"]["grad_median"]
        row["max_rel_diff"] = gdiff
        out["gradient"][n] = row
        print(f"gradient batch {n}: fused {row['fused']['grad'] * 1e3:.1f} ms ({row['fused']['ratio']:.2f}x its "
              f"forward), composed {row['composed']['grad'] * 1e3:.1f} ms ({row['composed']['ratio']:.2f}x); "
              f"composed/fused speed {row['speed_best']:.3f} (median {row['speed_median']:.3f}); "
              f"gradients differ by {gdiff:.1e}", flush=True)
    out["load_end"] = os.getloadavg()
    print(json.dumps(out))


if __name__ == "__main__":
    main()
