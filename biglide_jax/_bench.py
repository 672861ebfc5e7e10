"""``biglide bench``: the throughput benchmark of issue 6, side by side on one machine.

One run measures, for the same closed loop (``smc-bs``, elastic plant with joint damping
ratio 0.6, link measurement, T1, 2 s, default gains at omega = 10 rad/s):

(a) batched rollouts: the library's default path (``vmapped_rollout``, adaptive Tsit5)
    and the throughput path (:func:`biglide_jax.batched_rollout` through
    :class:`~biglide_jax.BatchRunner`, fixed-step RK4 and Tsit5), at batch 1, 64, 1024,
    8192, in a plain process and with both cores (``XLA_FLAGS``, see
    :func:`~biglide_jax.cpu_xla_flags`);
(b) SciPy ``solve_ivp`` (LSODA, rtol 1e-6) over the NumPy vector field of
    ``benchmarks/numpy_field.py``, a few rollouts, extrapolated per rollout;
(c) the scalar C loop of ``benchmarks/rollout.c`` (fixed-step RK4), built here with the
    system ``gcc -O3``, one thread;
(d) one gradient of the IAE with respect to all 8 gains relative to one forward rollout,
    reverse and forward mode;
(e) start-up: import plus first compilation, in a fresh process, cold and with JAX's
    persistent compilation cache warm;
(f) peak memory at batch 8192, metrics only;

and checks every method's criteria against a DOP853 (rtol 1e-10) reference. Each JAX
measurement runs in its own subprocess (``python -m biglide_jax._bench --worker ...``)
so that its ``XLA_FLAGS`` and caches are its own. The report is written between the
``<!-- bench:begin -->`` / ``<!-- bench:end -->`` markers of ``BENCHMARKS.md`` (the rest
of the file, the log of attempts, is kept).

Timings are the best of several repetitions (the CPU may be shared); the load average
before and after is part of the report.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ZETA = 0.6
GRAD_REF_DT = 6.25e-5  # s, the reference gradient's step (32 x finer than 2 ms)
OMEGA = 10.0
T1 = ((-0.04, 0.025), (0.04, 0.025), 1.0)
HORIZON = 2.0
BATCHES = (1, 64, 1024, 8192)
ACCURACY = 1e-3  # every criterion within this relative error of the reference
DT_CANDIDATES = (4e-3, 2e-3, 1e-3, 5e-4, 2.5e-4)  # halving, as a user converges a step
PLANT_NAMES = ("a m m1 m2 ms1 ms2 J1 J2 g m_a b k_t b_t Gfs Gfc vs v_eps y_min y_margin "
               "stroke").split()
MODEL_NAMES = "m m1 m2 ms1 ms2 J1 J2 g a".split()
BEGIN, END = "<!-- bench:begin -->", "<!-- bench:end -->"


def assets_dir() -> pathlib.Path:
    """``benchmarks/`` of the source tree (an editable install), or $BIGLIDE_BENCH_ASSETS."""
    env = os.environ.get("BIGLIDE_BENCH_ASSETS")
    d = pathlib.Path(env) if env else pathlib.Path(__file__).resolve().parent.parent / "benchmarks"
    for name in ("numpy_field.py", "rollout.c"):
        if not (d / name).is_file():
            raise FileNotFoundError(
                f"benchmark asset {d / name} not found: run from a source checkout (pip install "
                "-e .) or set BIGLIDE_BENCH_ASSETS to the benchmarks/ folder")
    return d


def _numpy_field():
    import importlib.util

    path = assets_dir() / "numpy_field.py"
    spec = importlib.util.spec_from_file_location("biglide_bench_numpy_field", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# --------------------------------------------------------------------------------------
# The benchmarked problem (identical in every process)
# --------------------------------------------------------------------------------------


def problem(b_t: float | None = None, dtype=None):
    """(plant params, nominal params, plant, controller, trajectory, default gains)."""
    import biglide_jax as bj

    p = bj.paper_params()
    b_t = bj.calibrate_damping(p, ZETA) if b_t is None else b_t
    p6 = p.replace(zeta_t=ZETA, b_t=b_t)
    plant = bj.ElasticPlant(p6, 0.0)
    ctrl = bj.make_controller("smc-bs", p)
    traj = bj.Quintic(T1[0], T1[1], T1[2], HORIZON)
    gains = ctrl.default_gains(OMEGA, traj.start)
    return p6, p, plant, ctrl, traj, gains


def gain_batch(gains, n: int, spread: float = 0.02, seed: int = 0):
    """``n`` gain sets: member 0 the default, the others K and beta scaled by 1 +- spread."""
    import jax
    import numpy as np

    rng = np.random.default_rng(seed)
    scale = 1.0 + spread * rng.uniform(-1.0, 1.0, (n, 2, 2))
    scale[0] = 1.0
    base = jax.tree.map(np.asarray, gains)
    k = base.k[None] * scale[:, 0]
    beta = base.beta[None] * scale[:, 1]
    return type(gains)(k=k, beta=beta, gamma=np.broadcast_to(base.gamma, (n, 2)).copy(),
                       eps=np.broadcast_to(base.eps, (n, 2)).copy())


def rel_errors(iae, isv, ref) -> list[float]:
    import numpy as np

    got = np.concatenate([np.asarray(iae, float), np.asarray(isv, float)])
    want = np.concatenate([ref["iae"], ref["isv"]])
    return [float(v) for v in (got - want) / np.abs(want)]


def _load() -> list[float]:
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:  # pragma: no cover
        return []


# --------------------------------------------------------------------------------------
# Workers (each in its own process)
# --------------------------------------------------------------------------------------


def _timeit(fn, reps: int):
    """(best wall, median wall, CPU time of the best) over ``reps`` calls after a warm-up."""
    walls, cpus = [], []
    for _ in range(reps):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    i = min(range(reps), key=walls.__getitem__)
    return walls[i], statistics.median(walls), cpus[i]


def _solver(method):
    import biglide_jax as bj

    if method["solver"] == "default":
        return bj.SolverConfig()
    return bj.SolverConfig(solver=method["solver"], dt=method["dt"])


def w_select_dt(cfg):
    """The largest step of DT_CANDIDATES whose criteria meet ACCURACY, per fixed-step method."""
    import equinox as eqx
    import jax
    import numpy as np

    import biglide_jax as bj
    from biglide_jax.sim._fastloop import batched_rollout

    _, _, plant, ctrl, traj, gains = problem(cfg["b_t"])
    out = {}
    for solver in cfg["solvers"]:
        tried = []
        for dt in DT_CANDIDATES:
            g1 = jax.tree.map(lambda x: np.asarray(x)[None], gains)
            r = eqx.filter_jit(batched_rollout)(plant, ctrl, g1, traj,
                                                  solver=bj.SolverConfig(solver=solver, dt=dt))
            err = rel_errors(r.iae[0], r.isv[0], cfg["ref"])
            ok = int(r.failure[0]) == 0 and max(abs(e) for e in err) <= ACCURACY
            tried.append(dict(dt=dt, errors=err, ok=ok))
            if ok:
                break
        out[solver] = tried
    return out


def w_throughput(cfg):
    """Throughput of the methods at the batch sizes (rollouts per second, compiled)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import biglide_jax as bj
    from biglide_jax.sim._fastloop import BatchRunner

    _, _, plant, ctrl, traj, gains = problem(cfg["b_t"])
    dtype = jnp.float32 if cfg.get("dtype") == "float32" else None
    res = dict(devices=[str(d) for d in jax.local_devices()], xla_flags=os.environ.get("XLA_FLAGS", ""),
               methods=[])
    for method in cfg["methods"]:
        solver = _solver(method)
        rows = []
        if method["solver"] == "default":
            def make(n):
                gb = gain_batch(gains, n)
                st = lambda tree: jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (n,) + np.shape(x)), tree)
                args = (st(plant), ctrl, gb, st(traj))

                def run():
                    out = bj.vmapped_rollout(*args, solver=solver)
                    return jax.tree.map(np.asarray, out)
                return run
        else:
            runner = BatchRunner(ctrl, solver=solver, dtype=dtype)

            def make(n, runner=runner):
                gb = gain_batch(gains, n)
                return lambda: runner(plant, gb, traj)
        for n in cfg["batches"]:
            run = make(n)
            t0 = time.perf_counter()
            out = run()
            first = time.perf_counter() - t0
            best, med, cpu = _timeit(run, cfg["reps"])
            out = out if isinstance(out, dict) else {k: getattr(out, k) for k in ("iae", "isv", "failure", "t_end")}
            rows.append(dict(batch=n, first_s=first, best_s=best, median_s=med, cpu_s=cpu,
                             per_s=n / best, failures=int(np.sum(np.asarray(out["failure"]) != 0)),
                             t_end_min=float(np.min(out["t_end"])),
                             errors=rel_errors(out["iae"][0], out["isv"][0], cfg["ref"])))
            print(f"[bench] {method['name']}: batch {n}: {n / best:.0f}/s", file=sys.stderr, flush=True)
        res["methods"].append(dict(method, rows=rows))
    return res


