r"""Gradient-based gain tuning under the pole constraint ``|p| <= omega_r / 2``: ``biglide tune``.

The gains of one controller are tuned for a scenario set (default T1-T4 x dm in
{0, 0.816}) by an optax optimiser (Adam with a cosine schedule by default) on the
objective of :mod:`._tuning_objective`, with the gradient taken through the whole
closed loop (diffrax, forward or reverse mode) and the gains produced by a
parameterisation of :mod:`._tuning_param` that keeps every nominal pole inside
``{Re p < 0, |p| <= R}`` by construction, so every step is feasible.

``tune(config, out_dir)`` writes

- ``gains.json``: the tuned gains, keyed as ``--gains`` (``biglide simulate --gains
  DIR/gains.json``);
- ``history.csv``: per step the objective, its terms, the stable count and the gains;
- ``convergence.png``; ``report.md``: baseline against tuned per scenario (tanh sign as
  tuned, and the exact sign), the poles under both pole definitions, the targets,
  payload capacities, rollout budget and timings; ``result.json``: the summary;
- ``checkpoint.pkl`` every ``checkpoint_every`` steps: a tune started again with the same
  options in the same directory resumes from it and continues the same history.

Command line: :func:`add_parser` / :func:`cmd_tune`; reproduction: :func:`tuned_gains_from_dir`.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import math
import os
import pathlib
import pickle
import sys
import time
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..io._json import jsonable as _clean
from ..sim._closedloop import SolverConfig
from ..controllers import CONTROLLERS, DEFAULT_OMEGA, controller_class, make_controller
from ..controllers._smc import DEFAULT_EPS
from .._errors import ConfigError
from ..model._params import paper_params
from ..studies._simulate import PLANTS
from ..trajectories._trajectories import paper_trajectory
from ._objective import (
    AGGREGATIONS, DEFAULT_CVAR_ALPHA, DEFAULT_FAIL_PENALTY, DEFAULT_IAE_WEIGHT,
    DEFAULT_SURVIVAL_WEIGHT, DEFAULT_TEMPERATURE, NORMALISATIONS, Objective, Scenario,
    aggregate, parse_scenarios,
)
from ._param import DEFAULT_EPS_FLOOR, DEFAULT_SWITCHING_MAX, FAMILIES, Parameterisation

DEFAULT_STEPS = 200
DEFAULT_LR = 0.3
DEFAULT_CHECKPOINT_EVERY = 10
# Adam's second-moment decay. Near a bound of the sigmoid parameterisation the gradient
# decays exponentially; with the usual 0.999 Adam remembers the larger past gradients for
# ~1000 steps and its steps shrink with them, so a bound (the rigid plant's optimum has
# gamma -> gamma_max) is approached slowly. 0.9 keeps the steps near the learning rate:
# on the rigid plant 0.3770 after 200 steps against 0.3847 with 0.99 (see tuning/README.md).
DEFAULT_B2 = 0.9
OPTIMIZERS = ("adam", "adamw", "adabelief", "sgd")
SCHEDULES = ("cosine", "constant", "exponential")
GRAD_MODES = ("auto", "forward", "reverse")
EXACT_DT = 1e-4  # s: fixed RK4 step of the exact-sign evaluation (adaptive steps stall on sign(S))
CHECKPOINT = "checkpoint.pkl"


# =========================================================================== configuration
@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """Every option of a tune (the CLI flags map one to one). See ``biglide tune --help``."""

    controller: str = "smc-bs"
    plant: str = "elastic"
    measurement: str = "link"
    friction: str = "smooth"
    scenarios: tuple = ()  # () -> T1-T4 x {0, dm_paper}
    objective: str = "mean"
    iae_weight: float = DEFAULT_IAE_WEIGHT
    cvar_alpha: float = DEFAULT_CVAR_ALPHA
    temperature: float = DEFAULT_TEMPERATURE
    fail_penalty: float = DEFAULT_FAIL_PENALTY
    survival_weight: float = DEFAULT_SURVIVAL_WEIGHT
    normalise: str = "total"
    omega: float = DEFAULT_OMEGA  # the pole-placement baseline's bandwidth
    omega_max: float | None = None  # pole bound R; None -> omega_r / 2
    strict: bool = False
    tune_eps: bool = False
    eps: float = DEFAULT_EPS
    eps_floor: float = DEFAULT_EPS_FLOOR
    eps_final: float | None = None  # annealing of the fixed eps, geometric
    switching_max: float = DEFAULT_SWITCHING_MAX
    steps: int = DEFAULT_STEPS
    lr: float = DEFAULT_LR
    optimizer: str = "adam"
    b2: float = DEFAULT_B2  # second-moment decay of adam / adamw / adabelief
    schedule: str = "cosine"
    grad_mode: str = "auto"
    checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY
    capacity_iters: int = 6
    exact_eval: bool = True
    compare: bool = True  # CMA-ES and random search (one seed each) at the tuner's budget

    def check(self):
        for value, what, allowed in (
                (self.controller, "controller", CONTROLLERS), (self.plant, "plant", PLANTS),
                (self.objective, "objective", AGGREGATIONS), (self.normalise, "normalisation", NORMALISATIONS),
                (self.optimizer, "optimizer", OPTIMIZERS), (self.schedule, "schedule", SCHEDULES),
                (self.grad_mode, "gradient mode", GRAD_MODES)):
            if value not in allowed:
                raise ConfigError(f"unknown {what} {value!r}; allowed: {', '.join(allowed)}")
        if self.controller not in FAMILIES:
            raise ConfigError(f"controller {self.controller!r} has no tuning parameterisation")
        if not (isinstance(self.steps, int) and self.steps >= 0):
            raise ConfigError(f"steps = {self.steps!r} must be an integer >= 0")
        if not (isinstance(self.checkpoint_every, int) and self.checkpoint_every >= 1):
            raise ConfigError(f"checkpoint interval {self.checkpoint_every!r} must be an integer >= 1")
        if not (0.0 < self.b2 < 1.0):
            raise ConfigError(f"b2 = {self.b2} must be in (0, 1)")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"learning rate {self.lr} must be finite and > 0")
        if not (math.isfinite(self.eps) and self.eps > 0):
            raise ConfigError(f"eps = {self.eps} m/s must be finite and > 0")
        if self.eps_final is not None:
            if self.tune_eps:
                raise ConfigError("eps annealing applies to a fixed eps: drop --tune-eps or --eps-anneal")
            if not (math.isfinite(self.eps_final) and self.eps_final >= self.eps_floor):
                raise ConfigError(f"annealed eps {self.eps_final} m/s must be >= the floor "
                                  f"{self.eps_floor} m/s")
        if self.tune_eps and self.eps < self.eps_floor:
            raise ConfigError(f"starting eps {self.eps} m/s is below the floor {self.eps_floor} m/s")
        if not (math.isfinite(self.switching_max) and self.switching_max > 0):
            raise ConfigError(f"switching-gain bound {self.switching_max} must be finite and > 0")
        if self.omega_max is not None and not (math.isfinite(self.omega_max) and self.omega_max > 1):
            raise ConfigError(f"pole bound {self.omega_max} rad/s must be finite and > 1")
        if self.capacity_iters < 0:
            raise ConfigError("capacity iterations must be >= 0")
        return self

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["scenarios"] = [list(s) if not isinstance(s, Scenario) else [s.trajectory, s.dm]
                          for s in self.scenarios]
        return d

    def key(self) -> str:
        """A hash of the options that change the optimisation path (checkpoint identity)."""
        d = self.as_dict()
        for k in ("capacity_iters", "exact_eval", "checkpoint_every", "compare"):
            d.pop(k)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


# =========================================================================== set-up
@dataclasses.dataclass
class Problem:
    """What a tuner needs: the objective, the parameterisation, the start point."""

    config: TuneConfig
    params: object
    scenarios: tuple
    param: Parameterisation
    objective: Objective
    raw0: np.ndarray
    radius: float

    def eps_at(self, step: int):
        """The fixed tanh width at ``step`` (annealed geometrically when asked)."""
        c = self.config
        if c.tune_eps or not self.param.has_switching:
            return None
        if c.eps_final is None:
            return float(c.eps)
        if c.steps <= 1:
            return float(c.eps_final)
        frac = min(step, c.steps - 1) / (c.steps - 1)
        return float(c.eps * (c.eps_final / c.eps) ** frac)

    @property
    def final_eps(self):
        return self.eps_at(max(self.config.steps - 1, 0))

    def gains(self, raw, step=None):
        eps = self.final_eps if step is None else self.eps_at(step)
        return self.param.gains(jnp.asarray(raw), eps)


def build_problem(config: TuneConfig, params=None, *, references=None) -> Problem:
    """Parameterisation, objective (with its baseline references) and start point."""
    config.check()
    params = paper_params() if params is None else params
    scen = parse_scenarios(None, params) if not config.scenarios else tuple(
        s if isinstance(s, Scenario) else Scenario(str(s[0]), float(s[1])) for s in config.scenarios)
    radius = 0.5 * float(params.omega_r) if config.omega_max is None else float(config.omega_max)
    ctrl = make_controller(config.controller, params, "tanh")
    poses = tuple(sorted({tuple(np.asarray(paper_trajectory(s.trajectory).start).tolist()) for s in scen}))
    param = Parameterisation(config.controller, ctrl, radius, strict=config.strict,
                             tune_eps=config.tune_eps, eps_floor=config.eps_floor,
                             switching_max=config.switching_max, poses=poses)
    obj = Objective(config.controller, params, config.plant, scen, param,
                    measurement=config.measurement, friction=config.friction,
                    iae_weight=config.iae_weight, aggregation=config.objective,
                    temperature=config.temperature, cvar_alpha=config.cvar_alpha,
                    fail_penalty=config.fail_penalty, survival_weight=config.survival_weight,
                    normalise=config.normalise, omega=config.omega, references=references)
    # Start at pole placement (for PID: a triple pole at each axis' lightest effective mass,
    # the parameterisation's reference; retracted if infeasible at another pose); eps as set.
    if config.controller.startswith("pid"):
        g0 = param.gains(jnp.asarray(param.raw_from_gains(param.start_gains(config.omega))))
    else:
        g0 = ctrl.default_gains(config.omega, jnp.asarray(poses[0]))
    if param.has_switching:
        g0 = g0.replace(eps=jnp.full(2, float(config.eps)))
    radius_ok = param.feasible(g0, strict=False)
    if not radius_ok:
        raise ConfigError(f"the pole-placement start (omega = {config.omega:g} rad/s) is outside the "
                          f"pole bound {radius:g} rad/s; lower --omega")
    raw0 = param.raw_from_gains(g0)
    return Problem(config, params, scen, param, obj, raw0, radius)


def make_optimizer(config: TuneConfig):
    import optax

    n = max(config.steps, 1)
    if config.schedule == "cosine":
        lr = optax.cosine_decay_schedule(config.lr, n, alpha=0.1)
    elif config.schedule == "exponential":
        lr = optax.exponential_decay(config.lr, n, 0.1)
    else:
        lr = optax.constant_schedule(config.lr)
    b2 = config.b2
    opt = {"adam": lambda s: optax.adam(s, b2=b2), "adamw": lambda s: optax.adamw(s, b2=b2),
           "adabelief": lambda s: optax.adabelief(s, b2=b2),
           "sgd": lambda s: optax.sgd(s, momentum=0.9)}[config.optimizer](lr)
    return opt, lr


# =========================================================================== gradient mode
def measure_costs(problem: Problem, raw, modes=("forward", "reverse"), repeats: int = 3) -> dict:
    """Wall time of one batch of forward rollouts and of one gradient per mode (compiled).

    Returns ``{"forward_rollout_s", "rollout_compile_s", "<mode>_grad_s", "<mode>_ratio",
    "<mode>_compile_s"}`` (the compile times include the first run);
    every evaluation counts its rollouts in ``problem.objective.rollouts``.
    """
    obj, eps = problem.objective, problem.eps_at(0)
    out = {}
    t0 = time.perf_counter()
    obj.per_scenario(raw, eps)
    out["rollout_compile_s"] = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        obj.per_scenario(raw, eps)
        ts.append(time.perf_counter() - t0)
    out["forward_rollout_s"] = float(np.median(ts))
    for mode in modes:
        t0 = time.perf_counter()
        obj.value_and_grad(raw, eps, mode)
        out[f"{mode}_compile_s"] = time.perf_counter() - t0
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            obj.value_and_grad(raw, eps, mode)
            ts.append(time.perf_counter() - t0)
        out[f"{mode}_grad_s"] = float(np.median(ts))
        out[f"{mode}_ratio"] = out[f"{mode}_grad_s"] / out["forward_rollout_s"]
    return out


# =========================================================================== the tuner
def _terms(problem: Problem, J, aux) -> dict:
    """The objective's terms, averaged over the scenarios (mean aggregation: they sum to it)."""
    obj = problem.objective
    ok = aux["failure"] == 0
    s_iae, s_isv = np.asarray(obj._s_iae), np.asarray(obj._s_isv)
    iae_t = np.where(ok, obj.iae_weight * aux["iae"] / s_iae, 0.0)
    isv_t = np.where(ok, (1 - obj.iae_weight) * aux["isv"] / s_isv, 0.0)
    fail_t = np.where(ok, 0.0, J)
    return dict(iae_term=float(np.mean(iae_t)), isv_term=float(np.mean(isv_t)),
                fail_term=float(np.mean(fail_t)), stable=int(np.sum(ok)),
                iae_stable_sum=float(np.sum(np.where(ok, aux["iae"], 0.0))),
                isv_stable_sum=float(np.sum(np.where(ok, aux["isv"], 0.0))))


