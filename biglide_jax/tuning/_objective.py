r"""The tuning objective: IAE and ISV over a scenario set, normalised by the baseline.

For one scenario ``s`` (a trajectory and a payload) and a stable rollout,

.. math::

    J_s = w\,\frac{\mathrm{IAE}_s}{\overline{\mathrm{IAE}}_{ref}}
        + (1 - w)\,\frac{\mathrm{ISV}_s}{\overline{\mathrm{ISV}}_{ref}},

``IAE_s = IAE_x + IAE_y`` (m s), ``ISV_s = ISV_1 + ISV_2`` (N^2 s), ``w`` the IAE weight
(:data:`DEFAULT_IAE_WEIGHT` = 0.5: tracking and effort count alike), and the bars the
*mean over the scenario set* of the pole-placement baseline's criteria (``normalise =
"total"``, the default). With the mean aggregation the objective is then exactly
``w sum IAE / sum IAE_ref + (1 - w) sum ISV / sum ISV_ref``, the two ratios the targets
are stated in, and the baseline scores 1. (``normalise = "scenario"`` divides by each
scenario's own reference instead, floored at 1 % of the mean: on the rigid plant a
model-based law tracks the unloaded runs with IAE at solver tolerance, 1e-10 m s, which
would make per-scenario ratios meaningless.)

Reference values: the baseline's criteria on the plant being tuned where the baseline
is stable there; where it fails, the baseline's criteria on the *rigid* plant for the
same scenario (what the pole-placement design achieves when the model is exact but for
the payload). A scenario without either is left out of the means. Every reference and
its source is reported.

A failed rollout (``failure != 0``) costs

.. math:: J_s = P\,\bigl(1 + \rho\,(1 - t^*/T)\bigr),

``P`` = :data:`DEFAULT_FAIL_PENALTY` (a failure costs 100 baselines): finite, above any
stable cost met in practice; ``rho`` = :data:`DEFAULT_SURVIVAL_WEIGHT` (0.01) makes it
larger the earlier the failure and carries the gradient, while keeping the survival time
of a scenario that no gain set can stabilise (the elastic plant with the payload) from
outweighing the criteria of the stable ones: a fall delayed by 0.1 s is worth 0.05
baselines, less than the differences between good stable gain sets (with 0.1, black-box
optimisers won by delaying inevitable falls at the expense of tracking). ``t^*`` is the failure time made
differentiable: the rollout stops at the end of the solver step in which a workspace or
stroke margin ``m(x)`` (``y - y_min``, ``a - y_margin - y``, ``stroke - |q_a|``) went
negative; by the implicit function theorem ``t^* = t_{end} - m(x_{end}) / \dot m`` with
``\dot m`` held constant, so ``dt^*/d\theta = -\nabla_\theta m(x_{end}) / \dot m``: the
gradient delays the failure, which is to say pushes back into the stable region (for an
instability growing like ``e^{\alpha t}`` from a fixed start, ``t^*`` grows as ``alpha``
falls). Non-finite or solver failures get the constant part only. Per-scenario
gradients are computed separately, their non-finite entries zeroed and their norm
clipped to ``P``, so no NaN ever reaches the optimiser.

Aggregations over the scenarios: ``mean``; ``worst``, the smooth maximum
``tau log sum exp(J_s / tau)`` (``tau`` = :data:`DEFAULT_TEMPERATURE`); ``cvar``, the mean
of the worst ``alpha`` fraction (:data:`DEFAULT_CVAR_ALPHA`, with a fractional weight at
the boundary).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..sim._batch import criteria_rows, run_batch, stack
from ..sim._closedloop import SolverConfig, rollout
from ..sim._jit import filter_jit, jit
from ..sim._traced import Constant
from ..controllers import DEFAULT_OMEGA, make_controller
from .._errors import ConfigError
from .._failure import FLAG_HIGH, FLAG_LOW, FLAG_STROKE
from .._rows import rows
from ..studies._simulate import make_plant
from ..trajectories._trajectories import PAPER_TRAJECTORIES, paper_trajectory

DEFAULT_IAE_WEIGHT = 0.5
DEFAULT_FAIL_PENALTY = 100.0
DEFAULT_SURVIVAL_WEIGHT = 0.01
DEFAULT_TEMPERATURE = 0.1
DEFAULT_CVAR_ALPHA = 0.25
AGGREGATIONS = ("mean", "worst", "cvar")
NORMALISATIONS = ("total", "scenario")
_MDOT_MIN = 0.01  # m/s: floor of the margin's approach speed in the failure-time surrogate


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One member of the scenario set: a paper trajectory and a payload (kg)."""

    trajectory: str
    dm: float

    @property
    def label(self) -> str:
        return f"{self.trajectory} dm={self.dm:g}"


