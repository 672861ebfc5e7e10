"""The baselines the library is measured against, and the reference of the criteria.

* The DOP853 (rtol 1e-10) reference of the criteria, on the NumPy model of
  ``reference_model.py``, started from that model's own ``fsolve`` equilibrium;
* the SciPy baseline: ``solve_ivp`` (LSODA, rtol 1e-6) over the same NumPy field, the
  closed loop as a user would write it;
* the scalar C loop of ``rollout.c`` (fixed-step RK4), built here with the system
  ``gcc -O3``, one thread.

These run in the benchmark's own process (no JAX measurement is made here).
"""

from __future__ import annotations

import pathlib
import shutil
import statistics
import subprocess
import time

import reference_model as rm
from problem import ACCURACY, DT_CANDIDATES, HORIZON, T1, gain_dict, problem, rel_errors

HERE = pathlib.Path(__file__).resolve().parent
C_SOURCE = HERE / "rollout.c"
# The order in which rollout.c reads the plant's and the nominal model's parameters.
PLANT_NAMES = ("a m m1 m2 ms1 ms2 J1 J2 g m_a b k_t b_t Gfs Gfc vs v_eps y_min y_margin "
               "stroke").split()
MODEL_NAMES = "m m1 m2 ms1 ms2 J1 J2 g a".split()


def reference_problem(b_t: float):
    """The benchmarked loop in the NumPy model: (plant, controller, gains, reference)."""
    p6, p, _, _, _, gains = problem(b_t)
    plant = rm.ElasticPlant(p6.as_dict(), 0.0, friction="smooth", measurement="link")
    ctrl = rm.Controller("smc-bs", p.as_dict(), sign="tanh")
    return plant, ctrl, gain_dict(gains), rm.Quintic(*T1)


def reference_equilibrium(b_t: float):
    """The benchmarked loop's rest state holding T1's start (8 numbers), by ``fsolve``."""
    plant, ctrl, gains, ref = reference_problem(b_t)
    return rm.equilibrium(plant, ctrl, gains, ref.start)[0]


def reference(b_t: float) -> dict:
    """The DOP853 rtol 1e-10 reference of the criteria (and a tighter one, to show its error)."""
    plant, ctrl, gains, ref = reference_problem(b_t)
    x0 = reference_equilibrium(b_t)
    t0 = time.perf_counter()
    r = rm.rollout(plant, ctrl, gains, ref, HORIZON, x0=x0, method="DOP853", rtol=1e-10, atol=1e-14)
    wall = time.perf_counter() - t0
    r2 = rm.rollout(plant, ctrl, gains, ref, HORIZON, x0=x0, method="DOP853", rtol=1e-12, atol=1e-16)
    out = dict(iae=[float(v) for v in r["iae"]], isv=[float(v) for v in r["isv"]],
               nfev=int(r["nfev"]), wall_s=wall, x0=[float(v) for v in x0])
    out["self_error"] = rel_errors(r["iae"], r["isv"], r2)
    return out


def scipy_baseline(b_t: float, ref: dict, runs: int) -> dict:
    """LSODA rtol 1e-6: the loosest atol of a list falling by decades that meets ACCURACY."""
    plant, ctrl, gains, traj = reference_problem(b_t)
    x0 = ref["x0"]
    tried = []
    chosen = None
    for atol in (1e-6, 1e-8, 1e-9, 1e-10, 1e-12):
        r = rm.rollout(plant, ctrl, gains, traj, HORIZON, x0=x0, method="LSODA", rtol=1e-6, atol=atol)
        err = rel_errors(r["iae"], r["isv"], ref)
        ok = max(abs(e) for e in err) <= ACCURACY
        tried.append(dict(atol=atol, errors=err, nfev=int(r["nfev"]), ok=ok))
        if ok:
            chosen = atol
            break
    times = []
    for _ in range(runs):  # the whole rollout a user runs, equilibrium start included
        t0 = time.perf_counter()
        rm.rollout(plant, ctrl, gains, traj, HORIZON, method="LSODA", rtol=1e-6, atol=chosen)
        times.append(time.perf_counter() - t0)
    return dict(atol=chosen, tried=tried, runs=runs, best_s=min(times),
                median_s=statistics.median(times), per_s=1.0 / min(times),
                errors=tried[-1]["errors"], nfev=tried[-1]["nfev"])


def build_c(workdir: pathlib.Path) -> tuple[pathlib.Path, str]:
    """Compile ``rollout.c`` with ``gcc -O3`` into ``workdir``; (executable, build line)."""
    gcc = shutil.which("gcc")
    if gcc is None:
        raise RuntimeError("gcc not found on PATH: the C baseline is built with the system gcc "
                           "(install it, e.g. apt-get install gcc)")
    exe = workdir / "rollout"
    subprocess.run([gcc, "-O3", "-o", str(exe), str(C_SOURCE), "-lm"], check=True,
                   capture_output=True, text=True)
    version = subprocess.run([gcc, "--version"], capture_output=True, text=True).stdout.splitlines()[0]
    return exe, "gcc -O3 -o rollout benchmarks/rollout.c -lm" + f"  ({version})"


def run_c(exe, b_t: float, x0, dt: float, reps: int) -> dict:
    """One run of the C loop (best and median wall time over ``reps`` repetitions)."""
    p6, p, _, _, _, gains = problem(b_t)
    pl, md, g = p6.as_dict(), p.as_dict(), gain_dict(gains)
    vals = ([pl[k] for k in PLANT_NAMES] + [md[k] for k in MODEL_NAMES]
            + [*g["k"], *g["beta"], *g["gamma"], *g["eps"]]
            + [*T1[0], *T1[1], T1[2], HORIZON, dt] + list(x0[:8]) + [reps])
    proc = subprocess.run([str(exe)], input=" ".join(repr(float(v)) for v in vals),
                          capture_output=True, text=True, check=True)
    d = {line.split()[0]: [float(x) for x in line.split()[1:]] for line in proc.stdout.splitlines()}
    return dict(iae=d["iae"], isv=d["isv"], failure=int(d["failure"][0]), t_end=d["t_end"][0],
                best_s=d["best_s"][0], median_s=d["median_s"][0], steps=int(d["steps"][0]))


def c_step(exe, b_t: float, ref: dict) -> tuple[float | None, list[dict]]:
    """The largest step of DT_CANDIDATES at which the C loop meets ACCURACY against
    ``ref`` (None if none does), and what each step tried gave."""
    tried = []
    for dt in DT_CANDIDATES:
        r = run_c(exe, b_t, ref["x0"], dt, 1)
        err = rel_errors(r["iae"], r["isv"], ref)
        ok = r["failure"] == 0 and max(abs(e) for e in err) <= ACCURACY
        tried.append(dict(dt=dt, errors=err, ok=ok))
        if ok:
            return dt, tried
    return None, tried


def c_baseline(exe, b_t: float, ref: dict, reps: int) -> dict:
    """The largest step of DT_CANDIDATES that meets ACCURACY, then ``reps`` timed runs."""
    chosen, tried = c_step(exe, b_t, ref)
    r = run_c(exe, b_t, ref["x0"], chosen, reps)
    return dict(dt=chosen, tried=tried, reps=reps, best_s=r["best_s"], median_s=r["median_s"],
                per_s=1.0 / r["best_s"], per_s_median=1.0 / r["median_s"], steps=r["steps"],
                errors=rel_errors(r["iae"], r["isv"], ref))