def _gain_columns(gains) -> dict:
    d = gains.as_dict()
    return {f"{k}_{ax}": float(v[i]) for k, v in d.items() for i, ax in enumerate("xy")}


def _save_checkpoint(path: pathlib.Path, state: dict):
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as fh:
        pickle.dump(state, fh)
    os.replace(tmp, path)


def _load_checkpoint(path: pathlib.Path, config: TuneConfig):
    if not path.is_file():
        return None
    with open(path, "rb") as fh:
        state = pickle.load(fh)
    if state.get("key") != config.key():
        raise ConfigError(f"{path} was written by a tune with other options; run with the same "
                          "options to resume it, or pass --fresh to start again")
    return state


def optimise(problem: Problem, *, out_dir=None, resume: bool = True, progress: bool = True,
             callback: Callable | None = None, log=None, measure: bool = True) -> dict:
    """Run the gradient tuner; returns the state (history, best raw, timings, rollouts).

    ``callback(step, row)`` is called after each step (it may raise to interrupt: the
    last checkpoint then lets a new call resume). ``measure=False`` skips the timing of
    the gradient against the forward rollouts (then ``grad_mode`` must not be ``auto``).
    """
    import optax

    cfg, obj = problem.config, problem.objective
    out = pathlib.Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    ck_path = out / CHECKPOINT if out is not None else None
    opt, lr_fn = make_optimizer(cfg)
    state = _load_checkpoint(ck_path, cfg) if (resume and ck_path is not None) else None
    if state is not None:
        raw = jnp.asarray(state["raw"])
        opt_state = jax.tree.map(jnp.asarray, state["opt_state"])
        if log:
            log(f"resuming from {ck_path} at step {state['step']} of {cfg.steps}")
        obj.rollouts += state["rollouts"]  # this process's references plus the checkpointed run's
        state["resumed_at"] = state["step"]
    else:
        raw = jnp.asarray(problem.raw0)
        opt_state = opt.init(raw)
        state = dict(key=cfg.key(), step=0, history=[], best=None, rollouts=obj.rollouts,
                     timings={}, grad_mode=None, elapsed_s=0.0, resumed_at=None)
    # Gradient mode: by measurement (auto) or as given.
    if state["grad_mode"] is None and not measure:
        if cfg.grad_mode == "auto":
            raise ConfigError("grad_mode auto needs the measurement")
        state["grad_mode"] = cfg.grad_mode
    if state["grad_mode"] is None:
        if cfg.grad_mode == "auto":
            costs = measure_costs(problem, raw)
            mode = min(("forward", "reverse"), key=lambda m: costs[f"{m}_grad_s"])
        else:
            costs = measure_costs(problem, raw, modes=(cfg.grad_mode,))
            mode = cfg.grad_mode
        state["timings"] = costs
        state["grad_mode"] = mode
        state["rollouts"] = obj.rollouts
    mode = state["grad_mode"]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=cfg.steps, initial=state["step"], desc=f"tune {cfg.controller}",
                   unit="step", file=sys.stderr)
    t_run = time.perf_counter()
    elapsed0 = state["elapsed_s"]

    def checkpoint():
        if ck_path is None:
            return
        snap = dict(state, raw=np.asarray(raw), opt_state=jax.tree.map(np.asarray, opt_state),
                    elapsed_s=elapsed0 + time.perf_counter() - t_run, rollouts=obj.rollouts)
        _save_checkpoint(ck_path, snap)

    try:
        while state["step"] < cfg.steps:
            k = state["step"]
            eps = problem.eps_at(k)
            t0 = time.perf_counter()
            val, grad, J, aux = obj.value_and_grad(raw, eps, mode)
            dt = time.perf_counter() - t0
            gains = problem.param.gains(raw, eps)
            row = dict(step=k, objective=val, **_terms(problem, J, aux), lr=float(lr_fn(k)),
                       grad_norm=float(np.linalg.norm(grad)), nonfinite_zeroed=obj.nonfinite_grad_entries,
                       rollouts=obj.rollouts,
                       wall_s=round(elapsed0 + time.perf_counter() - t_run, 3), step_s=round(dt, 4),
                       **_gain_columns(gains))
            state["history"].append(row)
            if state["best"] is None or val < state["best"]["objective"]:
                state["best"] = dict(objective=val, raw=np.asarray(raw), step=k)
            updates, opt_state = opt.update(jnp.asarray(grad), opt_state, raw)
            raw = optax.apply_updates(raw, updates)
            state["step"] = k + 1
            state["rollouts"] = obj.rollouts
            if bar is not None:
                bar.set_postfix(objective=f"{val:.4g}", stable=f"{row['stable']}/{obj.n}")
                bar.update(1)
            if state["step"] % cfg.checkpoint_every == 0 or state["step"] == cfg.steps:
                checkpoint()
            if callback is not None:
                callback(k, row)
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
        raise
    if bar is not None:
        bar.close()
    state["raw"] = np.asarray(raw)
    state["elapsed_s"] = elapsed0 + time.perf_counter() - t_run
    state["rollouts"] = obj.rollouts
    return state