def default_scenarios(params) -> tuple[Scenario, ...]:
    """T1-T4 x dm in {0, dm_paper}."""
    return tuple(Scenario(t, dm) for t in PAPER_TRAJECTORIES for dm in (0.0, float(params.dm_paper)))


def parse_scenarios(items: Sequence[str] | None, params) -> tuple[Scenario, ...]:
    """``T1`` (both default payloads), ``T2@0.4`` (one payload), or ``T1-T4`` ranges."""
    if not items:
        return default_scenarios(params)
    dms = (0.0, float(params.dm_paper))
    out = []
    for item in items:
        for part in str(item).replace(",", " ").split():
            name, _, dm = part.partition("@")
            names = [name]
            if "-" in name:
                lo, hi = name.split("-", 1)
                keys = list(PAPER_TRAJECTORIES)
                if lo not in keys or hi not in keys:
                    raise ConfigError(f"scenario {part!r}: unknown trajectory range; allowed: "
                                      f"{', '.join(keys)}")
                names = keys[keys.index(lo): keys.index(hi) + 1]
            for n in names:
                if n not in PAPER_TRAJECTORIES:
                    raise ConfigError(f"scenario {part!r}: unknown trajectory {n!r}; allowed: "
                                      f"{', '.join(PAPER_TRAJECTORIES)}")
                if dm:
                    try:
                        d = float(dm)
                    except ValueError:
                        raise ConfigError(f"scenario {part!r}: payload {dm!r} is not a number") from None
                    if not (math.isfinite(d) and d >= 0):
                        raise ConfigError(f"scenario {part!r}: payload must be finite and >= 0")
                    out.append(Scenario(n, d))
                else:
                    out.extend(Scenario(n, d) for d in dms)
    seen, uniq = set(), []
    for s in out:
        if (s.trajectory, s.dm) not in seen:
            seen.add((s.trajectory, s.dm))
            uniq.append(s)
    return tuple(uniq)


def aggregate(J, kind: str, *, temperature=DEFAULT_TEMPERATURE, alpha=DEFAULT_CVAR_ALPHA):
    """Aggregate per-scenario costs ``J`` (jnp, shape (n,)) into one number."""
    if kind == "mean":
        return jnp.mean(J)
    if kind == "worst":
        return temperature * jax.nn.logsumexp(J / temperature)
    if kind == "cvar":
        n = J.shape[0]
        k = max(alpha * n, 1e-12)
        Js = jnp.sort(J)[::-1]
        w = jnp.clip(k - jnp.arange(n), 0.0, 1.0)
        return jnp.sum(w * Js) / jnp.sum(w)
    raise ConfigError(f"unknown objective {kind!r}; allowed: {', '.join(AGGREGATIONS)}")


def failure_time(plant, r):
    """``t*``: the failure time with the implicit-function gradient (see module doc)."""
    x = r.final_state
    n = plant.n_pos
    v = jnp.concatenate([x[n:], jnp.zeros(n)])  # d(positions)/dt = velocities
    m, mdot = jax.jvp(lambda z: plant.margin(plant.prepare(), rows(z)), (x,), (v,))
    mdot = jax.lax.stop_gradient(jnp.minimum(mdot, -_MDOT_MIN))
    m = jnp.where(jnp.isfinite(m), m, 0.0)
    geometric = (r.failure & (FLAG_LOW | FLAG_HIGH | FLAG_STROKE)) != 0
    shift = jnp.where(geometric, -m / mdot, 0.0)
    return jax.lax.stop_gradient(r.t_end) + shift