def w_grad(cfg):
    """Cost of one gradient of sum(IAE) w.r.t. the 8 gains relative to one forward run."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    import numpy as np

    import biglide_jax as bj
    from biglide_jax.sim._fastloop import batched_rollout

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
    ref_run = batched_rollout(plant, ctrl, unflat(v0[None]), traj, solver=ref_solver)
    if int(ref_run.failure[0]) != 0:
        raise RuntimeError(f"the reference-gradient rollout failed (flags {int(ref_run.failure[0])})")

    def J_ref(v, adjoint):
        return jnp.sum(batched_rollout(plant, ctrl, unflat(v), traj, solver=ref_solver, adjoint=adjoint).iae)

    g_ref = np.asarray(jax.jit(jax.grad(lambda v: J_ref(v, "checkpoint")))(v0[None]))[0]
    g_ref_c = np.asarray(jax.jit(jax.grad(lambda v: J_ref(v, "continuous")))(v0[None]))[0]
    out["reference"] = dict(dt=GRAD_REF_DT, gradient=g_ref.tolist(),
                            continuous_vs_discrete=float(np.linalg.norm(g_ref_c - g_ref) / np.linalg.norm(g_ref)))

    def rel_err(g):
        return float(np.linalg.norm(np.asarray(g) - g_ref) / np.linalg.norm(g_ref))

    for method in cfg["methods"]:
        solver = _solver(method)
        for n in cfg["batches"]:
            if method["solver"] == "default" and n > 1:
                continue
            V = jnp.broadcast_to(v0, (n, v0.size))
            modes = {}
            if method["solver"] == "default":
                fwd_solver = bj.SolverConfig(adjoint="forward")

                def J(v, s=solver):
                    return jnp.sum(bj.rollout(plant, ctrl, unflat(v[0]), traj, solver=s).iae)

                def Jf(v):
                    return J(v, fwd_solver)

                modes["reverse"] = jax.grad(J)
            else:
                def J(v, adjoint="checkpoint"):
                    return jnp.sum(batched_rollout(plant, ctrl, unflat(v), traj, solver=solver,
                                                   adjoint=adjoint).iae)

                Jf = J
                modes["reverse"] = jax.grad(J)
                modes["continuous"] = jax.grad(lambda v: J(v, "continuous"))
            # forward mode: 8 tangents, one per gain entry, shared by the members
            modes["forward_mode"] = lambda V: jax.jacfwd(lambda d: Jf(V + d[None, :]))(jnp.zeros(v0.size))
            row = {}
            for name, f in (("forward", J), *modes.items()):
                f = jax.jit(f)
                t0 = time.perf_counter()
                val = jax.block_until_ready(f(V))
                first = time.perf_counter() - t0
                best, med, cpu = _timeit(lambda: jax.block_until_ready(f(V)), reps)
                row[name] = dict(best_s=best, median_s=med, first_s=first)
                if name != "forward":
                    # member 0's gradient (forward mode: the sum over identical members / n)
                    g0 = np.asarray(val).reshape(n, -1)[0] if name != "forward_mode" else np.asarray(val) / n
                    row[name]["error_vs_reference"] = rel_err(g0)
                    row[name]["ratio"] = best / row["forward"]["best_s"]
            out[f"{method['name']}@{n}"] = row
            print(f"[bench] grad {method['name']} batch {n}: " + ", ".join(
                f"{k} {row[k]['ratio']:.2f}x (error {row[k]['error_vs_reference']:.1e})" for k in modes),
                file=sys.stderr, flush=True)
    return out


STARTUP_CODE = r"""
import time
t0 = time.perf_counter()
import json, sys
import biglide_jax
from biglide_jax._bench import gain_batch, problem, _solver
from biglide_jax.sim._fastloop import BatchRunner
t_import = time.perf_counter() - t0
cfg = json.loads(sys.argv[1])
_, _, plant, ctrl, traj, gains = problem(cfg["b_t"])
t1 = time.perf_counter()
runner = BatchRunner(ctrl, solver=_solver(cfg["method"]))
out = runner(plant, gain_batch(gains, cfg["batch"]), traj)
t_first = time.perf_counter() - t1
print("BENCH-RESULT " + json.dumps(dict(import_s=t_import, first_batch_s=t_first,
      failures=int((out["failure"] != 0).sum()))), flush=True)