def final_raw(problem: Problem, state: dict) -> tuple[np.ndarray, str]:
    """The tuned point: the best evaluated iterate (or the last one under eps annealing)."""
    if problem.config.eps_final is not None or state["best"] is None:
        return np.asarray(state["raw"]), "last iterate (eps annealed)"
    # the last update was never evaluated: evaluate it and keep the better
    v_last, _, _ = problem.objective.value(state["raw"], problem.final_eps)
    if v_last < state["best"]["objective"]:
        return np.asarray(state["raw"]), f"last iterate (objective {v_last:.6g})"
    b = state["best"]
    return np.asarray(b["raw"]), f"best iterate, step {b['step']} (objective {b['objective']:.6g})"


# =========================================================================== evaluation
def _rows_summary(rows) -> dict:
    ok = [r["stable"] for r in rows]
    return dict(stable=int(sum(ok)), n=len(rows))


def payload_capacity_gains(params, kind, name, gains_per_traj: dict, *, dm_max, iters=6,
                           measurement="link", sign="tanh", solver=SolverConfig(), counter=None):
    """Per trajectory, the largest dm in [0, dm_max] tracked stably (-1: unstable at 0):
    the batched trisection of ``biglide reproduce`` with one gain set per trajectory name."""
    from ..studies._reproduce import payload_capacity

    return payload_capacity(params, kind, name, dm_max=dm_max, iters=iters, measurement=measurement,
                            gains=gains_per_traj, sign=sign, solver=solver, counter=counter)


def targets(base_rows, tuned_rows, cap_base, cap_tuned) -> dict:
    """Issue 5's item 6 over the scenarios where the baseline is stable."""
    sel = [i for i, r in enumerate(base_rows) if r["stable"]]
    stable_ok = all(tuned_rows[i]["stable"] for i in sel)
    out = dict(baseline_stable=len(sel), tuned_stable=sum(r["stable"] for r in tuned_rows),
               n=len(base_rows), stable_where_baseline_stable=stable_ok)
    if sel and stable_ok:
        iae_b = sum(base_rows[i]["iae_x"] + base_rows[i]["iae_y"] for i in sel)
        iae_t = sum(tuned_rows[i]["iae_x"] + tuned_rows[i]["iae_y"] for i in sel)
        isv_b = sum(base_rows[i]["isv_1"] + base_rows[i]["isv_2"] for i in sel)
        isv_t = sum(tuned_rows[i]["isv_1"] + tuned_rows[i]["isv_2"] for i in sel)
        out.update(iae_ratio=iae_t / iae_b, isv_ratio=isv_t / isv_b,
                   iae_met=iae_t <= iae_b / 3, isv_met=isv_t <= 1.5 * isv_b)
    elif not sel:
        out.update(iae_ratio=None, isv_ratio=None, iae_met=None, isv_met=None,
                   note="the baseline is stable in no scenario: the IAE/ISV targets are vacuous")
    else:
        out.update(iae_ratio=None, isv_ratio=None, iae_met=False, isv_met=False)
    out.update(capacity_baseline=cap_base, capacity_tuned=cap_tuned,
               capacity_met=(cap_tuned is None or cap_base is None) or cap_tuned >= cap_base - 1e-12)
    return out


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
    """Criteria rows per gain set and scenario through ``biglide eval`` (``_eval.evaluate``)."""
    from ..studies._eval import evaluate, parse_gain_table, read_table

    cfg = problem.config
    table = parse_gain_table(read_table(table_path), cfg.controller, source=str(table_path))
    trajs = sorted({s.trajectory for s in problem.scenarios})
    dms = sorted({s.dm for s in problem.scenarios})
    res = evaluate(cfg.controller, table, trajectories=trajs, dms=dms, params=problem.params,
                   plant=cfg.plant, measurement=cfg.measurement, sign=sign, solver=solver)
    by = {(r["gain_id"], r["trajectory"], r["dm"]): r for r in res["rows"]}
    out = {}
    for i, name in enumerate(names):
        out[name] = [dict(by[(i, s.trajectory, float(s.dm))], t_end=float("nan")) for s in problem.scenarios]
    return out, res["rollouts"]