class Objective:
    """The objective of one controller on one plant over a scenario set.

    Build it once (it compiles on first use); ``value``/``value_and_grad`` take the raw
    parameters of an :class:`~biglide_jax.controllers.AbstractParameterisation` and the
    fixed tanh width ``eps``.
    """

    def __init__(self, controller: str, params, plant: str, scenarios, param, *,
                 measurement="link", friction="smooth", iae_weight=DEFAULT_IAE_WEIGHT,
                 aggregation="mean", temperature=DEFAULT_TEMPERATURE, cvar_alpha=DEFAULT_CVAR_ALPHA,
                 fail_penalty=DEFAULT_FAIL_PENALTY, survival_weight=DEFAULT_SURVIVAL_WEIGHT,
                 normalise="total", omega=DEFAULT_OMEGA,
                 solver: SolverConfig = SolverConfig(), references=None):
        if aggregation not in AGGREGATIONS:
            raise ConfigError(f"unknown objective {aggregation!r}; allowed: {', '.join(AGGREGATIONS)}")
        if normalise not in NORMALISATIONS:
            raise ConfigError(f"unknown normalisation {normalise!r}; allowed: {', '.join(NORMALISATIONS)}")
        if not 0.0 <= iae_weight <= 1.0:
            raise ConfigError(f"IAE weight {iae_weight} must be in [0, 1]")
        if not fail_penalty > 0:
            raise ConfigError(f"failure penalty {fail_penalty} must be > 0")
        if not 0.0 < cvar_alpha <= 1.0:
            raise ConfigError(f"CVaR alpha {cvar_alpha} must be in (0, 1]")
        if not temperature > 0:
            raise ConfigError(f"smooth-max temperature {temperature} must be > 0")
        if not scenarios:
            raise ConfigError("the scenario set is empty")
        self.name, self.params, self.plant_kind = controller, params, plant
        self.scenarios = tuple(scenarios)
        self.param = param
        self.measurement, self.friction = measurement, friction
        self.iae_weight, self.aggregation = float(iae_weight), aggregation
        self.temperature, self.cvar_alpha = float(temperature), float(cvar_alpha)
        self.fail_penalty, self.normalise, self.omega = float(fail_penalty), normalise, float(omega)
        if not survival_weight >= 0:
            raise ConfigError(f"survival weight {survival_weight} must be >= 0")
        self.survival_weight = float(survival_weight)
        self.solver = solver
        self.ctrl = make_controller(controller, params, "tanh")
        self.plants = [make_plant(params, plant, s.dm, measurement=measurement, friction=friction)
                       for s in self.scenarios]
        self.trajs = [paper_trajectory(s.trajectory) for s in self.scenarios]
        self.horizon = float(self.trajs[0].horizon)
        self.baseline_gains = [self.ctrl.default_gains(self.omega, tr.start) for tr in self.trajs]
        self._plants_st = stack(self.plants)
        self._trajs_st = stack(self.trajs)
        self.rollouts = 0  # every rollout this objective simulated (gradients included)
        self.nonfinite_grad_entries = 0  # gradient entries zeroed for being NaN / inf
        self.references = references if references is not None else self._references()
        self._set_scales()
        self._build()

    # ------------------------------------------------------------------ references
    def _references(self) -> list[dict]:
        rows = self.evaluate(self.baseline_gains)
        refs = [None] * len(rows)
        missing = []
        for i, r in enumerate(rows):
            if r["stable"]:
                refs[i] = dict(iae=r["iae_x"] + r["iae_y"], isv=r["isv_1"] + r["isv_2"],
                               source=f"baseline, {self.plant_kind} plant")
            else:
                missing.append(i)
        if missing and self.plant_kind != "rigid":
            rigid = [make_plant(self.params, "rigid", self.scenarios[i].dm) for i in missing]
            out = run_batch(rigid, self.ctrl, [self.baseline_gains[i] for i in missing],
                            [self.trajs[i] for i in missing], chunk=len(missing), solver=self.solver)
            self.rollouts += len(missing)
            for i, r in zip(missing, criteria_rows(out)):
                if r["stable"]:
                    refs[i] = dict(iae=r["iae_x"] + r["iae_y"], isv=r["isv_1"] + r["isv_2"],
                                   source="baseline, rigid plant (unstable here)")
        for i, r in enumerate(refs):
            if r is None:
                refs[i] = dict(iae=float("nan"), isv=float("nan"), source="none (baseline fails on both plants)")
        if all(not np.isfinite(r["iae"]) for r in refs):
            raise ConfigError("the baseline fails in every scenario on this plant and on the rigid "
                              "plant: no reference to normalise the criteria by")
        return refs

    def _set_scales(self):
        iae = np.array([r["iae"] for r in self.references])
        isv = np.array([r["isv"] for r in self.references])
        ok = np.isfinite(iae)
        self.iae_scale, self.isv_scale = float(np.mean(iae[ok])), float(np.mean(isv[ok]))
        if self.normalise == "total":
            s_iae = np.full(len(iae), self.iae_scale)
            s_isv = np.full(len(isv), self.isv_scale)
        else:
            s_iae = np.where(ok, np.maximum(iae, 0.01 * self.iae_scale), self.iae_scale)
            s_isv = np.where(ok, np.maximum(isv, 0.01 * self.isv_scale), self.isv_scale)
        self._s_iae, self._s_isv = jnp.asarray(s_iae), jnp.asarray(s_isv)

    # ------------------------------------------------------------------ compiled parts
    def _build(self):
        self._spec = _CostSpec(self.iae_weight, self.fail_penalty, self.horizon, self.survival_weight)
        self._param_arg = Constant(self.param)  # hashed and keyed by its content (sim/_traced.py)
        self._fwd_solver = dataclasses.replace(self.solver, differentiation="forward")
        self._rev_solver = dataclasses.replace(self.solver, differentiation="reverse")

        def agg(J):
            return aggregate(J, self.aggregation, temperature=self.temperature, alpha=self.cvar_alpha)

        self._agg = jit(agg)
        self._agg_grad = jit(jax.value_and_grad(agg))

    def _value(self, raw, eps, *args):
        return _VALUES(self._spec, self.ctrl, self._param_arg, raw, eps, *args, self._fwd_solver)

    def _value_gains(self, gains, *args):
        return _VALUES_OF_GAINS(self._spec, self.ctrl, gains, *args, self._fwd_solver)

    def _jac_fwd(self, raw, eps, *args):
        return _JACOBIANS(self._spec, self.ctrl, self._param_arg, raw, eps, *args, self._fwd_solver)

    def _grad_rev(self, raw, eps, *args):
        return _GRADIENTS(self._spec, self.ctrl, self._param_arg, raw, eps, *args, self._rev_solver)

    @staticmethod
    def _eps(eps):
        return None if eps is None else jnp.asarray(eps, dtype=float)

    def _args(self):
        return self._plants_st, self._trajs_st, self._s_iae, self._s_isv

    @property
    def n(self) -> int:
        return len(self.scenarios)

    # ------------------------------------------------------------------ public API
    def per_scenario(self, raw, eps=None):
        """Per-scenario costs and criteria (numpy) at raw parameters; ``n`` rollouts."""
        J, aux = self._value(jnp.asarray(raw, dtype=float), self._eps(eps), *self._args())
        self.rollouts += self.n
        return np.asarray(J), jax.tree.map(np.asarray, aux)

    def per_scenario_gains(self, gains_list):
        """Per-scenario costs for explicit per-scenario gains (the baseline); ``n`` rollouts."""
        J, aux = self._value_gains(stack(gains_list), *self._args())
        self.rollouts += self.n
        return np.asarray(J), jax.tree.map(np.asarray, aux)

    def value(self, raw, eps=None):
        J, aux = self.per_scenario(raw, eps)
        return float(self._agg(jnp.asarray(J))), J, aux

    def value_gains(self, gains_list):
        J, aux = self.per_scenario_gains(gains_list)
        return float(self._agg(jnp.asarray(J))), J, aux

    def value_and_grad(self, raw, eps=None, mode="forward"):
        """Objective, its gradient with respect to ``raw`` and the per-scenario details.

        Forward mode: one ``jacfwd`` per scenario, which also yields the costs (the primal
        of the JVP), so a step simulates ``n`` rollouts. Reverse mode: one ``grad`` per
        scenario (diffrax's checkpointed adjoint).
        """
        raw = jnp.asarray(raw, dtype=float)
        if mode == "forward":
            jac, aux = self._jac_fwd(raw, self._eps(eps), *self._args())
            J = aux.pop("J")
        elif mode == "reverse":
            (J, aux), jac = self._grad_rev(raw, self._eps(eps), *self._args())
        else:
            raise ConfigError(f"unknown gradient mode {mode!r}; allowed: forward, reverse")
        self.rollouts += self.n
        jac = np.asarray(jac).reshape(self.n, -1)
        bad = ~np.isfinite(jac)
        self.nonfinite_grad_entries += int(bad.sum())
        jac = np.where(bad, 0.0, jac)
        norms = np.linalg.norm(jac, axis=1, keepdims=True)
        jac = jac * np.minimum(1.0, self.fail_penalty / np.maximum(norms, 1e-300))
        J = np.asarray(J)
        val, wts = self._agg_grad(jnp.asarray(J))
        grad = (np.asarray(wts) @ jac).reshape(np.shape(raw))
        return float(val), grad, J, jax.tree.map(np.asarray, aux)

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, gains, *, sign="tanh", solver: SolverConfig | None = None, plant=None) -> list[dict]:
        """Criteria rows (``criteria_rows``) of gains (one set, or one per scenario)."""
        gl = gains if isinstance(gains, (list, tuple)) else [gains] * self.n
        ctrl = self.ctrl if sign == "tanh" else make_controller(self.name, self.params, sign)
        plants = self.plants if plant is None else [
            make_plant(self.params, plant, s.dm, measurement=self.measurement, friction=self.friction)
            for s in self.scenarios]
        out = run_batch(plants, ctrl, list(gl), self.trajs, chunk=self.n,
                        solver=solver or dataclasses.replace(self.solver, differentiation="reverse"))
        self.rollouts += self.n
        return criteria_rows(out)


