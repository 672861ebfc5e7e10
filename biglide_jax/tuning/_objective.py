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
import threading
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from ..sim._batch import LANES, batch_devices, criteria_rows, run_batch, stack
from ..sim._closedloop import SolverConfig
from ..sim._engine import Engine, as_engine, run_members, step_doubling_check
from ..sim._jit import jit
from ..sim._traced import Constant
from ..sim._workers import Ahead
from ..controllers import DEFAULT_OMEGA, make_controller
from .._errors import ConfigError
from ..studies._simulate import make_plant
from ..trajectories._trajectories import PAPER_TRAJECTORIES, paper_trajectory
from ._cost import _FAST_GRADIENTS, _GAINS, _GRADIENTS, _JACOBIANS, CostSpec, costs_of

DEFAULT_IAE_WEIGHT = 0.5
DEFAULT_FAIL_PENALTY = 100.0
DEFAULT_SURVIVAL_WEIGHT = 0.01
DEFAULT_TEMPERATURE = 0.1
DEFAULT_CVAR_ALPHA = 0.25
AGGREGATIONS = ("mean", "worst", "cvar")
NORMALISATIONS = ("total", "scenario")
# The tuner's engine: fixed 1 ms steps checked against 2 ms. At 2 ms the cost of the
# unloaded T1 run of a tuned smc-bs (the scenario with the largest gradient) is off by
# 2e-3 and fails the contract; at 1 ms by 1e-4 (tuning/README.md). 64 lanes hold eight
# raw vectors of the default eight scenarios. A run the 1 ms step cannot verify goes to
# the adaptive path at once: in the tuner's small batches (a CMA-ES generation is 72
# runs) a refinement pass costs more than the adaptive runs it saves (CMA-ES at 1,600
# rollouts: 5.6 s against 10.1 s with two refinements).
TUNE_ENGINE = Engine(dt=1e-3, lanes=64, refinements=0)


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