def evaluate_result(problem: Problem, gains, out_dir, *, counter, log=None) -> dict:
    """Baseline against tuned per scenario, evaluated independently of the objective by
    ``biglide eval``'s code on ``DIR/gains.csv``: tanh (as tuned) and exact sign; capacities.

    A PID baseline follows each start pose's effective mass (one gain set per trajectory),
    which a gain table cannot express: it is evaluated with ``run_batch`` instead.
    """
    cfg, obj, params = problem.config, problem.objective, problem.params
    out = pathlib.Path(out_dir)
    ev = {}
    t0 = time.perf_counter()
    pid = cfg.controller.startswith("pid")
    rows = {"tuned": gains.as_dict()}
    if not pid:
        rows = {"baseline": obj.baseline_gains[0].as_dict(), **rows}
    names = write_gain_table(out / "gains.csv", rows)
    signs = ["tanh"] + (["exact"] if cfg.exact_eval and problem.param.has_switching else [])
    for sign in signs:
        sol = SolverConfig() if sign == "tanh" else SolverConfig(
            solver="rk4", dt=EXACT_DT, max_steps=int(round(obj.horizon / EXACT_DT)) + 10)
        if sign == "exact" and log:
            log(f"exact-sign evaluation (fixed RK4 step {EXACT_DT:g} s)")
        res, n = _eval_rows(problem, out / "gains.csv", names, sign=sign, solver=sol)
        counter[0] += n
        if pid:
            res["baseline"] = obj.evaluate(obj.baseline_gains, sign=sign, solver=sol)
        ev[sign] = dict(baseline=res["baseline"], tuned=res["tuned"])
    ev["eval_s"] = time.perf_counter() - t0
    base_rows, tuned_rows = ev["tanh"]["baseline"], ev["tanh"]["tuned"]
    # Payload capacity (the study of `biglide reproduce`), on the trajectories of the set.
    cap = {}
    if cfg.capacity_iters > 0:
        t0 = time.perf_counter()
        names = sorted({s.trajectory for s in problem.scenarios})
        ctrl = obj.ctrl
        base = {t: ctrl.default_gains(cfg.omega, paper_trajectory(t).start) for t in names}
        tuned = {t: gains for t in names}
        dm_max = float(params.dm_paper)
        for label, g in (("baseline", base), ("tuned", tuned)):
            per = payload_capacity_gains(params, cfg.plant, cfg.controller, g, dm_max=dm_max,
                                         iters=cfg.capacity_iters, measurement=cfg.measurement,
                                         counter=counter)
            cap[label] = dict(per_trajectory=per, capacity=min(per.values()))
        cap["dm_max"] = dm_max
        # beyond the study's range, for information: up to three times the paper's payload
        ext = {}
        for label, g in (("baseline", base), ("tuned", tuned)):
            per = payload_capacity_gains(params, cfg.plant, cfg.controller, g, dm_max=3 * dm_max,
                                         iters=cfg.capacity_iters, measurement=cfg.measurement,
                                         counter=counter)
            ext[label] = dict(per_trajectory=per, capacity=min(per.values()))
        cap["extended"] = dict(dm_max=3 * dm_max, **ext)
        cap["seconds"] = time.perf_counter() - t0
    ev["capacity"] = cap
    ev["targets"] = targets(base_rows, tuned_rows, cap.get("baseline", {}).get("capacity"),
                            cap.get("tuned", {}).get("capacity"))
    return ev


