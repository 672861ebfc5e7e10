"""The gradient tuner's loop: optax steps on the objective, checkpoints, resume; and the
measurement that picks forward or reverse mode.

**Which gradient.** With ``gradient="fast"`` (on the fast engine) a step takes the fast gradient
(:meth:`Objective.value_and_grad`: fixed steps, continuous adjoint, every scenario's
value verified, unverified scenarios on the adaptive path) once some scenario was stable
at the step before; while every scenario fails (the start of an elastic-plant tune from
pole placement) it takes the adaptive gradient. Then the only signal is the gradient of
the failure times, of unstable loops, and fixed steps do not resolve it: at the
pole-placement start the fixed-step gradients at 1 ms are 16-160 % off a converged
reference (rtol 1e-10) in the unloaded scenarios, the adaptive one (rtol 1e-7) 0.4-25 %,
and tunes that took the fixed-step gradient there left the all-failing plateau within
70 steps in 7 (continuous adjoint) and 4 (exact discrete derivative) of 11 learning
rates, against 11 of 11 with the adaptive gradient (BENCHMARKS.md, log row 67). Once a
scenario is stable its criteria dominate the gradient, and the fast one is within
0.2 % of the reference there (1.5 % for the set).

**At which tolerance.** The adaptive gradient follows the same rule: at the reference
path's tolerance (the objective's solver, rtol 1e-7) while every scenario fails, at
``gradient_rtol`` (by default the plant's :data:`~._config.DEFAULT_GRADIENT_RTOL`: 1e-5 on
the elastic plant, where it costs half as much) once one was stable at the step before.
The steps' objectives are then that run's own and unverified, so the tuned point is
chosen by verified costs (:func:`select_tuned`).

A checkpoint (``DIR/checkpoint.pkl``, every ``checkpoint_every`` steps) holds the raw
parameters, the optimiser state and the history; a tune started again with the same
options (the same :meth:`TuneConfig.key`) in the same directory resumes from it and
continues the same history.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import pickle
import sys
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from .._errors import ConfigError
from ._config import Problem, TuneConfig, make_optimizer

CHECKPOINT = "checkpoint.pkl"
# How many iterates the selection of the tuned point evaluates again on the engine (the
# lowest along the history and the last update): one batch of RECHECKED x n runs, a
# CMA-ES generation's size at the default problem.
RECHECKED = 8
# Timed runs of each cost in a tune's measurement, after a first that loads or compiles:
# with the gradient mode given they only inform the report's timings (``grad_mode``
# auto chooses the mode by them and keeps measure_costs' default of 3).
MEASURE_REPEATS = 1


def measure_costs(problem: Problem, raw, modes=("forward", "reverse"), repeats: int = 3,
                  results: dict | None = None) -> dict:
    """Wall time of one batch of forward rollouts and of one gradient per mode (compiled),
    the median of ``repeats`` runs after a first.

    Returns ``{"forward_rollout_s", "rollout_compile_s", "<mode>_grad_s", "<mode>_ratio",
    "<mode>_compile_s"}`` (the compile times include the first run), the modes those of
    the adaptive path and, with the fast gradient, ``fast``;
    every evaluation counts its rollouts in ``problem.objective.rollouts``. ``results``,
    where given, receives each mode's last ``value_and_grad`` result: the tuner's first
    step at ``raw`` (the reference tolerance, ``eps_at(0)``), which it need not compute again.
    """
    obj, eps = problem.objective, problem.eps_at(0)
    out = {}
    grads = [(m, dict(mode=m, fast=False)) for m in modes]
    if problem.config.gradient == "fast":
        grads.append(("fast", dict(mode="reverse", fast=True)))
    t0 = time.perf_counter()
    obj.per_scenario(raw, eps)
    out["rollout_compile_s"] = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        obj.per_scenario(raw, eps)
        ts.append(time.perf_counter() - t0)
    out["forward_rollout_s"] = float(np.median(ts))
    for mode, how in grads:
        t0 = time.perf_counter()
        obj.value_and_grad(raw, eps, **how)
        out[f"{mode}_compile_s"] = time.perf_counter() - t0
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            last = obj.value_and_grad(raw, eps, **how)
            ts.append(time.perf_counter() - t0)
        if results is not None:
            results[mode] = last
        out[f"{mode}_grad_s"] = float(np.median(ts))
        out[f"{mode}_ratio"] = out[f"{mode}_grad_s"] / out["forward_rollout_s"]
    return out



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
    """Run the gradient tuner; returns the state (history, the lowest iterates along it, the
    last update ``raw``, timings, rollouts).

    ``callback(step, row)`` is called after each step (it may raise to interrupt: the
    last checkpoint then lets a new call resume). ``measure=False`` skips the timing of
    the gradient against the forward rollouts (then ``grad_mode`` must not be ``auto``).
    """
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
        obj.count_rollouts(state["rollouts"])  # this process's references plus the checkpointed run's
        state["resumed_at"] = state["step"]
    else:
        raw = jnp.asarray(problem.raw0)
        opt_state = opt.init(raw)
        state = dict(key=cfg.key(), step=0, history=[], lowest=[], rollouts=obj.rollouts,
                     timings={}, grad_mode=None, elapsed_s=0.0, resumed_at=None)
    # Gradient mode: by measurement (auto) or as given.
    if state["grad_mode"] is None and not measure:
        if cfg.grad_mode == "auto":
            raise ConfigError("grad_mode auto needs the measurement")
        state["grad_mode"] = cfg.grad_mode
    measured = {}  # the measurement's gradients at the start: the first step's
    if state["grad_mode"] is None:
        if cfg.grad_mode == "auto":
            costs = measure_costs(problem, raw, results=measured)
            mode = min(("forward", "reverse"), key=lambda m: costs[f"{m}_grad_s"])
        else:
            costs = measure_costs(problem, raw, modes=(cfg.grad_mode,), repeats=MEASURE_REPEATS,
                                  results=measured)
            mode = cfg.grad_mode
        state["timings"] = costs
        state["grad_mode"] = mode
        state["rollouts"] = obj.rollouts
    mode = state["grad_mode"]
    bar = None
    if progress:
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
            settled = bool(state["history"]) and state["history"][-1]["stable"] > 0
            fast = cfg.gradient == "fast" and settled
            rtol = cfg.gradient_tolerance() if settled else None  # None: the reference's
            before = obj.fallbacks
            if k == 0 and mode in measured:  # the same call (raw0, eps_at(0), the reference tolerance)
                val, grad, J, aux = measured.pop(mode)
            else:
                val, grad, J, aux = obj.value_and_grad(raw, eps, mode, fast=fast, rtol=rtol)
            dt = time.perf_counter() - t0
            gains = problem.param.gains(raw, eps)
            row = dict(step=k, objective=val, **_terms(problem, J, aux), lr=float(lr_fn(k)),
                       grad_norm=float(np.linalg.norm(grad)), nonfinite_zeroed=obj.nonfinite_grad_entries,
                       rollouts=obj.rollouts, gradient="fast" if fast else "adaptive",
                       gradient_rtol=obj.solver.rtol if rtol is None else rtol,
                       recomputed=obj.fallbacks - before,
                       wall_s=round(elapsed0 + time.perf_counter() - t_run, 3), step_s=round(dt, 4),
                       **_gain_columns(gains))
            state["history"].append(row)
            state["lowest"] = _keep_lowest(state["lowest"], dict(objective=val, raw=np.asarray(raw), step=k))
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


def _keep_lowest(lowest: list, entry: dict) -> list:
    """The :data:`RECHECKED` - 1 iterates of lowest objective along the history, ``entry``
    among them where it belongs (ties: the earlier step first)."""
    return sorted(lowest + [entry], key=lambda e: (e["objective"], e["step"]))[:RECHECKED - 1]


@dataclasses.dataclass(frozen=True)
class Selection:
    """The tuned point and its verified cost (the engine's, :meth:`Objective.values`)."""

    raw: np.ndarray
    value: float
    J: np.ndarray  # per scenario
    aux: dict  # the per-scenario details of :meth:`Objective.per_candidate`
    step: int | None  # the iterate's step; None for the last update (never a step's point)
    description: str
    # Largest |history objective - engine value| over the re-evaluated iterates that
    # have a history value: how far the gradient's own runs (at its tolerance) were
    # from the verified costs there. None when no such iterate was re-evaluated.
    history_gap: float | None


def select_tuned(problem: Problem, state: dict) -> Selection:
    """The tuned point, chosen by verified costs.

    The history's objective is the gradient's own run, at the gradient's tolerance
    (:meth:`TuneConfig.gradient_tolerance`) and unverified, so the tuned point is chosen
    among the :data:`RECHECKED` - 1 iterates lowest along it and the last update (never
    evaluated), all evaluated again in one batch on the engine: the lowest engine value
    wins (ties: the lower along the history). Under eps annealing the last update only:
    the earlier iterates were scored at wider eps.
    """
    obj, eps = problem.objective, problem.final_eps
    last = dict(objective=None, raw=np.asarray(state["raw"]), step=None)
    annealed = problem.config.eps_final is not None
    cands = [last] if annealed else list(state.get("lowest", [])) + [last]
    vals, J, aux = obj.values(np.stack([c["raw"] for c in cands]), eps)
    i = int(np.argmin(vals))
    c = cands[i]
    gaps = [abs(v - e["objective"]) for v, e in zip(vals, cands) if e["objective"] is not None]
    if annealed:
        what = "last iterate (eps annealed)"
    elif c["step"] is None:
        what = f"last update, the lowest of {len(cands)} iterates evaluated again on the engine"
    else:
        what = f"step {c['step']}, the lowest of {len(cands)} iterates evaluated again on the engine"
    return Selection(raw=c["raw"], value=float(vals[i]), J=J[i], aux={k: v[i] for k, v in aux.items()},
                     step=c["step"], description=f"{what} (objective {vals[i]:.6g})",
                     history_gap=float(max(gaps)) if gaps else None)
