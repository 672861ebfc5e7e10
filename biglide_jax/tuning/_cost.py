r"""A scenario's cost :math:`J_s` (the formula of :mod:`._objective`'s module doc), and the
compiled programs that evaluate its gradient on the adaptive path and on the fast engine.

The cost is written once (:func:`scenario_cost`) and used three ways:

* the numbers the tuner reports, computed on the host from a run's criteria and failure
  time (:func:`costs_of`: ``t* = t_end``, the located crossing of the limit);
* inside the gradient programs, from a rollout (:func:`rollout_cost`), where ``t*``
  carries the implicit-function gradient (:func:`failure_time`);
* per raw vector and scenario, in the adaptive (diffrax) programs and in the fast one
  (the fixed-step batch driver with the continuous adjoint).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .._failure import FLAG_HIGH, FLAG_LOW, FLAG_STROKE
from .._rows import rows
from ..sim._closedloop import SolverConfig, rollout
from ..sim._fixedstep import batched_rollout
from ..sim._jit import filter_jit

_MDOT_MIN = 0.01  # m/s: floor of the margin's approach speed in the failure-time surrogate


@dataclasses.dataclass(frozen=True)
class CostSpec:
    """The constants of a scenario's cost: IAE weight ``w``, failure penalty ``P``,
    horizon ``T`` (s), survival weight ``rho``."""

    iae_weight: float
    fail_penalty: float
    horizon: float
    survival_weight: float


def scenario_cost(spec: CostSpec, iae, isv, failure, t_star, s_iae, s_isv):
    r"""``J_s``: ``w IAE/s_iae + (1 - w) ISV/s_isv`` when stable (``failure == 0``), else
    ``P (1 + rho (1 - t*/T))`` (``iae``, ``isv`` summed over the axes; any shapes that
    broadcast)."""
    w, P, T, rho = spec.iae_weight, spec.fail_penalty, spec.horizon, spec.survival_weight
    stable_cost = w * iae / s_iae + (1.0 - w) * isv / s_isv
    stable_cost = jnp.where(jnp.isfinite(stable_cost), stable_cost, 0.0)
    fail_cost = P * (1.0 + rho * (1.0 - jnp.clip(t_star, 0.0, T) / T))
    return jnp.where(failure == 0, stable_cost, fail_cost)


def costs_of(spec: CostSpec, metrics: dict, s_iae, s_isv) -> np.ndarray:
    """The reported ``J_s`` of runs (``metrics``: ``iae``, ``isv`` per axis, ``failure``,
    ``t_end``, NumPy, any leading shape), ``t*`` the located failure time ``t_end``."""
    return np.asarray(scenario_cost(spec, np.sum(metrics["iae"], -1), np.sum(metrics["isv"], -1),
                                    metrics["failure"], metrics["t_end"], s_iae, s_isv))


def failure_time(plant, r):
    """``t*``: the failure time with the implicit-function gradient (:mod:`._objective`).

    Its value is ``t_end`` less ``m(x_end) / m'``, which is zero to the accuracy of the
    crossing's location (both engines stop a failed run where the margin crossed zero);
    its gradient, ``-grad m(x_end) / m'``, delays the failure.
    """
    x = r.final_state
    n = plant.n_pos
    v = jnp.concatenate([x[n:], jnp.zeros(n)])  # d(positions)/dt = velocities
    m, mdot = jax.jvp(lambda z: plant.margin(plant.prepare(), rows(z)), (x,), (v,))
    mdot = jax.lax.stop_gradient(jnp.minimum(mdot, -_MDOT_MIN))
    m = jnp.where(jnp.isfinite(m), m, 0.0)
    geometric = (r.failure & (FLAG_LOW | FLAG_HIGH | FLAG_STROKE)) != 0
    shift = jnp.where(geometric, -m / mdot, 0.0)
    return jax.lax.stop_gradient(r.t_end) + shift


def metrics_of(r) -> dict:
    """What the tuner keeps of a rollout: criteria per axis, failure bits and time."""
    return dict(iae=r.iae, isv=r.isv, failure=r.failure, t_end=r.t_end)


def rollout_cost(spec: CostSpec, plant, r, s_iae, s_isv):
    """``J_s`` of one rollout ``r`` on ``plant`` (``t*`` with its gradient), and its metrics."""
    J = scenario_cost(spec, jnp.sum(r.iae), jnp.sum(r.isv), r.failure, failure_time(plant, r),
                      s_iae, s_isv)
    return J, metrics_of(r)


# ---------------------------------------------------------------------- adaptive path
def _raw_cost(spec, ctrl, param):
    """The cost as a function of the raw parameters (``param`` a :class:`Constant`)."""
    def f(raw, eps, plant, traj, s_iae, s_isv, solver):
        r = rollout(plant, ctrl, param.value.gains(raw, eps), traj, solver=solver)
        return rollout_cost(spec, plant, r, s_iae, s_isv)
    return f


_SCENARIOS = (None, None, 0, 0, 0, 0, None)  # raw and eps shared; plant, trajectory, scales each


def _over_scenarios(f, raw, eps, plants, trajs, s_iae, s_isv, solver):
    """``f(raw, eps, plant, traj, s_iae, s_isv, solver)`` for every scenario."""
    return jax.vmap(f, in_axes=_SCENARIOS)(raw, eps, plants, trajs, s_iae, s_isv, solver)


def _jac_with_primal(f):
    """jacfwd that also returns the primal output and the metrics."""
    def wrapped(raw, *args):
        def g(r):
            J, aux = f(r, *args)
            return J, (J, aux)
        return jax.jacfwd(g, has_aux=True)(raw)
    return wrapped


def _swap(jac_and_primal):
    jac, primal = jac_and_primal
    return primal, jac


def _scenario_jacobians(spec, ctrl, param, *args):
    """Per scenario: ``((J, metrics), dJ/draw)`` by forward mode (diffrax ``ForwardMode``)."""
    return _swap(_over_scenarios(_jac_with_primal(_raw_cost(spec, ctrl, param)), *args))


def _scenario_gradients(spec, ctrl, param, *args):
    """Per scenario: ``((J, metrics), dJ/draw)`` by reverse mode (checkpointed adjoint)."""
    return _over_scenarios(jax.value_and_grad(_raw_cost(spec, ctrl, param), has_aux=True), *args)


# ---------------------------------------------------------------------- fast engine
def _gains_of(param, raw_n, eps):
    return jax.vmap(lambda r: param.gains(r, eps))(raw_n)


def _fixed_step(dt: float, horizon: float) -> SolverConfig:
    return SolverConfig(dt=dt, max_steps=int(np.ceil(horizon / dt - 1e-9)) + 1)


def _fast_scenario_gradients(spec, ctrl, param, raw, eps, plants, trajs, s_iae, s_isv, dt):
    """Per scenario, on the fixed-step batch driver (all scenarios one batch): the
    gradient ``dJ_s/draw`` at step ``dt`` by the continuous adjoint, the metrics of that
    run and those of a run at ``dt / 2``, which the step-doubling check of the engine's
    contract compares with it (the engine's first refinement: the finer run is the one
    reported).

    Each scenario gets its own copy of ``raw``, so one reverse pass of ``sum_s J_s``
    yields every scenario's gradient (row ``s``).
    """
    n = s_iae.shape[0]
    raw_n = jnp.broadcast_to(raw, (n,) + raw.shape)

    def run(raw_n, step, adjoint):
        return batched_rollout(plants, ctrl, _gains_of(param.value, raw_n, eps), trajs, in_axes=0,
                               solver=_fixed_step(step, spec.horizon), adjoint=adjoint)

    def total(raw_n):
        r = run(raw_n, dt, "continuous")
        J, metrics = jax.vmap(lambda pl, rr, a, b: rollout_cost(spec, pl, rr, a, b))(plants, r, s_iae, s_isv)
        return jnp.sum(J), metrics

    jac, at_dt = jax.grad(total, has_aux=True)(raw_n)
    finer = metrics_of(run(jax.lax.stop_gradient(raw_n), 0.5 * dt, "checkpoint"))
    return jac, at_dt, finer


def _gains(param, raw, eps):
    return param.value.gains(raw, eps)


# Module-level programs (their traces kept between runs, sim/_traced.py). The gradients
# compile with XLA's region-based copy insertion (sim/_jit.py): forward-mode gradient
# 165-175 against 215-220 ms without, reverse level (BENCHMARKS.md, log row 62).
_JACOBIANS = filter_jit(_scenario_jacobians)
_GRADIENTS = filter_jit(_scenario_gradients)
_FAST_GRADIENTS = filter_jit(_fast_scenario_gradients)
_GAINS = filter_jit(_gains, compiler_options=None)