# =========================================================================== black-box baselines
def compare_blackbox(problem: Problem, history, budget: int, *, seed: int = 0, log=None) -> dict:
    """CMA-ES and random search on the same objective, constraint and rollout budget."""
    from . import _baselines as bb

    n = problem.objective.n
    out = dict(budget=int(budget), seed=seed)
    best, trace = np.inf, []
    for k, row in enumerate(history[: max(budget // n, 1)]):
        best = min(best, row["objective"])
        trace.append(dict(rollouts=(k + 1) * n, objective=row["objective"], best=best))
    out["gradient"] = dict(best=float(best), trace=trace)
    t0 = time.perf_counter()
    try:
        import cma  # noqa: F401
        if log:
            log(f"CMA-ES at the same budget ({budget} rollouts)")
        r = bb.cma_es(problem, budget, seed=seed)
        out["cma-es"] = dict(best=float(r["best"]), trace=r["trace"], seconds=r["seconds"],
                             sigma0=r["sigma0"], popsize=r["popsize"])
    except ImportError:
        out["cma-es"] = None
    if log:
        log(f"random search at the same budget ({budget} rollouts)")
    r = bb.random_search(problem, budget, seed=seed)
    out["random"] = dict(best=float(r["best"]), trace=r["trace"], seconds=r["seconds"], box=r["box"])
    out["seconds"] = time.perf_counter() - t0
    others = [out[m]["best"] for m in ("cma-es", "random") if out[m] is not None]
    out["gradient_lowest"] = bool(all(out["gradient"]["best"] < v for v in others))
    return out


def comparison_figure(comp: dict, baseline_objective, path, title):
    from ..io._plotting import plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for m, c in (("gradient", "C0"), ("cma-es", "C1"), ("random", "C2")):
        r = comp.get(m)
        if not r:
            continue
        ax.plot([t["rollouts"] for t in r["trace"]], [t["best"] for t in r["trace"]], color=c,
                lw=2 if m == "gradient" else 1.2, label=m)
    ax.axhline(baseline_objective, color="k", ls=":", lw=1, label="pole-placement baseline")
    ax.set_yscale("log")
    ax.set(xlabel="rollouts (a gradient counts as the rollouts it differentiates)",
           ylabel="best objective so far", title=title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# =========================================================================== outputs
def _poles_json(poles: dict) -> dict:
    return {k: [[[float(z.real), float(z.imag)] for z in row] for row in np.asarray(v)]
            for k, v in poles.items()}


def _max_abs(poles: dict) -> float:
    return float(max(np.max(np.abs(np.asarray(v))) for v in poles.values()))


def _max_re(poles: dict) -> float:
    return float(max(np.max(np.asarray(v).real) for v in poles.values()))


def write_history(path, history: Sequence[dict]):
    if not history:
        pathlib.Path(path).write_text("step,objective\n")
        return
    cols = list(history[0].keys())
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        for r in history:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})


def read_history(path) -> list[dict]:
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    ints = ("step", "stable", "rollouts", "nonfinite_zeroed")
    return [{k: float(v) if k not in ints else int(float(v)) for k, v in r.items()}
            for r in rows]


def convergence_figure(history, baseline_objective, path, title):
    from ..io._plotting import plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    if history:
        steps = [r["step"] for r in history]
        ax1.plot(steps, [r["objective"] for r in history], "C0-", label="objective")
        best = np.minimum.accumulate([r["objective"] for r in history])
        ax1.plot(steps, best, "C1--", label="best so far")
        ax1.axhline(baseline_objective, color="k", ls=":", lw=1, label="pole-placement baseline")
        ax1.set_yscale("log")
        ax1.set(xlabel="step", ylabel="objective", title=title)
        ax1.legend(fontsize=8)
        ax1.grid(alpha=0.3, which="both")
        ax2.plot(steps, [r["iae_term"] for r in history], label="IAE term")
        ax2.plot(steps, [r["isv_term"] for r in history], label="ISV term")
        ax2b = ax2.twinx()
        ax2b.plot(steps, [r["stable"] for r in history], "k:", label="stable scenarios")
        ax2b.set_ylabel("stable scenarios")
        ax2.set(xlabel="step", ylabel="term (mean over scenarios)", title="terms")
        ax2.legend(fontsize=8, loc="upper left")
        ax2b.legend(fontsize=8, loc="upper right")
        ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(v, d=4):
    if v is None:
        return "n/a"
    if isinstance(v, float) and not math.isfinite(v):
        return "fail"
    return f"{v:.{d}g}"


def _gains_line(d: dict) -> str:
    return ", ".join(f"{k} = [{v[0]:.5g}, {v[1]:.5g}]" for k, v in d.items())


def _poles_line(poles: dict) -> str:
    parts = []
    for label, P in poles.items():
        P = np.asarray(P)
        axes = []
        for i, row in enumerate(P):
            axes.append(f"{'xy'[i]}: " + ", ".join(
                f"{z.real:.4g}{z.imag:+.4g}j" if abs(z.imag) > 1e-9 else f"{z.real:.4g}" for z in row))
        parts.append((f"{label}: " if len(poles) > 1 or label != "nominal" else "") + "; ".join(axes))
    return " | ".join(parts)


def write_report(path, problem: Problem, result: dict):
    cfg, obj = problem.config, problem.objective
    ev = result["evaluation"]
    tg = ev["targets"]
    lines = [
        f"# Gain tuning: {cfg.controller} on the {cfg.plant} plant",
        "",
        f"Generated by `biglide tune` in {result['seconds']:.0f} s ({result['rollouts']} rollouts "
        "in all)"
        + (f", resumed from the checkpoint at step {result['resumed_at']} (the optimisation time and "
           "rollouts include the interrupted run's up to that checkpoint)" if result.get("resumed_at") is not None
           else "")
        + ". Every number below was computed in this run.",
        "",
        "## Set-up",
        "",
        f"- Plant: {cfg.plant} ({cfg.measurement} measurement, {cfg.friction} friction); the controller "
        "uses the nominal model without payload.",
        f"- Scenarios ({obj.n}): " + ", ".join(s.label for s in problem.scenarios) + ".",
        f"- Objective: `{cfg.objective}` over the scenarios of J_s = w IAE_s / IAE_ref + (1 - w) "
        f"ISV_s / ISV_ref with w = {cfg.iae_weight:g}; normalisation `{cfg.normalise}` "
        f"(IAE_ref = {obj.iae_scale:.4g} m s, ISV_ref = {obj.isv_scale:.4g} N² s, the means of the "
        "references below); a failed rollout costs "
        f"{cfg.fail_penalty:g} (1 + {cfg.survival_weight:g} (1 - t*/T)) with t* its differentiable "
        "failure time."
        + (f" Smooth-max temperature {cfg.temperature:g}." if cfg.objective == "worst" else "")
        + (f" CVaR level alpha = {cfg.cvar_alpha:g}." if cfg.objective == "cvar" else ""),
        f"- Sign: tanh(S / eps) for tuning, eps "
        + (f"tuned above the floor {cfg.eps_floor:g} m/s" if cfg.tune_eps else
           (f"annealed from {cfg.eps:g} to {cfg.eps_final:g} m/s" if cfg.eps_final is not None
            else f"fixed at {cfg.eps:g} m/s"))
        + ("" if problem.param.has_switching else " (no switching term in this controller)") + ".",
        f"- Constraint by construction: every nominal pole has Re p < 0 and |p| <= {problem.radius:g} rad/s "
        f"({'strict: the switching term counts with its linear gain gamma/eps' if cfg.strict else 'on the linear part, as the paper tunes it'}). "
        + (f"Switching gain bounded by {cfg.switching_max:g} m/s² (non-strict)." if problem.param.has_switching
           and not cfg.strict else ""),
        f"- Optimiser: {cfg.optimizer}" + (f" (b2 = {cfg.b2:g})" if cfg.optimizer != "sgd" else " (momentum 0.9)")
        + f", learning rate {cfg.lr:g} with a {cfg.schedule} schedule, "
        f"{cfg.steps} steps, started at pole placement (omega = {cfg.omega:g} rad/s); the result is the "
        f"{result['selected']}.",
        f"- Gradient: {result['grad_mode']} mode ({'chosen by measurement' if cfg.grad_mode == 'auto' else 'as asked'}).",
        "",
        "### References of the normalisation",
        "",
        "| scenario | IAE_ref (m s) | ISV_ref (N² s) | source |",
        "|---|---|---|---|",
    ]
    for s, r in zip(problem.scenarios, obj.references):
        lines.append(f"| {s.label} | {_fmt(r['iae'])} | {_fmt(r['isv'])} | {r['source']} |")
    bl, tu = result["baseline_gains"], result["gains"]
    lines += [
        "",
        "## Result",
        "",
        f"- Baseline (pole placement): {_gains_line(bl)}"
        + (" (at the first start pose; PID gains follow each start pose's effective mass)"
           if cfg.controller.startswith("pid") else ""),
        f"- Tuned: {_gains_line(tu)}",
        f"- Objective: baseline {result['baseline_objective']:.6g}, tuned {result['objective']:.6g}.",
        "",
        "### Poles",
        "",
        "| gains | definition | poles (rad/s) | max abs | max Re | within the bound |",
        "|---|---|---|---|---|---|",
    ]
    for label in ("baseline", "tuned"):
        for defn in ("linear", "strict"):
            P = result["poles_all"][label][defn]
            if P is None:
                continue
            ok = _max_re(P) < 0 and _max_abs(P) <= problem.radius * (1 + 1e-7)
            lines.append(f"| {label} | {defn} | {_poles_line(P)} | {_max_abs(P):.4g} | {_max_re(P):.4g} | "
                         f"{'yes' if ok else 'no'} |")
    if problem.param.has_switching:
        lines += ["",
                  "`linear`: the poles of the linear part (K and beta for smc-bs, lam and k for smc), "
                  "the paper's definition and the default constraint. `strict`: the same with the "
                  "boundary layer's slope near S = 0 added (beta + gamma/eps, k + eta/eps); the "
                  "exact sign has an infinite slope there."]
    for sign in ("tanh", "exact"):
        if sign not in ev:
            continue
        b, t = ev[sign]["baseline"], ev[sign]["tuned"]
        title = "tanh sign, as tuned" if sign == "tanh" else (
            f"exact sign (fixed-step RK4, dt = {EXACT_DT:g} s: adaptive steps stall on sign(S))")
        lines += ["", f"### Per scenario: {title}", "",
                  "| scenario | baseline IAE (m s) | tuned IAE | baseline ISV (N² s) | tuned ISV | baseline | tuned |",
                  "|---|---|---|---|---|---|---|"]
        for s, rb, rt in zip(problem.scenarios, b, t):
            def st(r):
                if r["stable"]:
                    return "stable"
                t = r.get("t_end", float("nan"))
                return r["failure"] + (f" ({t:.3f} s)" if math.isfinite(t) else "")
            lines.append(f"| {s.label} | {_fmt(rb['iae_x'] + rb['iae_y'])} | {_fmt(rt['iae_x'] + rt['iae_y'])} | "
                         f"{_fmt(rb['isv_1'] + rb['isv_2'])} | {_fmt(rt['isv_1'] + rt['isv_2'])} | {st(rb)} | {st(rt)} |")
        lines.append(f"| stable | | | | | {sum(r['stable'] for r in b)}/{len(b)} | {sum(r['stable'] for r in t)}/{len(t)} |")
    cap = ev.get("capacity") or {}
    lines += ["", "## Targets (issue 5, item 6)", "",
              "Evaluated independently of the objective by `biglide eval`'s code (`_eval.evaluate`) on "
              f"`gains.csv` with the tanh sign as tuned; to repeat: `biglide eval --controller {cfg.controller} "
              f"--gains {result['out']}/gains.csv --plant {cfg.plant} --out eval.csv`"
              + (" (gain_id 0 the baseline, 1 the tuned gains)." if not cfg.controller.startswith("pid")
                 else " (gain_id 0 the tuned gains; the PID baseline, one gain set per start pose, runs "
                      "through `run_batch`).")
              + " Payload capacity: the batched trisection of `biglide reproduce` with these gains.", "",
              "| target | value | met |", "|---|---|---|",
              f"| stable in every scenario where the baseline is stable | baseline {tg['baseline_stable']}/{tg['n']}, "
              f"tuned {tg['tuned_stable']}/{tg['n']} | {'yes' if tg['stable_where_baseline_stable'] else 'no'}"
              + (" (vacuous)" if tg["baseline_stable"] == 0 else "") + " |"]
    if tg.get("iae_ratio") is not None:
        lines += [f"| summed IAE <= 1/3 of the baseline's (over those scenarios) | {tg['iae_ratio']:.4f} | "
                  f"{'yes' if tg['iae_met'] else 'no'} |",
                  f"| summed ISV <= 1.5 x the baseline's | {tg['isv_ratio']:.4f} | {'yes' if tg['isv_met'] else 'no'} |"]
    else:
        lines += [f"| summed IAE <= 1/3, summed ISV <= 1.5 x the baseline's | "
                  f"{tg.get('note', 'tuned unstable where the baseline is stable')} | "
                  f"{'vacuous' if tg['baseline_stable'] == 0 else 'no'} |"]
    if cap:
        lines.append(f"| payload capacity >= the baseline's (kg, over [0, {cap['dm_max']:g}], -1: unstable at 0) | "
                     f"baseline {cap['baseline']['capacity']:.3f}, tuned {cap['tuned']['capacity']:.3f} | "
                     f"{'yes' if tg['capacity_met'] else 'no'} |")
    comp = result.get("comparison")
    if comp:
        g = comp["gradient"]["best"]
        lines.append(f"| at the same rollout budget ({comp['budget']}), a lower objective than CMA-ES and random "
                     f"search | gradient {g:.6g}, CMA-ES "
                     + (f"{comp['cma-es']['best']:.6g}" if comp["cma-es"] else "n/a (cma not installed)")
                     + f", random {comp['random']['best']:.6g} | {'yes' if comp['gradient_lowest'] else 'no'} |")
    if cap:
        lines += ["", "Payload capacity per trajectory (kg; batched trisection of `biglide reproduce`, "
                  f"{cfg.capacity_iters} rounds):", "",
                  "| gains | " + " | ".join(cap["baseline"]["per_trajectory"]) + " | capacity |",
                  "|---|" + "---|" * (len(cap["baseline"]["per_trajectory"]) + 1)]
        for label in ("baseline", "tuned"):
            per = cap[label]["per_trajectory"]
            lines.append(f"| {label} | " + " | ".join(f"{v:.3f}" for v in per.values())
                         + f" | {cap[label]['capacity']:.3f} |")
        ext = cap.get("extended")
        if ext:
            for label in ("baseline", "tuned"):
                per = ext[label]["per_trajectory"]
                lines.append(f"| {label}, over [0, {ext['dm_max']:.3g}] | " + " | ".join(f"{v:.3f}" for v in per.values())
                             + f" | {ext[label]['capacity']:.3f} |")
            lines += ["", f"(The last two rows search up to three times the paper's payload, beyond the study's "
                      f"range, for information; {ext['dm_max']:.3g} means at least that much.)"]
    tm = result["timings"]
    if comp:
        lines += ["", "### Gradient against black-box optimisers", "",
                  f"Same objective, same constrained parameters (every candidate feasible), same start "
                  f"(pole placement) and {comp['budget']} rollouts each (seed {comp['seed']}; CMA-ES "
                  + (f"sigma0 = {comp['cma-es']['sigma0']:g}, population {comp['cma-es']['popsize']}; "
                     if comp["cma-es"] else "")
                  + f"random search uniform in [-{comp['random']['box']:g}, {comp['random']['box']:g}] per raw "
                  "parameter). `tuning/compare.py` repeats this over several seeds.", "",
                  "| optimiser | best objective | wall time (s) |", "|---|---|---|",
                  f"| gradient ({result['grad_mode']} mode) | {comp['gradient']['best']:.6g} | {result['optimise_s']:.1f} |"]
        if comp["cma-es"]:
            lines.append(f"| CMA-ES | {comp['cma-es']['best']:.6g} | {comp['cma-es']['seconds']:.1f} |")
        lines += [f"| random search | {comp['random']['best']:.6g} | {comp['random']['seconds']:.1f} |", "",
                  "![comparison](compare.png)"]
    lines += ["", "## Rollout budget and timings", "",
              f"- Rollouts: {result['rollouts']} in all; the optimisation used {result['tune_rollouts']} "
              f"({cfg.steps} gradient steps x {obj.n} scenarios; a gradient counts as the rollouts it "
              "differentiates), the rest went to the references, the mode measurement, the final "
              "evaluations, the capacity study"
              + (f" and the black-box comparison ({comp['rollouts']})" if comp else "") + ".",
              f"- One batch of {obj.n} forward rollouts: {tm['forward_rollout_s'] * 1e3:.1f} ms (compiled)."]
    for m in ("forward", "reverse"):
        if f"{m}_grad_s" in tm:
            lines.append(f"- One {m}-mode gradient over the same batch: {tm[f'{m}_grad_s'] * 1e3:.1f} ms = "
                         f"**{tm[f'{m}_ratio']:.1f} x** the forward rollouts (compile {tm[f'{m}_compile_s']:.1f} s).")
    lines += [f"- Optimisation wall time {result['optimise_s']:.1f} s; evaluation {ev['eval_s']:.1f} s; capacity "
              f"{cap.get('seconds', 0.0):.1f} s.", "",
              "## Convergence", "", "![convergence](convergence.png)", ""]
    if result.get("notes"):
        lines += ["## Notes", ""] + [f"- {n}" for n in result["notes"]] + [""]
    pathlib.Path(path).write_text("\n".join(lines))


def _sum_ratios(base, tuned):
    """Summed IAE and ISV of ``tuned`` over ``base``, over the scenarios where both are stable."""
    sel = [i for i in range(len(base)) if base[i]["stable"] and tuned[i]["stable"]]
    if not sel:
        return None, None
    f = lambda rows, a, b: sum(rows[i][a] + rows[i][b] for i in sel)
    return (f(tuned, "iae_x", "iae_y") / f(base, "iae_x", "iae_y"),
            f(tuned, "isv_1", "isv_2") / f(base, "isv_1", "isv_2"))


def _notes(problem: Problem, ev: dict) -> list[str]:
    notes = []
    cfg = problem.config
    if "exact" in ev:
        ri, rs = _sum_ratios(ev["exact"]["baseline"], ev["exact"]["tuned"])
        nb, nt = (sum(r["stable"] for r in ev["exact"][k]) for k in ("baseline", "tuned"))
        txt = (f"With the exact sign (not what was tuned) the baseline is stable in {nb}, the tuned gains in "
               f"{nt} of {len(ev['exact']['tuned'])} scenarios")
        if ri is not None:
            txt += (f"; over the scenarios stable for both, summed IAE x {ri:.3g} and summed ISV x {rs:.3g} "
                    "the baseline's")
            if rs > 1.5:
                txt += (": a large switching gain chatters at the solver step once the boundary layer is "
                        "gone; for a discontinuous sign tune with --eps-anneal or a lower --switching-max")
        notes.append(txt + ".")
    b = ev["tanh"]["baseline"]
    t = ev["tanh"]["tuned"]
    if not any(r["stable"] for r in b):
        notes.append(f"The pole-placement baseline is unstable in every scenario on the {cfg.plant} plant; "
                     "its criteria are normalised by the baseline's on the rigid plant, and the targets "
                     "relative to the baseline are vacuous here. What the tuner adds is stability: "
                     f"{sum(r['stable'] for r in t)}/{len(t)} scenarios.")
    fails = [s.label for s, r in zip(problem.scenarios, t) if not r["stable"]]
    if fails:
        notes.append("Tuned gains still fail in: " + ", ".join(
            f"{s} ({r['failure']})" for s, r in zip((x.label for x in problem.scenarios), t) if not r["stable"]) + ".")
        if cfg.plant == "elastic" and any("no_equilibrium" in r["failure"] for r in t):
            notes.append("`no_equilibrium`: no closed-loop rest state holds the start pose. With link "
                         "measurement and no integral action, holding the payload needs a static "
                         "stiffness (switching gain) that the lightly damped joint does not allow "
                         "together with stability at dm = 0; at y = 0.025 m the payload demands "
                         "23.4 m/s² of the switching term.")
    return notes


def run_tune(config: TuneConfig, out_dir, *, params=None, resume=True, progress=True,
             callback=None, log=None) -> dict:
    """Tune, evaluate and write every output into ``out_dir``; returns the summary dict."""
    t_start = time.perf_counter()
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not resume and (out / CHECKPOINT).exists():
        (out / CHECKPOINT).unlink()
    problem = build_problem(config, params)
    obj = problem.objective
    if log:
        log(f"{config.controller} on the {config.plant} plant, {obj.n} scenarios; references from "
            + ", ".join(sorted({r['source'] for r in obj.references})))
    base_val, base_J, _ = obj.value_gains(obj.baseline_gains)
    state = optimise(problem, out_dir=out, resume=resume, progress=progress, callback=callback, log=log)
    tune_rollouts = config.steps * obj.n
    raw, selected = final_raw(problem, state)
    gains = problem.gains(raw)
    tuned_val, tuned_J, _ = obj.value(raw, problem.final_eps)
    counter = [0]
    ev = evaluate_result(problem, gains, out, counter=counter, log=log)
    comp = None
    if config.compare and config.steps > 0:
        before = obj.rollouts
        comp = compare_blackbox(problem, state["history"], tune_rollouts, log=log)
        comp["rollouts"] = obj.rollouts - before
        comparison_figure(comp, base_val, out / "compare.png",
                          f"{config.controller}, {config.plant} plant: same objective, constraint, budget")
    rollouts = obj.rollouts + counter[0]
    base_g = obj.baseline_gains[0]
    par = problem.param
    if config.controller.startswith("pid"):
        base_lin = {}
        for P in par.poses:
            g = obj.ctrl.default_gains(config.omega, jnp.asarray(P))
            base_lin[f"start ({P[0]:g}, {P[1]:g})"] = np.asarray(obj.ctrl.poles(g, jnp.asarray(P)))
    else:
        base_lin = par.poles(base_g, strict=False)
    poles_all = {
        "baseline": dict(linear=base_lin,
                         strict=par.poles(base_g, strict=True) if par.has_switching else None),
        "tuned": dict(linear=par.poles(gains, strict=False),
                      strict=par.poles(gains, strict=True) if par.has_switching else None),
    }
    gains_d = gains.as_dict()
    (out / "gains.json").write_text(json.dumps(gains_d, indent=2) + "\n")
    write_history(out / "history.csv", state["history"])
    convergence_figure(state["history"], base_val, out / "convergence.png",
                       f"{config.controller}, {config.plant} plant, {config.objective}")
    result = dict(
        controller=config.controller, plant=config.plant, measurement=config.measurement,
        out=str(out), gains=gains_d, baseline_gains=base_g.as_dict(),
        baseline_gains_per_scenario=[g.as_dict() for g in obj.baseline_gains]
        if config.controller.startswith("pid") else None,
        objective=tuned_val, baseline_objective=base_val,
        scenario_costs=dict(zip([s.label for s in problem.scenarios], map(float, tuned_J))),
        baseline_scenario_costs=dict(zip([s.label for s in problem.scenarios], map(float, base_J))),
        rollouts=int(rollouts), tune_rollouts=int(tune_rollouts), steps=config.steps,
        poles=_poles_json(poles_all["tuned"]["linear"]),
        poles_strict=_poles_json(poles_all["tuned"]["strict"]) if par.has_switching else None,
        poles_all=poles_all, pole_bound=problem.radius, strict=config.strict,
        feasible=par.feasible(gains, strict=False), feasible_strict=par.feasible(gains, strict=True),
        grad_mode=state["grad_mode"], timings=state["timings"], selected=selected,
        optimise_s=state["elapsed_s"], resumed_at=state.get("resumed_at"),
        stable=sum(r["stable"] for r in ev["tanh"]["tuned"]),
        baseline_stable=sum(r["stable"] for r in ev["tanh"]["baseline"]), n_scenarios=obj.n,
        targets=ev["targets"], evaluation=ev, config=config.as_dict(),
        comparison={k: v for k, v in comp.items()} if comp else None,
    )
    if comp:
        result["targets"]["gradient_lowest"] = comp["gradient_lowest"]
    result["notes"] = _notes(problem, ev)
    result["seconds"] = time.perf_counter() - t_start
    write_report(out / "report.md", problem, result)
    public = {k: v for k, v in result.items() if k not in ("poles_all", "evaluation", "comparison")}
    if comp:
        public["comparison"] = {m: ({k: v for k, v in comp[m].items() if k != "trace"} if isinstance(comp[m], dict)
                                    else comp[m]) for m in comp}
    public["evaluation"] = {k: v for k, v in ev.items() if k in ("tanh", "exact")}
    (out / "result.json").write_text(json.dumps(_clean(public), indent=2) + "\n")
    return public


# =========================================================================== reproduce hook
def tuned_gains_from_dir(path, plant: str | None = None, *, as_dict: bool = False,
                         with_source: bool = False) -> dict:
    """``{controller: gains}`` from a tune directory or a directory of tune directories.

    A tune directory holds ``gains.json`` and ``result.json`` (the controller, the plant it
    was tuned on, whether ``--strict``). When several directories tune the same controller
    the one tuned on ``plant`` (if given) wins, then a default (non-strict) tune over a
    strict one, then the first by path. ``as_dict`` returns the ``{key: [x, y]}`` mappings
    instead of gain pytrees; ``with_source`` makes each value a pair ``(gains, source)``
    with ``source = dict(dir, plant, strict)`` of the tune chosen. For ``biglide reproduce
    --tuned DIR`` call it once per plant.
    """
    root = pathlib.Path(path)
    if not root.is_dir():
        raise ConfigError(f"tuned-gains directory {str(root)!r} does not exist")
    dirs = [root] if (root / "gains.json").is_file() else sorted(
        p.parent for p in root.glob("*/gains.json"))
    if not dirs:
        raise ConfigError(f"no gains.json in {str(root)!r} or its subdirectories")
    candidates: dict = {}
    for d in dirs:
        meta_path = d / "result.json"
        if not meta_path.is_file():
            raise ConfigError(f"{d}/gains.json has no result.json beside it (which controller?)")
        try:
            meta = json.loads(meta_path.read_text())
            data = json.loads((d / "gains.json").read_text())
            name = meta["controller"]
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise ConfigError(f"malformed tune directory {str(d)!r}: {e}") from None
        rank = (0 if plant is None or meta.get("plant") == plant else 1, bool(meta.get("strict")), str(d))
        source = dict(dir=str(d), plant=meta.get("plant"), strict=bool(meta.get("strict")))
        candidates.setdefault(name, []).append((rank, data, source))
    out = {}
    for name, cands in candidates.items():
        _, data, source = min(cands, key=lambda c: c[0])
        g = data if as_dict else controller_class(name).gains_type.from_mapping(
            data, source=f"{source['dir']}/gains.json")
        out[name] = (g, source) if with_source else g
    return out


# =========================================================================== CLI
def add_parser(subparsers, parents=()):
    """Add ``biglide tune`` to an argparse ``subparsers`` (``parents``: e.g. ``--params``)."""
    from ..cli import _number as _num  # the CLI's finite-number argument type
    from ..plants._elastic import FRICTIONS, MEASUREMENTS

    sp = subparsers.add_parser(
        "tune", parents=list(parents), help="tune a controller's gains by gradients through the closed loop",
        description="Tune one controller's gains with optax (Adam, cosine schedule) on IAE and ISV over a "
                    "scenario set, normalised by the pole-placement baseline, with every nominal pole "
                    "kept in Re p < 0, |p| <= omega_r/2 by construction. Writes DIR/gains.json (usable as "
                    "--gains), history.csv, convergence.png and report.md; resumes from DIR/checkpoint.pkl.",
        epilog="example: biglide tune --controller smc-bs --plant rigid --steps 100 --out results/tune/smc-bs-rigid --json")
    sp.add_argument("--controller", default="smc-bs", choices=list(FAMILIES), metavar="NAME",
                    help=f"one of {', '.join(FAMILIES)} (default smc-bs)")
    sp.add_argument("--steps", type=int, default=DEFAULT_STEPS, metavar="N",
                    help=f"optimiser steps (default {DEFAULT_STEPS})")
    sp.add_argument("--scenarios", nargs="+", metavar="S",
                    help="scenario set: T1 (both payloads 0 and dm_paper), T2@0.4 (one payload), T1-T4 "
                         "(a range); default T1-T4 x {0, 0.816}")
    sp.add_argument("--objective", default="mean", choices=list(AGGREGATIONS),
                    help="aggregation over the scenarios: mean (default), worst (smooth max), cvar")
    sp.add_argument("--out", metavar="DIR", help="output directory (default results/tune/CONTROLLER-PLANT)")
    sp.add_argument("--json", action="store_true", help="last stdout line: one JSON summary object")
    sp.add_argument("--plant", default="elastic", choices=list(PLANTS), help="default elastic")
    sp.add_argument("--measure", default="link", choices=list(MEASUREMENTS), help="default link")
    sp.add_argument("--friction", default="smooth", choices=list(FRICTIONS), help="default smooth")
    sp.add_argument("--iae-weight", type=_num, default=DEFAULT_IAE_WEIGHT, metavar="W",
                    help=f"weight of the IAE term, ISV gets 1 - W (default {DEFAULT_IAE_WEIGHT:g})")
    sp.add_argument("--cvar-alpha", type=_num, default=DEFAULT_CVAR_ALPHA, metavar="A",
                    help=f"CVaR level: mean of the worst A fraction (default {DEFAULT_CVAR_ALPHA:g})")
    sp.add_argument("--temperature", type=_num, default=DEFAULT_TEMPERATURE, metavar="TAU",
                    help=f"smooth-max temperature of --objective worst (default {DEFAULT_TEMPERATURE:g})")
    sp.add_argument("--fail-penalty", type=_num, default=DEFAULT_FAIL_PENALTY, metavar="P",
                    help=f"cost of a failed rollout, in baselines (default {DEFAULT_FAIL_PENALTY:g})")
    sp.add_argument("--normalise", default="total", choices=list(NORMALISATIONS),
                    help="total: by the baseline's mean over the set (default); scenario: each by its own")
    sp.add_argument("--omega", type=_num, default=DEFAULT_OMEGA, metavar="RAD_S",
                    help=f"bandwidth of the pole-placement baseline and start point (default {DEFAULT_OMEGA:g})")
    sp.add_argument("--omega-max", type=_num, metavar="RAD_S",
                    help="pole bound R: every nominal |p| <= R (default omega_r / 2 = 14.5)")
    sp.add_argument("--strict", action="store_true",
                    help="also count the switching term's linear gain gamma/eps (eta/eps) in the poles")
    sp.add_argument("--tune-eps", action="store_true", help="tune the tanh width eps (above --eps-floor)")
    sp.add_argument("--eps", type=_num, default=DEFAULT_EPS, metavar="M_S",
                    help=f"tanh width, fixed unless --tune-eps (default {DEFAULT_EPS:g} m/s)")
    sp.add_argument("--eps-floor", type=_num, default=DEFAULT_EPS_FLOOR, metavar="M_S",
                    help=f"smallest tunable / annealed eps (default {DEFAULT_EPS_FLOOR:g} m/s)")
    sp.add_argument("--eps-anneal", type=_num, metavar="M_S",
                    help="anneal the fixed eps geometrically to this value over the steps")
    sp.add_argument("--switching-max", type=_num, default=DEFAULT_SWITCHING_MAX, metavar="M_S2",
                    help=f"upper bound of gamma / eta (default {DEFAULT_SWITCHING_MAX:g} m/s^2)")
    sp.add_argument("--lr", type=_num, default=DEFAULT_LR, help=f"learning rate (default {DEFAULT_LR:g})")
    sp.add_argument("--optimizer", default="adam", choices=list(OPTIMIZERS), help="optax optimiser (default adam)")
    sp.add_argument("--b2", type=_num, default=DEFAULT_B2,
                    help=f"second-moment decay of adam/adamw/adabelief (default {DEFAULT_B2:g}, see the docs)")
    sp.add_argument("--schedule", default="cosine", choices=list(SCHEDULES),
                    help="learning-rate schedule (default cosine decay to 10 %%)")
    sp.add_argument("--grad-mode", default="auto", choices=list(GRAD_MODES),
                    help="auto: time forward and reverse mode once and use the faster (default)")
    sp.add_argument("--checkpoint-every", type=int, default=DEFAULT_CHECKPOINT_EVERY, metavar="N",
                    help=f"checkpoint interval in steps (default {DEFAULT_CHECKPOINT_EVERY})")
    sp.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint in DIR")
    sp.add_argument("--capacity-iters", type=int, default=6, metavar="N",
                    help="trisection rounds of the payload-capacity study (0: skip; default 6)")
    sp.add_argument("--no-exact", action="store_true", help="skip the exact-sign evaluation")
    sp.add_argument("--no-compare", action="store_true",
                    help="skip CMA-ES and random search at the same budget (one seed each)")
    sp.add_argument("--no-progress", action="store_true", help="no progress bar")
    sp.set_defaults(func=cmd_tune)
    return sp


def config_from_args(args, params) -> TuneConfig:
    scen = parse_scenarios(args.scenarios, params) if args.scenarios else ()
    return TuneConfig(
        controller=args.controller, plant=args.plant, measurement=args.measure, friction=args.friction,
        scenarios=tuple((s.trajectory, s.dm) for s in scen), objective=args.objective,
        iae_weight=args.iae_weight, cvar_alpha=args.cvar_alpha, temperature=args.temperature,
        fail_penalty=args.fail_penalty, normalise=args.normalise, omega=args.omega,
        omega_max=args.omega_max, strict=args.strict, tune_eps=args.tune_eps, eps=args.eps,
        eps_floor=args.eps_floor, eps_final=args.eps_anneal, switching_max=args.switching_max,
        steps=args.steps, lr=args.lr, optimizer=args.optimizer, b2=args.b2, schedule=args.schedule,
        grad_mode=args.grad_mode, checkpoint_every=args.checkpoint_every,
        capacity_iters=args.capacity_iters, exact_eval=not args.no_exact, compare=not args.no_compare,
    ).check()


def cmd_tune(args) -> int:
    import biglide_jax as bj

    params = bj.load_params(args.params) if getattr(args, "params", None) else bj.paper_params()
    cfg = config_from_args(args, params)
    out = args.out or f"results/tune/{cfg.controller}-{cfg.plant}"
    log = (lambda m: print(m, file=sys.stderr)) if args.json else print
    res = run_tune(cfg, out, params=params, resume=not args.fresh, progress=not args.no_progress, log=log)
    tg = res["targets"]
    summary = (f"tuned {cfg.controller} on the {cfg.plant} plant: objective {res['baseline_objective']:.4g} -> "
               f"{res['objective']:.4g}; stable {res['baseline_stable']}/{res['n_scenarios']} -> "
               f"{res['stable']}/{res['n_scenarios']}; {res['rollouts']} rollouts in {res['seconds']:.0f} s")
    log(summary)
    if tg.get("iae_ratio") is not None:
        log(f"over the baseline-stable scenarios: IAE x {tg['iae_ratio']:.3f}, ISV x {tg['isv_ratio']:.3f}")
    log(f"wrote {out}/gains.json, history.csv, convergence.png, report.md")
    if args.json:
        keep = ("controller", "plant", "out", "gains", "baseline_gains", "objective", "baseline_objective",
                "rollouts", "tune_rollouts", "poles", "poles_strict", "pole_bound", "feasible",
                "feasible_strict", "stable", "baseline_stable", "n_scenarios", "grad_mode", "targets",
                "timings", "seconds", "scenario_costs", "comparison")
        print(json.dumps(_clean({k: res.get(k) for k in keep})))
    return 0