@dataclasses.dataclass(frozen=True)
class _CostSpec:
    """The constants of a scenario's cost (module doc): IAE weight ``w``, failure penalty
    ``P``, horizon ``T`` (s), survival weight ``rho``."""

    iae_weight: float
    fail_penalty: float
    horizon: float
    survival_weight: float


def _scenario_cost(spec: _CostSpec, ctrl, gains, plant, traj, s_iae, s_isv, solver):
    """One scenario's cost ``J_s`` and its criteria (module doc)."""
    w, P, T, rho = spec.iae_weight, spec.fail_penalty, spec.horizon, spec.survival_weight
    r = rollout(plant, ctrl, gains, traj, solver=solver)
    iae, isv = jnp.sum(r.iae), jnp.sum(r.isv)
    ok = r.failure == 0
    stable_cost = w * iae / s_iae + (1.0 - w) * isv / s_isv
    stable_cost = jnp.where(jnp.isfinite(stable_cost), stable_cost, 0.0)
    t_star = jnp.clip(failure_time(plant, r), 0.0, T)
    fail_cost = P * (1.0 + rho * (1.0 - t_star / T))
    J = jnp.where(ok, stable_cost, fail_cost)
    return J, dict(iae=iae, isv=isv, failure=r.failure, t_end=r.t_end)