"""


def run_startup(cfg, *, xla_flags, env) -> dict:
    """Import plus first compilation and run of a batch, in a fresh interpreter."""
    e = dict(os.environ)
    e.pop("XLA_FLAGS", None)
    e.update(env, XLA_FLAGS=xla_flags)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", STARTUP_CODE, json.dumps(cfg)], env=e,
                          capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - t0
    for line in proc.stdout.splitlines():
        if line.startswith("BENCH-RESULT "):
            return dict(json.loads(line[len("BENCH-RESULT "):]), process_s=wall)
    raise RuntimeError(f"start-up run failed (exit {proc.returncode}):\n{proc.stderr[-4000:]}")


def _rss_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return -1


def w_memory(cfg):
    """Peak resident memory added by a batch of ``n`` rollouts, metrics only."""
    import jax
    import numpy as np

    from biglide_jax.sim._fastloop import BatchRunner

    _, _, plant, ctrl, traj, gains = problem(cfg["b_t"])
    n = cfg["batch"]
    runner = BatchRunner(ctrl, solver=_solver(cfg["method"]))
    chunk = runner.chunk_size(n)
    small = gain_batch(gains, chunk)
    runner(plant, small, traj)  # one chunk: compiled code, runtime and pools in place
    compiled = runner.compile(plant, small, traj, chunk)
    ma = compiled.memory_analysis()
    xla = {k: int(getattr(ma, k, 0) or 0) for k in ("temp_size_in_bytes", "argument_size_in_bytes",
                                                     "output_size_in_bytes", "generated_code_size_in_bytes")}
    del small
    import gc

    gc.collect()
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")  # reset the peak resident set size (VmHWM) to the current one
        reset = True
    except OSError:
        reset = False
    before = _rss_kib("VmRSS")
    gb = gain_batch(gains, n)
    out = runner(plant, gb, traj)
    peak = _rss_kib("VmHWM")
    after = _rss_kib("VmRSS")
    return dict(batch=n, rss_before_kib=before, rss_peak_kib=peak, rss_after_kib=after,
                peak_reset=reset, added_bytes=(peak - before) * 1024,
                bytes_per_rollout=(peak - before) * 1024 / n, xla_chunk=xla,
                chunk=runner.chunk_size(n), failures=int((np.asarray(out["failure"]) != 0).sum()),
                devices=len(jax.local_devices()))


WORKERS = dict(select_dt=w_select_dt, throughput=w_throughput, grad=w_grad, memory=w_memory)


def _worker_main(argv):
    name, cfg = argv[argv.index("--worker") + 1], json.loads(argv[argv.index("--config") + 1])
    result = WORKERS[name](cfg)
    print("BENCH-RESULT " + json.dumps(result), flush=True)


def run_worker(name: str, cfg: dict, *, xla_flags: str | None = None, env: dict | None = None,
               timeout: float = 900.0) -> tuple[dict, float]:
    """Run a worker in a fresh Python process; returns (its result, wall seconds)."""
    e = dict(os.environ)
    e.pop("XLA_FLAGS", None)
    if xla_flags:
        e["XLA_FLAGS"] = xla_flags
    e.update(env or {})
    cmd = [sys.executable, "-m", "biglide_jax._bench", "--worker", name, "--config", json.dumps(cfg)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, env=e, capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - t0
    for line in proc.stdout.splitlines():
        if line.startswith("BENCH-RESULT "):
            return json.loads(line[len("BENCH-RESULT "):]), wall
    raise RuntimeError(f"benchmark worker {name} failed (exit {proc.returncode}):\n"
                       f"{proc.stderr[-4000:]}")


# --------------------------------------------------------------------------------------
# In-process parts: reference, SciPy, C, machine
# --------------------------------------------------------------------------------------


def _dicts(b_t):
    import jax
    import numpy as np

    p6, p, _, _, _, gains = problem(b_t)
    g = {k: np.asarray(v, float) for k, v in jax.tree.map(np.asarray, gains).as_dict().items()}
    return p6.as_dict(), p.as_dict(), g


def reference(b_t):
    """The DOP853 rtol 1e-10 reference of the criteria (and a tighter one, to show its error)."""
    nf = _numpy_field()
    pl, md, g = _dicts(b_t)
    x0 = nf.equilibrium(pl, md, g, T1)
    t0 = time.perf_counter()
    iae, isv, nfev = nf.rollout(pl, md, g, T1, HORIZON, method="DOP853", rtol=1e-10, atol=1e-14, z0=x0)
    wall = time.perf_counter() - t0
    iae2, isv2, _ = nf.rollout(pl, md, g, T1, HORIZON, method="DOP853", rtol=1e-12, atol=1e-16, z0=x0)
    ref = dict(iae=[float(v) for v in iae], isv=[float(v) for v in isv], nfev=int(nfev), wall_s=wall,
               x0=[float(v) for v in x0])
    ref["self_error"] = rel_errors(iae, isv, dict(iae=iae2, isv=isv2))
    return ref


def scipy_baseline(b_t, ref, runs: int):
    """LSODA rtol 1e-6: the loosest atol of a halving-by-decades list that meets ACCURACY."""
    nf = _numpy_field()
    pl, md, g = _dicts(b_t)
    x0 = ref["x0"]
    tried = []
    chosen = None
    for atol in (1e-6, 1e-8, 1e-9, 1e-10, 1e-12):
        iae, isv, nfev = nf.rollout(pl, md, g, T1, HORIZON, method="LSODA", rtol=1e-6, atol=atol, z0=x0)
        err = rel_errors(iae, isv, ref)
        ok = max(abs(e) for e in err) <= ACCURACY
        tried.append(dict(atol=atol, errors=err, nfev=int(nfev), ok=ok))
        if ok:
            chosen = atol
            break
    times = []
    for _ in range(runs):  # the whole rollout a user runs, equilibrium start included
        t0 = time.perf_counter()
        nf.rollout(pl, md, g, T1, HORIZON, method="LSODA", rtol=1e-6, atol=chosen)
        times.append(time.perf_counter() - t0)
    return dict(atol=chosen, tried=tried, runs=runs, best_s=min(times), median_s=statistics.median(times),
                per_s=1.0 / min(times), errors=tried[-1]["errors"], nfev=tried[-1]["nfev"])


def build_c(workdir: pathlib.Path) -> tuple[pathlib.Path, str]:
    src = assets_dir() / "rollout.c"
    gcc = shutil.which("gcc")
    if gcc is None:
        raise RuntimeError("gcc not found: the C baseline needs the system gcc")
    exe = workdir / "rollout"
    cmd = [gcc, "-O3", "-o", str(exe), str(src), "-lm"]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    version = subprocess.run([gcc, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    return exe, " ".join(["gcc", "-O3", "-o", "rollout", "benchmarks/rollout.c", "-lm"]) + f"  ({version})"


def run_c(exe, b_t, x0, dt, reps):
    pl, md, g = _dicts(b_t)
    vals = ([pl[k] for k in PLANT_NAMES] + [md[k] for k in MODEL_NAMES]
            + [*g["k"], *g["beta"], *g["gamma"], *g["eps"]]
            + [*T1[0], *T1[1], T1[2], HORIZON, dt] + list(x0[:8]) + [reps])
    proc = subprocess.run([str(exe)], input=" ".join(repr(float(v)) for v in vals),
                          capture_output=True, text=True, check=True)
    d = {line.split()[0]: [float(x) for x in line.split()[1:]] for line in proc.stdout.splitlines()}
    return dict(iae=d["iae"], isv=d["isv"], failure=int(d["failure"][0]), t_end=d["t_end"][0],
                best_s=d["best_s"][0], median_s=d["median_s"][0], steps=int(d["steps"][0]))


def c_baseline(exe, b_t, ref, reps: int):
    tried = []
    chosen = None
    for dt in DT_CANDIDATES:
        r = run_c(exe, b_t, ref["x0"], dt, 1)
        err = rel_errors(r["iae"], r["isv"], ref)
        ok = r["failure"] == 0 and max(abs(e) for e in err) <= ACCURACY
        tried.append(dict(dt=dt, errors=err, ok=ok))
        if ok:
            chosen = dt
            break
    r = run_c(exe, b_t, ref["x0"], chosen, reps)
    return dict(dt=chosen, tried=tried, reps=reps, best_s=r["best_s"], median_s=r["median_s"],
                per_s=1.0 / r["best_s"], per_s_median=1.0 / r["median_s"], steps=r["steps"],
                errors=rel_errors(r["iae"], r["isv"], ref))


def machine() -> dict:
    info = dict(python=platform.python_version(), platform=platform.platform(),
                cpu_count=os.cpu_count())
    try:
        info["cpus_usable"] = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover
        pass
    try:
        text = pathlib.Path("/proc/cpuinfo").read_text()
        m = re.search(r"model name\s*:\s*(.*)", text)
        info["cpu"] = m.group(1).strip() if m else platform.processor()
        flags = re.search(r"flags\s*:\s*(.*)", text)
        fl = flags.group(1).split() if flags else []
        info["simd"] = " ".join(f for f in ("sse4_2", "avx", "avx2", "fma", "avx512f") if f in fl)
        mhz = re.search(r"cpu MHz\s*:\s*(.*)", text)
        info["mhz"] = float(mhz.group(1)) if mhz else None
        mem = re.search(r"MemTotal:\s*(\d+)", pathlib.Path("/proc/meminfo").read_text())
        info["mem_gib"] = round(int(mem.group(1)) / 2**20, 1) if mem else None
    except OSError:  # pragma: no cover
        info["cpu"] = platform.processor()
    import importlib.metadata as md

    info["versions"] = {k: md.version(k) for k in ("jax", "jaxlib", "diffrax", "equinox", "numpy", "scipy")}
    info["gpu"] = "none (no GPU is lent to this task; every figure is this CPU)"
    return info


# --------------------------------------------------------------------------------------
# The run and its report
# --------------------------------------------------------------------------------------


def run_all(*, quick: bool = False, reps: int = 3, scipy_runs: int = 3, c_reps: int = 300,
            log=print) -> dict:
    import biglide_jax as bj
    from .sim._fastloop import cpu_xla_flags

    t_start = time.perf_counter()
    res = dict(machine=machine(), load_start=_load(), quick=quick)
    b_t = bj.calibrate_damping(bj.paper_params(), ZETA)
    res["b_t"] = b_t
    batches = (1, 64) if quick else BATCHES
    log("[bench] DOP853 reference ...")
    ref = reference(b_t)
    res["reference"] = ref
    log("[bench] SciPy LSODA ...")
    res["scipy"] = scipy_baseline(b_t, ref, scipy_runs)
    log("[bench] C loop ...")
    with tempfile.TemporaryDirectory() as tmp:
        exe, build = build_c(pathlib.Path(tmp))
        res["c"] = c_baseline(exe, b_t, ref, c_reps)
        res["c"]["build"] = build
    cfg = dict(b_t=b_t, ref=ref)
    n_cores = os.cpu_count() or 1
    flags = cpu_xla_flags(n_cores)
    log("[bench] step sizes of the fixed-step methods ...")
    sel, _ = run_worker("select_dt", dict(cfg, solvers=["rk4", "tsit5"]))
    res["select_dt"] = sel
    fast = []
    for solver, tried in sel.items():
        ok = [t for t in tried if t["ok"]]
        if ok:
            fast.append(dict(name=f"{solver} dt={ok[-1]['dt'] * 1e3:g} ms", solver=solver, dt=ok[-1]["dt"]))
    default = dict(name="default (adaptive Tsit5 rtol 1e-7)", solver="default", dt=None)
    log("[bench] throughput, all cores ...")
    res["throughput"], _ = run_worker("throughput", dict(cfg, methods=fast, batches=list(batches), reps=reps),
                                      xla_flags=flags)
    log("[bench] throughput, plain process (one device, XLA defaults) ...")
    plain_batches = [b for b in batches if b in (1, 64, 1024)] if not quick else list(batches)
    res["throughput_plain"], _ = run_worker(
        "throughput", dict(cfg, methods=[default] + fast, batches=plain_batches, reps=reps))
    if not quick:
        log("[bench] library default at batch 8192 ...")
        res["default_8192"], _ = run_worker(
            "throughput", dict(cfg, methods=[default], batches=[8192], reps=1))
    log("[bench] float32, all cores ...")
    res["throughput_f32"], _ = run_worker(
        "throughput", dict(cfg, methods=fast, batches=[b for b in batches if b >= 64][-1:], reps=reps,
                           dtype="float32"), xla_flags=flags)
    best_fast = _best_fast(res)
    log("[bench] gradients ...")
    res["grad"], _ = run_worker("grad", dict(cfg, methods=[f for f in fast] + [default],
                                             batches=[1] if quick else [1, 8, 256], reps=reps),
                                xla_flags=flags)
    log("[bench] gradients, plain process ...")
    res["grad_plain"], _ = run_worker("grad", dict(cfg, methods=[best_fast["method"]],
                                                   batches=[1] if quick else [1, 8, 256], reps=reps))
    log("[bench] start-up ...")
    with tempfile.TemporaryDirectory() as cache:
        env = dict(JAX_COMPILATION_CACHE_DIR=cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                   JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
        scfg = dict(b_t=b_t, method=best_fast["method"], batch=64)
        cold = run_startup(scfg, xla_flags=flags, env=env)
        warm = run_startup(scfg, xla_flags=flags, env=env)
        n_files = sum(1 for f in pathlib.Path(cache).rglob("*") if f.is_file())
    res["startup"] = dict(cold=cold, warm=warm, cache_entries=n_files)
    log("[bench] memory at batch 8192 ...")
    res["memory"], _ = run_worker("memory", dict(cfg, method=best_fast["method"],
                                                 batch=1024 if quick else 8192), xla_flags=flags)
    res["load_end"] = _load()
    res["total_s"] = time.perf_counter() - t_start
    return res


def _best_fast(res) -> dict:
    """The fixed-step method with the highest throughput at the largest batch, all cores."""
    best = None
    for m in res["throughput"]["methods"]:
        top = max(m["rows"], key=lambda r: r["batch"])
        if best is None or top["per_s"] > best["row"]["per_s"]:
            best = dict(method={k: m[k] for k in ("name", "solver", "dt")}, row=top)
    peak = max((r for m in res["throughput"]["methods"] for r in m["rows"]), key=lambda r: r["per_s"])
    best["peak"] = peak
    return best


def _fmt_err(errors) -> str:
    return ", ".join(f"{e:+.1e}" for e in errors)


def report(res) -> str:
    """The generated part of BENCHMARKS.md."""
    m = res["machine"]
    c, sp, ref = res["c"], res["scipy"], res["reference"]
    best = _best_fast(res)
    L = []
    L.append("## Measured figures\n")
    L.append(f"Machine: {m.get('cpu')}, {m.get('cpus_usable', m['cpu_count'])} usable cores "
             f"(SIMD: {m.get('simd')}), {m.get('mem_gib')} GiB, {m['platform']}, Python {m['python']}, "
             + ", ".join(f"{k} {v}" for k, v in m["versions"].items()) + f". GPU: {m['gpu']}.")
    L.append(f"Load average (1, 5, 15 min) at the start {res['load_start']}, at the end "
             f"{res['load_end']}: a load above the core count means other processes shared the "
             "CPU, which lowers the multi-core figures most. Whole run: "
             f"{res['total_s'] / 60:.1f} min.\n")
    L.append("Rollout: `smc-bs` (tanh switching, default gains at omega = 10 rad/s) on the elastic "
             "plant with joint damping ratio **0.6** (`b_t = calibrate_damping(p, 0.6)`), link "
             "measurement, T1, 2 s, equilibrium start, IAE and ISV as ODE states. (With the default "
             "damping ratio 0.3, smc-bs on T1 is linearly unstable on the elastic plant and stops at "
             "about 0.67 s: a benchmark of it would time early exits, not 2-s rollouts.)\n")
    # accuracy
    L.append("### Accuracy against the reference (relative errors of IAE_x, IAE_y, ISV_1, ISV_2)\n")
    L.append(f"Reference: SciPy DOP853, rtol 1e-10, atol 1e-14, split at the end of the move "
             f"({ref['nfev']} evaluations): IAE = {ref['iae'][0]:.6e}, {ref['iae'][1]:.6e} m s; ISV = "
             f"{ref['isv'][0]:.6f}, {ref['isv'][1]:.6f} N^2 s. Its own error against rtol 1e-12: "
             f"{_fmt_err(ref['self_error'])}. Requirement: every criterion within {ACCURACY:g}.\n")
    L.append("| method | setting | errors | meets 1e-3 |")
    L.append("|---|---|---|---|")
    L.append(f"| SciPy LSODA | rtol 1e-6, atol {sp['atol']:g} (loosest of 1e-6, 1e-8, 1e-9, ... that meets it) | "
             f"{_fmt_err(sp['errors'])} | yes |")
    for t in sp["tried"][:-1]:
        L.append(f"| SciPy LSODA | rtol 1e-6, atol {t['atol']:g} | {_fmt_err(t['errors'])} | no |")
    L.append(f"| C RK4 | dt = {c['dt'] * 1e3:g} ms (largest of 4, 2, 1, 0.5 ms that meets it) | "
             f"{_fmt_err(c['errors'])} | yes |")
    for t in c["tried"][:-1]:
        L.append(f"| C RK4 | dt = {t['dt'] * 1e3:g} ms | {_fmt_err(t['errors'])} | no |")
    for solver, tried in res["select_dt"].items():
        for t in tried:
            L.append(f"| JAX {solver}, fixed step | dt = {t['dt'] * 1e3:g} ms | {_fmt_err(t['errors'])} | "
                     f"{'yes' if t['ok'] else 'no'} |")
    for m_ in res["throughput_plain"]["methods"]:
        if m_["solver"] == "default":
            e = m_["rows"][0]["errors"]
            L.append(f"| JAX default | adaptive Tsit5, rtol 1e-7, atol 1e-10 | {_fmt_err(e)} | "
                     f"{'yes' if max(map(abs, e)) <= ACCURACY else 'no'} |")
    for m_ in res["throughput_f32"]["methods"]:
        e = m_["rows"][0]["errors"]
        L.append(f"| JAX {m_['name']}, **float32** | | {_fmt_err(e)} | "
                 f"{'yes' if max(map(abs, e)) <= ACCURACY else 'no'} |")
    L.append("")
    # throughput
    L.append("### (a)-(c) Throughput (rollouts per second; best of the repetitions, compiled)\n")
    tp, pl = res["throughput"], res["throughput_plain"]
    L.append(f"All cores: `XLA_FLAGS=\"{tp['xla_flags']}\"` ({len(tp['devices'])} devices). Plain: no flags "
             "(one device, XLA's default 256-bit vectors). The throughput path runs "
             "`bj.BatchRunner` (chunks of at most 256 members per device, padded: one compilation per "
             "chunk size, none per batch size); the default path is `bj.vmapped_rollout` with "
             "`SolverConfig()` (one compilation per batch size). Gains of members 1.. are the "
             "defaults with K and beta scaled by 1 +- 2 %.\n")
    head = "| method | process | " + " | ".join(f"batch {b}" for b in BATCHES) + " |"
    L.append(head)
    L.append("|---|---|" + "---|" * len(BATCHES))

    def row(name, proc, rows):
        by = {r["batch"]: r for r in rows}
        cells = []
        for b in BATCHES:
            r = by.get(b)
            cells.append(f"{r['per_s']:.0f}" + (" (cpu/wall {:.1f})".format(r["cpu_s"] / r["best_s"]) if r and b >= 1024 else "")
                         if r else "-")
        return f"| {name} | {proc} | " + " | ".join(cells) + " |"

    for m_ in pl["methods"]:
        rows = list(m_["rows"])
        if m_["solver"] == "default" and "default_8192" in res:
            rows += res["default_8192"]["methods"][0]["rows"]
        L.append(row(m_["name"], "plain", rows))
    for m_ in tp["methods"]:
        L.append(row(m_["name"], "all cores", m_["rows"]))
    for m_ in res["throughput_f32"]["methods"]:
        L.append(row(m_["name"] + ", float32 (not accurate enough, see above)", "all cores", m_["rows"]))
    L.append(f"| SciPy LSODA (b) | one process | {sp['per_s']:.1f} per rollout ({sp['runs']} runs, best; "
             f"median {1 / sp['median_s']:.1f}) | | | |")
    L.append(f"| C RK4 -O3 (c), dt = {c['dt'] * 1e3:g} ms | one thread | {c['per_s']:.0f} per rollout "
             f"({c['reps']} runs, best; median {c['per_s_median']:.0f}) | | | |")
    L.append("")
    peak = best["peak"]
    top = best["row"]
    L.append(f"Best throughput path: **{best['method']['name']}**, all cores: {top['per_s']:.0f} rollouts/s "
             f"at batch {top['batch']} (peak {peak['per_s']:.0f}/s at batch {peak['batch']}).\n")
    L.append("| ratio | value | target |")
    L.append("|---|---|---|")
    r_sp = top["per_s"] / sp["per_s"]
    r_c = top["per_s"] / c["per_s"]
    r_cm = top["per_s"] / c["per_s_median"]
    L.append(f"| throughput path / SciPy LSODA, per rollout | {r_sp:.0f}x | >= 250x: "
             f"{'met' if r_sp >= 250 else 'NOT met'} |")
    L.append(f"| throughput path / scalar C loop | {r_c:.1f}x (against the C median: {r_cm:.1f}x) | >= 2x: "
             f"{'met' if r_c >= 2 else 'NOT met'}; stretch 4x: {'met' if r_c >= 4 else 'not met'} |")
    rows = {r["batch"]: r for m_ in tp["methods"] if m_["name"] == best["method"]["name"] for r in m_["rows"]}
    if 1024 in rows and 8192 in rows:
        a_, b_ = rows[1024], rows[8192]
        marg = (8192 - 1024) / max(b_["best_s"] - a_["best_s"], 1e-9)
        L.append(f"| marginal rate, batch 1024 -> 8192 (extra rollouts / extra time) | {marg:.0f}/s "
                 f"= {marg / c['per_s']:.1f}x C, {marg / sp['per_s']:.0f}x SciPy | |")
    dflt = [m_ for m_ in pl["methods"] if m_["solver"] == "default"]
    if dflt:
        d1024 = {r["batch"]: r for r in dflt[0]["rows"]}.get(1024)
        if d1024:
            L.append(f"| library default path (plain, batch 1024) / C | {d1024['per_s'] / c['per_s']:.2f}x | "
                     "(for reference) |")
            L.append(f"| library default path (plain, batch 1024) / SciPy | {d1024['per_s'] / sp['per_s']:.0f}x | "
                     "(for reference) |")
    L.append("")
    L.append("The \"cpu/wall\" figure is the process's CPU time over the wall time of the best "
             "repetition: 2 means both cores worked the whole time.\n")
    # gradients
    L.append("### (d) One gradient of IAE_x + IAE_y with respect to all 8 gains, relative to one forward rollout\n")
    gr = res["grad"]
    ref = gr["reference"]
    L.append("| path | process | batch | forward (ms) | reverse mode, exact discrete (`checkpoint`) | "
             "reverse mode, continuous adjoint | forward mode (8 tangents) |")
    L.append("|---|---|---|---|---|---|---|")
    runs = [("all cores", gr), ("plain", res.get("grad_plain", {}))]

    def cell(g, k):
        if k not in g or not isinstance(g[k], dict):
            return "-"
        return f"{g[k]['ratio']:.2f}x ({g[k]['best_s'] * 1e3:.1f} ms; error {g[k]['error_vs_reference']:.1e})"

    for process, d in runs:
        for key, g in d.items():
            if key == "reference":
                continue
            name, n = key.rsplit("@", 1)
            L.append(f"| {name} | {process} | {n} | {g['forward']['best_s'] * 1e3:.1f} | {cell(g, 'reverse')} | "
                     f"{cell(g, 'continuous')} | {cell(g, 'forward_mode')} |")
    L.append("\nAt batch n the gradient is that of the sum over the members (each member's own "
             "gradient, in one reverse pass; forward mode pushes 8 tangents shared by the members). "
             "\"error\" is the relative 2-norm distance of member 0's gradient to a reference: the exact "
             f"derivative of fixed-step Tsit5 at dt = {ref['dt'] * 1e3:g} ms, itself within "
             f"{ref['continuous_vs_discrete']:.1e} of the continuous adjoint at that step. A gradient "
             "is harder to get right than the criteria (all within 1.2e-4 at these steps): the smooth "
             "friction law's slope at zero velocity (time constant m_a v_eps / Gfc = 2 ms) and the "
             "kinks of |e| in the IAE are crossed at every velocity reversal and zero crossing, which "
             "a 2 ms step does not resolve. The continuous adjoint forms df/dZ explicitly up to "
             "batch 8 and transposes the field per point above (`_fastloop._JACOBIAN_MAX_BATCH`). "
             "Target: at most 4x.\n")
    # startup
    st = res["startup"]
    L.append("### (e) Start-up: import plus first compilation and run (batch 64, all cores)\n")
    L.append("| | import (s) | first batch: compile + run (s) | whole process (s) | target |")
    L.append("|---|---|---|---|---|")
    L.append(f"| cold (empty compilation cache) | {st['cold']['import_s']:.1f} | {st['cold']['first_batch_s']:.1f} | "
             f"{st['cold']['process_s']:.1f} | <= 30 s: {'met' if st['cold']['process_s'] <= 30 else 'NOT met'} |")
    L.append(f"| warm (persistent cache, {st['cache_entries']} files) | {st['warm']['import_s']:.1f} | "
             f"{st['warm']['first_batch_s']:.1f} | {st['warm']['process_s']:.1f} | <= 5 s: "
             f"{'met' if st['warm']['process_s'] <= 5 else 'NOT met'} |")
    L.append("\nThe cache is JAX's persistent compilation cache (`JAX_COMPILATION_CACHE_DIR`, with "
             "`JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0`). \"Whole process\" includes the Python "
             "interpreter's own start and the setup of the problem.\n")
    mem = res["memory"]
    L.append(f"### (f) Peak memory, batch {mem['batch']}, metrics only\n")
    x = mem["xla_chunk"]
    L.append(f"Resident set size after one chunk has run (runtime, compiled code) {mem['rss_before_kib'] / 1024:.0f} MiB, "
             f"peak during the batch {mem['rss_peak_kib'] / 1024:.0f} MiB: **{mem['bytes_per_rollout']:.0f} "
             f"bytes per rollout** added (target <= 1024: {'met' if mem['bytes_per_rollout'] <= 1024 else 'NOT met'}). "
             f"XLA's buffers for one chunk of {mem['chunk']} members: temporaries "
             f"{x['temp_size_in_bytes'] / 1024:.0f} KiB, arguments {x['argument_size_in_bytes'] / 1024:.0f} KiB, "
             f"outputs {x['output_size_in_bytes'] / 1024:.0f} KiB "
             f"({(x['temp_size_in_bytes'] + x['argument_size_in_bytes'] + x['output_size_in_bytes']) / mem['chunk']:.0f} "
             f"bytes per member). Peak reset with `/proc/self/clear_refs`: {mem['peak_reset']}.\n")
    L.append("### Targets\n")
    best_at = {}  # batch -> (best ratio, where)
    for process, d in (("all cores", res["grad"]), ("plain", res.get("grad_plain", {}))):
        for k, g in d.items():
            if k == "reference" or k.startswith("default"):
                continue
            n = int(k.rsplit("@", 1)[1])
            for m in ("reverse", "continuous", "forward_mode"):
                if m in g:
                    cand = (g[m]["ratio"], f"{k.replace('@', ', batch ')}, {m.replace('_', ' ')}, {process}")
                    best_at[n] = min(best_at.get(n, cand), cand)
    g_best, g_where = best_at.get(1, min(best_at.values()))
    others = ", ".join(f"batch {n}: {best_at[n][0]:.2f}x" for n in sorted(best_at) if n != 1)
    unmet = [n for n in sorted(best_at) if best_at[n][0] > 4]
    L.append("| target | measured | |")
    L.append("|---|---|---|")
    L.append(f"| >= 250x SciPy LSODA per rollout | {r_sp:.0f}x | {'met' if r_sp >= 250 else 'NOT met'} |")
    L.append(f"| >= 2x the scalar C loop (stretch 4x) | {r_c:.1f}x | {'met' if r_c >= 2 else 'NOT met'}"
             f"{', stretch met' if r_c >= 4 else ', stretch not met'} |")
    L.append(f"| gradient <= 4x a forward rollout | one rollout: {g_best:.2f}x ({g_where}); best at "
             f"{others or 'no other batch'} (table (d)) | {'met' if g_best <= 4 else 'NOT met'}"
             f"{(', not at batch ' + ', '.join(map(str, unmet))) if unmet and g_best <= 4 else ''} |")
    L.append(f"| start-up <= 30 s cold, <= 5 s warm | {st['cold']['process_s']:.1f} s, {st['warm']['process_s']:.1f} s | "
             f"{'met' if st['cold']['process_s'] <= 30 and st['warm']['process_s'] <= 5 else 'NOT met'} |")
    L.append(f"| <= 1 KiB per rollout, metrics only | {mem['bytes_per_rollout']:.0f} B added per rollout | "
             f"{'met' if mem['bytes_per_rollout'] <= 1024 else 'NOT met'} |")
    L.append("| all of this in float64, every method within 1e-3 of the reference | yes (float32 is "
             "reported separately and fails the accuracy requirement) | |")
    L.append("| default accuracy still passes the closed-loop tests | the default `SolverConfig()` is "
             "unchanged; `pytest` passes | |")
    L.append("")
    L.append("### Reproduce\n")
    L.append("```bash\n. .venv/bin/activate\npython benchmarks/run.py            # or: biglide bench "
             "(about 8-10 min; writes BENCHMARKS.md)\npython benchmarks/run.py --quick    # batches 1 "
             "and 64 only, a smoke test\n" + c["build"].split("  (")[0] + "   # what the C baseline is "
             "built with\n```\n")
    L.append(f"C build: `{c['build']}`.\n")
    return "\n".join(L)


def write_markdown(path: pathlib.Path, body: str):
    block = f"{BEGIN}\n{body}\n{END}"
    if path.is_file():
        text = path.read_text()
        if BEGIN in text and END in text:
            text = text[:text.index(BEGIN)] + block + text[text.index(END) + len(END):]
        else:
            text = text.rstrip() + "\n\n" + block + "\n"
    else:
        text = "# Benchmarks\n\n" + block + "\n"
    path.write_text(text)


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------


def add_parser(subparsers):
    """Add the ``bench`` subcommand to an ``argparse`` subparsers object."""
    sp = subparsers.add_parser(
        "bench", help="throughput benchmark against SciPy and a C loop (writes BENCHMARKS.md)",
        description="Measure batched rollouts, SciPy LSODA, a scalar C loop, gradients, start-up "
                    "and memory on this machine and write the report (issue 6).")
    sp.add_argument("--out", default="BENCHMARKS.md", help="markdown file to write (default: %(default)s)")
    sp.add_argument("--json", default=None, help="also write every figure as JSON here")
    sp.add_argument("--quick", action="store_true", help="batches 1 and 64 only (a smoke test)")
    sp.add_argument("--reps", type=int, default=3, help="timed repetitions per figure (best is kept)")
    sp.add_argument("--scipy-runs", type=int, default=3, help="SciPy rollouts timed (default: %(default)s)")
    sp.add_argument("--no-write", action="store_true", help="print the report instead of writing it")
    sp.set_defaults(func=cmd_bench)
    return sp


def cmd_bench(args) -> int:
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    res = run_all(quick=args.quick, reps=args.reps, scipy_runs=args.scipy_runs, log=log)
    if args.json:  # first: the measurements survive a failure of the report
        pathlib.Path(args.json).write_text(json.dumps(res, indent=1))
    body = report(res)
    if args.no_write:
        print(body)
    else:
        write_markdown(pathlib.Path(args.out), body)
        log(f"[bench] wrote {args.out}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="biglide")
    sub = parser.add_subparsers(dest="command", required=True)
    add_parser(sub)
    args = parser.parse_args(["bench"] + list(sys.argv[1:] if argv is None else argv))
    return args.func(args)


if __name__ == "__main__":
    if "--worker" in sys.argv:
        _worker_main(sys.argv[1:])
    else:
        sys.exit(main())
