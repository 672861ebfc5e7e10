"""The tuned gains against the baseline, evaluated apart from the objective: criteria per
scenario through ``biglide eval``'s code (tanh and exact sign), payload capacities, the
targets; and CMA-ES and random search at the tuner's rollout budget.
"""

from __future__ import annotations

import csv
import pathlib
import time

import numpy as np

from ..sim._closedloop import SolverConfig
from ..studies._capacity import payload_capacities
from ..studies._eval import evaluate, parse_gain_table, read_table
from ..studies._tuned import targets
from ..trajectories._trajectories import paper_trajectory
from . import _baselines as bb
from ._config import EXACT_DT, Problem


def write_gain_table(path, rows: dict):
    """A ``biglide eval`` gain table: one row per named gain set, columns ``k_x``, ``k_y``, ..."""
    names = list(rows)
    keys = list(next(iter(rows.values())).keys())
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["gain_id"] + [f"{k}_{a}" for k in keys for a in "xy"])
        for i, name in enumerate(names):
            w.writerow([i] + [repr(float(rows[name][k][j])) for k in keys for j in range(2)])
    return names


def _eval_rows(problem: Problem, table_path, names, *, sign="tanh", solver=SolverConfig()):
    """Criteria rows per gain set and scenario through ``biglide eval``'s ``evaluate``."""
    cfg = problem.config
    table = parse_gain_table(read_table(table_path), cfg.controller, source=str(table_path))
    trajs = sorted({s.trajectory for s in problem.scenarios})
    dms = sorted({s.dm for s in problem.scenarios})
    res = evaluate(cfg.controller, table, trajectories=trajs, dms=dms, params=problem.params,
                   plant=cfg.plant, measurement=cfg.measurement, sign=sign, solver=solver)
    by = {(r["gain_id"], r["trajectory"], r["dm"]): r for r in res.to_dict("records")}
    out = {}
    for i, name in enumerate(names):
        out[name] = [dict(by[(i, s.trajectory, float(s.dm))], t_end=float("nan")) for s in problem.scenarios]
    return out, res.attrs["rollouts"]


def evaluate_criteria(problem: Problem, gains, out_dir, *, log=None) -> dict:
    """Baseline against tuned per scenario, evaluated independently of the objective by
    ``biglide eval``'s code on ``DIR/gains.csv``: tanh (as tuned) and exact sign.

    Returns ``{"tanh": {"baseline": rows, "tuned": rows}, "exact": ..., "eval_s",
    "rollouts"}``. A pose-dependent baseline (PID) follows each start pose's effective
    mass (one gain set per trajectory), which a gain table cannot express: it is
    evaluated with ``run_batch`` instead.
    """
    cfg, obj = problem.config, problem.objective
    out = pathlib.Path(out_dir)
    ev = {}
    t0 = time.perf_counter()
    rollouts = 0
    per_pose = problem.param.pose_dependent
    rows = {"tuned": gains.as_dict()}
    if not per_pose:
        rows = {"baseline": obj.baseline_gains[0].as_dict(), **rows}
    names = write_gain_table(out / "gains.csv", rows)
    signs = ["tanh"] + (["exact"] if cfg.exact_eval and problem.param.has_switching else [])
    for sign in signs:
        sol = SolverConfig() if sign == "tanh" else SolverConfig(
            solver="rk4", dt=EXACT_DT, max_steps=int(round(obj.horizon / EXACT_DT)) + 10)
        if sign == "exact" and log:
            log(f"exact-sign evaluation (fixed RK4 step {EXACT_DT:g} s)")
        res, n = _eval_rows(problem, out / "gains.csv", names, sign=sign, solver=sol)
        rollouts += n
        if per_pose:
            res["baseline"] = obj.evaluate(obj.baseline_gains, sign=sign, solver=sol)
        ev[sign] = dict(baseline=res["baseline"], tuned=res["tuned"])
    ev["eval_s"] = time.perf_counter() - t0
    ev["rollouts"] = rollouts
    return ev