def _raw_cost(spec, ctrl, param):
    """The cost as a function of the raw parameters (``param`` a :class:`Constant`)."""
    def f(raw, eps, plant, traj, s_iae, s_isv, solver):
        return _scenario_cost(spec, ctrl, param.value.gains(raw, eps), plant, traj, s_iae, s_isv, solver)
    return f


_SCENARIOS = (None, None, 0, 0, 0, 0, None)  # raw and eps shared; plant, trajectory, scales each


def _over_scenarios(f, raw, eps, plants, trajs, s_iae, s_isv, solver):
    """``f(raw, eps, plant, traj, s_iae, s_isv, solver)`` for every scenario."""
    return jax.vmap(f, in_axes=_SCENARIOS)(raw, eps, plants, trajs, s_iae, s_isv, solver)


def _scenario_values(spec, ctrl, param, *args):
    return _over_scenarios(_raw_cost(spec, ctrl, param), *args)


def _scenario_values_of_gains(spec, ctrl, gains, plants, trajs, s_iae, s_isv, solver):
    return jax.vmap(lambda g, plant, traj, a, b: _scenario_cost(spec, ctrl, g, plant, traj, a, b, solver))(
        gains, plants, trajs, s_iae, s_isv)


def _scenario_jacobians(spec, ctrl, param, *args):
    return _over_scenarios(_jac_with_primal(_raw_cost(spec, ctrl, param)), *args)


def _scenario_gradients(spec, ctrl, param, *args):
    return _over_scenarios(jax.value_and_grad(_raw_cost(spec, ctrl, param), has_aux=True), *args)


# Module-level programs (their traces kept between runs, sim/_traced.py). The forward
# batches compile without XLA's region-based copy insertion, the gradients with it
# (sim/_jit.py): objective 35 against 39 ms, forward-mode gradient 165-175 against
# 215-220 ms, reverse level (BENCHMARKS.md, log row 62).
_VALUES = filter_jit(_scenario_values, compiler_options=None)
_VALUES_OF_GAINS = filter_jit(_scenario_values_of_gains, compiler_options=None)
_JACOBIANS = filter_jit(_scenario_jacobians)
_GRADIENTS = filter_jit(_scenario_gradients)


def _jac_with_primal(f):
    """jacfwd that also returns the primal output (in the aux dict under "J")."""
    def wrapped(raw, *args):
        def g(r):
            J, aux = f(r, *args)
            return J, dict(aux, J=J)
        return jax.jacfwd(g, has_aux=True)(raw)
    return wrapped