class Objective:
    """The objective of one controller on one plant over a scenario set.

    Build it once (it compiles on first use); ``value``/``value_and_grad`` take the raw
    parameters of an :class:`~biglide_jax.controllers.AbstractParameterisation` and the
    fixed tanh width ``eps``.

    ``warm_gradient``: ``(raw, eps, mode)`` of the first adaptive gradient to be asked
    for, whose program is then traced and compiled in a thread of its own while the
    baseline's references are computed (on a cold start its trace and compilation, about
    28 s for smc-bs, would otherwise follow them); the first gradient waits for it.
    """

    def __init__(self, controller: str, params, plant: str, scenarios, param, *,
                 measurement="link", friction="smooth", iae_weight=DEFAULT_IAE_WEIGHT,
                 aggregation="mean", temperature=DEFAULT_TEMPERATURE, cvar_alpha=DEFAULT_CVAR_ALPHA,
                 fail_penalty=DEFAULT_FAIL_PENALTY, survival_weight=DEFAULT_SURVIVAL_WEIGHT,
                 normalise="total", omega=DEFAULT_OMEGA,
                 solver: SolverConfig = SolverConfig(), engine=TUNE_ENGINE, references=None,
                 warm_gradient=None):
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
        self.engine = tuner_engine(engine, self.horizon, self.survival_weight)
        self.baseline_gains = [self.ctrl.default_gains(self.omega, tr.start) for tr in self.trajs]
        self._plants_st = stack(self.plants)
        self._trajs_st = stack(self.trajs)
        self.rollouts = 0  # every rollout this objective simulated (gradients included)
        self._counting = threading.Lock()  # biglide tune runs its comparison in a thread
        self.nonfinite_grad_entries = 0  # gradient entries zeroed for being NaN / inf
        self.fallbacks = 0  # scenario gradients the fast engine could not verify (run adaptive)
        self._build()
        self._warming = None
        if warm_gradient is not None:
            self._warming = Ahead(self._warm_gradient, *warm_gradient, name="biglide-warm-gradient")
        self.references = references if references is not None else self._references()
        self._set_scales()

    def count_rollouts(self, k: int):
        """Add ``k`` to :attr:`rollouts` (under a lock: the comparison of ``biglide tune``
        evaluates candidates in a thread of its own while the gradient steps run)."""
        with self._counting:
            self.rollouts += int(k)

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
            self.count_rollouts(len(missing))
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
        self._scales = np.asarray(self._s_iae), np.asarray(self._s_isv)

    # ------------------------------------------------------------------ compiled parts
    def _build(self):
        self._spec = CostSpec(self.iae_weight, self.fail_penalty, self.horizon, self.survival_weight)
        self._param_arg = Constant(self.param)  # hashed and keyed by its content (sim/_traced.py)
        self._gathered = {}  # lanes -> the scenarios' stacked arrays at those lanes

        def agg(J):
            return aggregate(J, self.aggregation, temperature=self.temperature, alpha=self.cvar_alpha)

        self._agg = jit(agg)
        self._agg_grad = jit(jax.value_and_grad(agg))

    @staticmethod
    def _eps(eps):
        return None if eps is None else jnp.asarray(eps, dtype=float)

    def _args(self, lanes=None):
        """The stacked scenarios (plants, trajectories, scales), or those at ``lanes``
        (gathered once per set of lanes: a gather per leaf costs more than a tuner's
        step can spare)."""
        args = self._plants_st, self._trajs_st, self._s_iae, self._s_isv
        if lanes is None or np.array_equal(lanes, np.arange(self.n)):
            return args
        key = tuple(np.asarray(lanes).tolist())
        if key not in self._gathered:
            self._gathered[key] = jax.tree.map(lambda x: x[np.asarray(lanes)], args)
        return self._gathered[key]

    @property
    def n(self) -> int:
        return len(self.scenarios)

    def _run(self, gains, scenario):
        """Metrics of members ``i`` (``gains`` row ``i`` on scenario ``scenario[i]``) on the
        engine, each member checked against its contract (:func:`run_members`)."""
        take = lambda tree: jax.tree.map(lambda x: np.asarray(x)[scenario], tree)
        out = run_members(take(self._plants_st), self.ctrl, gains, take(self._trajs_st),
                          engine=self.engine, solver=self.solver, lanes=LANES)
        self.count_rollouts(len(scenario))
        return out

    def _report(self, metrics, scenario):
        """The reported costs ``J_s`` and details of runs on ``scenario`` (indices)."""
        s_iae, s_isv = (x[scenario] for x in self._scales)
        J = costs_of(self._spec, metrics, s_iae, s_isv)
        aux = dict(iae=np.sum(metrics["iae"], -1), isv=np.sum(metrics["isv"], -1),
                   failure=np.asarray(metrics["failure"]), t_end=np.asarray(metrics["t_end"]),
                   engine=np.asarray(metrics["engine"]))
        return J, aux

    # ------------------------------------------------------------------ public API
    def per_candidate(self, raws, eps=None):
        """Per-scenario costs of raw vectors ``raws`` (shape ``(K, *raw)``), all in one
        batch of ``K n`` rollouts on the engine: ``J`` of shape ``(K, n)`` and the details
        (each ``(K, n)``; ``engine`` 0 or more for a verified fixed step, -1 adaptive)."""
        raws = np.asarray(raws, dtype=float)
        K, n = raws.shape[0], self.n
        e = self._eps(eps)
        gains = stack([_GAINS(self._param_arg, jnp.asarray(r), e) for r in raws])
        per_member = jax.tree.map(lambda x: np.asarray(x)[np.repeat(np.arange(K), n)], gains)
        scenario = np.tile(np.arange(n), K)
        J, aux = self._report(self._run(per_member, scenario), scenario)
        return J.reshape(K, n), {k: v.reshape(K, n) for k, v in aux.items()}

    def values(self, raws, eps=None):
        """The objective of each of the raw vectors ``raws``: ``(values (K,), J (K, n),
        details)``, one batch (:meth:`per_candidate`)."""
        J, aux = self.per_candidate(raws, eps)
        return np.array([float(self._agg(jnp.asarray(j))) for j in J]), J, aux

    def per_scenario(self, raw, eps=None):
        """Per-scenario costs and details (numpy) at raw parameters; ``n`` rollouts."""
        J, aux = self.per_candidate(np.asarray(raw)[None], eps)
        return J[0], {k: v[0] for k, v in aux.items()}

    def per_scenario_gains(self, gains_list):
        """Per-scenario costs for explicit per-scenario gains (the baseline); ``n`` rollouts."""
        scenario = np.arange(self.n)
        gains = jax.tree.map(np.asarray, stack(gains_list))
        return self._report(self._run(gains, scenario), scenario)

    def value(self, raw, eps=None):
        J, aux = self.per_scenario(raw, eps)
        return float(self._agg(jnp.asarray(J))), J, aux

    def value_gains(self, gains_list):
        J, aux = self.per_scenario_gains(gains_list)
        return float(self._agg(jnp.asarray(J))), J, aux

    def gradient_solver(self, mode: str, rtol: float | None = None) -> SolverConfig:
        """The adaptive gradient's solver: this objective's (the reference path's) in
        ``mode``, at relative tolerance ``rtol`` where given and different (the absolute
        one scaled with it: a scaled copy of an equal tolerance would differ in its last
        bit). Every tolerance runs in the same compiled program (the tolerances are
        traced: :class:`~biglide_jax.SolverConfig`)."""
        same = rtol is None or rtol == self.solver.rtol
        tol = {} if same else dict(rtol=rtol, atol=self.solver.atol * (rtol / self.solver.rtol))
        return dataclasses.replace(self.solver, differentiation=mode, **tol)

    def _gradient_program(self, raw, eps, mode, rtol, scenarios):
        """The adaptive gradient's program of ``mode`` (forward: ``jacfwd``; reverse:
        ``grad``) at ``raw`` and ``eps`` on the stacked ``scenarios`` (plants,
        trajectories, scales): ``((J, metrics), dJ/draw)`` per scenario."""
        program = _JACOBIANS if mode == "forward" else _GRADIENTS
        return program(self._spec, self.ctrl, self._param_arg, raw, self._eps(eps), *scenarios,
                       self.gradient_solver(mode, rtol))

    def _warm_gradient(self, raw, eps, mode):
        """Trace and compile the adaptive gradient's program of ``mode`` for ``raw`` and
        ``eps`` (their shapes: the scales are placeholders), by running it once, on the
        device the gradient steps will use (:func:`~biglide_jax.sim.on_devices`' first)."""
        ones = jnp.ones(self.n)
        with jax.default_device(batch_devices()[0]):
            out = self._gradient_program(jnp.asarray(raw, dtype=float), eps, mode, None,
                                         (self._plants_st, self._trajs_st, ones, ones))
        jax.block_until_ready(out)

    def _adaptive_gradients(self, raw, eps, mode, redo, rtol):
        """Per-scenario gradients and metrics of the scenarios ``redo`` on the adaptive path.

        Every scenario keeps its own lane of the batch of ``n`` (the others hold copies of
        the first of ``redo``): the vmapped adaptive solve rounds its last SIMD lanes
        differently (BENCHMARKS.md, log row 65), so a scenario's numbers are those of the
        full adaptive batch whichever others are recomputed with it.
        """
        if self._warming is not None:  # its program, compiled while the references ran
            self._warming.join()
            self._warming = None
        lanes = np.where(np.isin(np.arange(self.n), redo), np.arange(self.n), redo[0])
        (_, metrics), jac = self._gradient_program(raw, eps, mode, rtol, self._args(lanes))
        return np.asarray(jac).reshape(self.n, -1), jax.tree.map(np.asarray, metrics)

    def _fast_gradients(self, raw, eps):
        """The fast engine's gradients (step ``h``), the metrics of the run at ``h / 2``
        and which scenarios the contract verified (step doubling against the run at
        ``h``, :func:`~biglide_jax.sim._engine.step_doubling_check`)."""
        jac, at_h, finer = _FAST_GRADIENTS(self._spec, self.ctrl, self._param_arg, raw, self._eps(eps),
                                           *self._args(), self.engine.dt)
        at_h, finer = jax.tree.map(np.array, (at_h, finer))
        ok, _ = step_doubling_check(_summed(finer), _summed(at_h), self.engine.contract)
        return np.array(jac).reshape(self.n, -1), finer, ok

    def value_and_grad(self, raw, eps=None, mode="reverse", fast=False, rtol=None):
        """Objective, its gradient with respect to ``raw`` and the per-scenario details.

        The adaptive gradient unless ``fast`` (as ``biglide tune``, whose default
        ``gradient`` is "adaptive"). With ``fast``, on the fast engine: one batch of the scenarios on the fixed-step driver, the gradient by the
        continuous adjoint at the engine's step ``h`` (1 ms), the costs reported from a
        run at ``h / 2`` checked against the run at ``h`` (the engine's contract); a
        scenario that fails the check is recomputed, value and gradient, on the adaptive
        path, in ``mode``. On the adaptive path every scenario: forward mode, one
        ``jacfwd`` per scenario (which also yields the costs); reverse mode, one ``grad``
        per scenario (diffrax's checkpointed adjoint); at this objective's solver
        tolerance (the reference path's), or at ``rtol`` where given
        (:meth:`gradient_solver`; ``biglide tune``: ``TuneConfig.gradient_rtol`` once a
        scenario is stable). The costs returned are that run's, unverified: what the
        tuner reports as a result comes from :meth:`value` / :meth:`values`.
        """
        if mode not in ("forward", "reverse"):
            raise ConfigError(f"unknown gradient mode {mode!r}; allowed: forward, reverse")
        raw = jnp.asarray(raw, dtype=float)
        n = self.n
        if fast and self.engine.kind != "fast":
            raise ConfigError("the fast gradient needs the fast engine (this objective's is "
                              f"{self.engine.kind!r})")
        if fast:
            jac, metrics, ok = self._fast_gradients(raw, eps)
            metrics["engine"] = np.where(ok, 0, -1).astype(np.int32)
            redo = np.flatnonzero(~ok)
            self.fallbacks += redo.size
        else:
            jac, metrics, redo = None, None, np.arange(n)
        if redo.size:
            jac_a, met_a = self._adaptive_gradients(raw, eps, mode, redo, rtol)
            if jac is None:
                jac, metrics = jac_a, dict(met_a, engine=np.full(n, -1, np.int32))
            else:
                jac[redo] = jac_a[redo]
                for k, v in met_a.items():
                    metrics[k][redo] = v[redo]
        self.count_rollouts(n + (redo.size if fast else 0))
        J, aux = self._report(metrics, np.arange(n))
        bad = ~np.isfinite(jac)
        self.nonfinite_grad_entries += int(bad.sum())
        jac = np.where(bad, 0.0, jac)
        norms = np.linalg.norm(jac, axis=1, keepdims=True)
        jac = jac * np.minimum(1.0, self.fail_penalty / np.maximum(norms, 1e-300))
        val, wts = self._agg_grad(jnp.asarray(J))
        grad = (np.asarray(wts) @ jac).reshape(np.shape(raw))
        return float(val), grad, J, aux

    # ------------------------------------------------------------------ evaluation
    def evaluate(self, gains, *, sign="tanh", solver: SolverConfig | None = None, plant=None) -> list[dict]:
        """Criteria rows (``criteria_rows``) of gains (one set, or one per scenario) on the
        adaptive path (the reference: the baseline's references come from it)."""
        gl = gains if isinstance(gains, (list, tuple)) else [gains] * self.n
        ctrl = self.ctrl if sign == "tanh" else make_controller(self.name, self.params, sign)
        plants = self.plants if plant is None else [
            make_plant(self.params, plant, s.dm, measurement=self.measurement, friction=self.friction)
            for s in self.scenarios]
        out = run_batch(plants, ctrl, list(gl), self.trajs, chunk=self.n,
                        solver=solver or dataclasses.replace(self.solver, differentiation="reverse"))
        self.count_rollouts(self.n)
        return criteria_rows(out)


def _summed(metrics: dict) -> dict:
    """Metrics with the criteria summed over the axes: what the tuner reports of them."""
    return dict(metrics, iae=np.sum(metrics["iae"], -1, keepdims=True),
                isv=np.sum(metrics["isv"], -1, keepdims=True))


def tuner_engine(engine, horizon: float, survival_weight: float) -> Engine:
    """``engine`` with the tuner's contract: what the tuner reports of a scenario is its
    cost ``J_s``. A stable scenario's criteria are held to the engine's contract as they
    are; a failed one costs ``P (1 + rho (1 - t*/T))``, at least ``P``, which moves by
    ``P rho dt*/T``: its failure time to ``rtol T / rho`` keeps ``J_s`` within ``rtol``
    (its criteria up to the failure are not part of it)."""
    eng = as_engine(engine)
    c = eng.contract
    t_tol = horizon if survival_weight <= 0 else min(horizon, c.rtol * horizon / survival_weight)
    return dataclasses.replace(eng, contract=dataclasses.replace(c, t_tol=max(c.t_tol, t_tol),
                                                                 failed_criteria=False))