def evaluate_capacity(problem: Problem, gains) -> dict:
    """Payload capacities of the baseline and the tuned gains (the study of ``biglide
    reproduce``) on the trajectories of the set, over the paper's payload range and,
    for information, up to three times the paper's payload; ``{}`` with
    ``capacity_iters`` 0. ``rollouts`` and ``seconds`` give what it cost."""
    cfg, obj, params = problem.config, problem.objective, problem.params
    if cfg.capacity_iters <= 0:
        return {}
    t0 = time.perf_counter()
    counter = [0]
    names = sorted({s.trajectory for s in problem.scenarios})
    ctrl = obj.ctrl
    base = {t: ctrl.default_gains(cfg.omega, paper_trajectory(t).start) for t in names}
    tuned = {t: gains for t in names}
    dm_max = float(params.dm_paper)
    # All four searches share each round's batch.
    searches = [(base, dm_max), (tuned, dm_max), (base, 3 * dm_max), (tuned, 3 * dm_max)]
    found = payload_capacities(params, cfg.plant, cfg.controller, searches,
                               iters=cfg.capacity_iters, measurement=cfg.measurement,
                               counter=counter)
    cap = {label: dict(per_trajectory=per, capacity=min(per.values()))
           for label, per in zip(("baseline", "tuned"), found[:2])}
    cap["dm_max"] = dm_max
    ext = {label: dict(per_trajectory=per, capacity=min(per.values()))
           for label, per in zip(("baseline", "tuned"), found[2:])}
    cap["extended"] = dict(dm_max=3 * dm_max, **ext)
    cap["seconds"] = time.perf_counter() - t0
    cap["rollouts"] = counter[0]
    return cap


def assemble_evaluation(criteria: dict, cap: dict) -> dict:
    """The evaluation of :func:`evaluate_result` from its two parts, with the targets."""
    ev = dict(criteria, capacity=cap)
    ev["targets"] = targets(criteria["tanh"]["baseline"], criteria["tanh"]["tuned"],
                            cap.get("baseline", {}).get("capacity"), cap.get("tuned", {}).get("capacity"))
    return ev


def evaluate_result(problem: Problem, gains, out_dir, *, counter, log=None) -> dict:
    """The tuned gains against the baseline: :func:`evaluate_criteria` and
    :func:`evaluate_capacity` one after the other (``biglide tune`` runs them side by
    side); ``counter[0]`` counts their rollouts."""
    criteria = evaluate_criteria(problem, gains, out_dir, log=log)
    cap = evaluate_capacity(problem, gains)
    counter[0] += criteria["rollouts"] + cap.get("rollouts", 0)
    return assemble_evaluation(criteria, cap)


def run_blackbox(problem: Problem, budget: int, *, seed: int = 0, stop=None) -> dict:
    """CMA-ES (where the ``cma`` package is installed, else None) and random search on the
    tuner's objective and constraint at ``budget`` rollouts each; ``stop()`` cuts both
    short (checked per batch)."""
    t0 = time.perf_counter()
    out = dict(seed=seed)
    if bb.have_cma():
        r = bb.cma_es(problem, budget, seed=seed, stop=stop)
        out["cma-es"] = dict(best=float(r["best"]), trace=r["trace"], seconds=r["seconds"],
                             sigma0=r["sigma0"], popsize=r["popsize"])
    else:
        out["cma-es"] = None
    r = bb.random_search(problem, budget, seed=seed, stop=stop)
    out["random"] = dict(best=float(r["best"]), trace=r["trace"], seconds=r["seconds"], box=r["box"])
    out["seconds"] = time.perf_counter() - t0
    out["rollouts"] = sum(out[m]["trace"][-1]["rollouts"] for m in ("cma-es", "random")
                          if out[m] is not None and out[m]["trace"])
    return out


def compare_blackbox(problem: Problem, history, budget: int, tuned_value: float, blackbox: dict) -> dict:
    """CMA-ES and random search (``blackbox``: their :func:`run_blackbox` result, run
    beside the steps by :class:`~._alongside.Alongside`) on the same objective,
    constraint and rollout budget, beside the gradient tuner's ``history`` (its trace:
    the steps' own values) and its verified result ``tuned_value`` (its best)."""
    n = problem.objective.n
    out = dict(budget=int(budget))
    best, trace = np.inf, []
    for k, row in enumerate(history[: max(budget // n, 1)]):
        best = min(best, row["objective"])
        trace.append(dict(rollouts=(k + 1) * n, objective=row["objective"], best=best))
    out["gradient"] = dict(best=float(tuned_value), trace=trace)
    out.update(blackbox)
    others = [out[m]["best"] for m in ("cma-es", "random") if out[m] is not None]
    out["gradient_lowest"] = bool(all(out["gradient"]["best"] < v for v in others))
    return out
