"""Gain tuning (``biglide tune``): constraint by construction, objective, gradients, resume.

What is checked, and why each check can fail:

* The parameterisation of every controller family (default and strict) maps *any* raw
  vector, extreme ones included, to gains whose nominal poles satisfy Re p < 0 and
  |p| <= R (a property test with hypothesis); the pole-placement start round-trips.
* The objective's gradient (forward and reverse mode) equals central finite differences
  along random directions; a failed rollout costs a finite penalty with a finite,
  non-zero gradient that delays the failure.
* A short tune lowers the objective; a tune interrupted after a checkpoint and resumed
  continues the same history as one that was never interrupted.
* The aggregations (mean, smooth max, CVaR) behave as documented; tuned gains read back.

Everything runs on the rigid plant with two scenarios and shares one compiled objective,
but for one short run on the elastic plant (three tuning steps that lower the objective).
"""

from __future__ import annotations

import dataclasses
import json
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import biglide_jax as bj
import biglide_jax.studies._reproduce as rp
import biglide_jax.tuning as tu
from biglide_jax.cli import main as cli_main
from biglide_jax.tuning._objective import Objective, Scenario, aggregate, parse_scenarios
from biglide_jax.tuning._param import FAMILIES, make_parameterisation

PARAMS = bj.paper_params()
R = 0.5 * float(PARAMS.omega_r)
POSES = tuple(sorted({tuple(np.asarray(bj.paper_trajectory(t).start).tolist()) for t in bj.PAPER_TRAJECTORIES}))
SCEN = (Scenario("T1", 0.816), Scenario("T2", 0.0))


def _param(name, **kw):
    ctrl = bj.make_controller(name, PARAMS)
    return make_parameterisation(ctrl, R, poses=POSES, **kw)


VARIANTS = [(n, {}) for n in FAMILIES] + [
    ("smc-bs", dict(strict=True)), ("smc", dict(strict=True)),
    ("smc-bs", dict(tune_eps=True)), ("smc-bs", dict(strict=True, tune_eps=True)),
]
_GAINS = {}


def _gains_fn(name, kw):
    key = (name, tuple(sorted(kw.items())))
    if key not in _GAINS:
        par = _param(name, **kw)
        _GAINS[key] = (par, jax.jit(lambda u: par.gains(u)))
    return _GAINS[key]


# --------------------------------------------------------------------------------------
# 1. the constraint holds by construction
# --------------------------------------------------------------------------------------
@pytest.mark.parametrize("name,kw", VARIANTS, ids=[f"{n}{'-' + '-'.join(k) if k else ''}" for n, k in VARIANTS])
# derandomize: the same examples on every run (seeded by the test, not by the clock)
@settings(max_examples=40, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_parameterisation_always_feasible(name, kw, data):
    par, fn = _gains_fn(name, kw)
    u = data.draw(arrays(np.float64, (2, par.n_raw),
                         elements=st.floats(-60, 60, allow_nan=False, allow_infinity=False)))
    g = fn(jnp.asarray(u))
    vals = np.concatenate([np.ravel(v) for v in g.as_dict().values()])
    assert np.all(np.isfinite(vals)) and np.all(vals >= 0)
    # the nominal poles as the controllers compute them (at every start pose for PID)
    for P in par.poses:
        poles = np.asarray(par.controller.poles(g, jnp.asarray(P)))
        assert np.all(poles.real < 0), (u, poles)
        assert np.all(np.abs(poles) <= R * (1 + 1e-7)), (u, poles)
    if kw.get("strict"):
        assert par.feasible(g, strict=True), (u, par.poles(g, strict=True))
    if "eps" in g.KEYS:
        assert np.all(np.asarray(g.eps) >= (par.eps_floor if kw.get("tune_eps") else 0.05) - 1e-12)


@pytest.mark.parametrize("name,kw", VARIANTS, ids=[f"{n}{'-' + '-'.join(k) if k else ''}" for n, k in VARIANTS])
def test_parameterisation_gradients_finite_and_equal(name, kw):
    """Reverse and forward mode agree and are finite (a where-NaN in the map once zeroed a
    gradient component in reverse mode only)."""
    par, _ = _gains_fn(name, kw)
    rng = np.random.default_rng(3)
    w = None

    def f(u):
        vals = jnp.concatenate([jnp.ravel(v) for v in jax.tree.leaves(par.gains(u))])
        return jnp.sum(jnp.log1p(vals) * jnp.arange(1, vals.size + 1))

    for u in (np.zeros((2, par.n_raw)), rng.normal(size=(2, par.n_raw)) * 3, np.full((2, par.n_raw), 6.0)):
        gr = np.asarray(jax.grad(f)(jnp.asarray(u)))
        gf = np.asarray(jax.jacfwd(f)(jnp.asarray(u)))
        assert np.all(np.isfinite(gr)) and np.all(np.isfinite(gf))
        np.testing.assert_allclose(gr, gf, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("name", FAMILIES)
def test_pole_placement_round_trips(name):
    par, fn = _gains_fn(name, {})
    ctrl = par.controller
    g0 = par.start_gains(10.0)
    if not par.pose_dependent:
        # the reference of a pose-independent family is the controller's own pole placement
        for k, v in ctrl.default_gains(10.0, jnp.asarray(par.poses[0])).as_dict().items():
            np.testing.assert_array_equal(np.asarray(getattr(g0, k)), v)
    g1 = fn(jnp.asarray(par.raw_from_gains(g0)))
    assert par.feasible(g1)
    if name == "pid-op":
        # the y-axis operational mass varies 12-fold over the start poses: a triple pole for the
        # lightest is not Hurwitz for the heaviest (needs < 9), so the start is retracted
        assert not par.feasible(g0)
        return
    for k in g0.KEYS:
        np.testing.assert_allclose(np.asarray(getattr(g1, k)), np.asarray(getattr(g0, k)), rtol=1e-6)


def test_parameterisation_found_from_the_controller():
    """The tuner takes the parameterisation the controller class names; the tunable families
    are the registered controllers that name one, and a controller without one is refused."""
    assert FAMILIES == tuple(n for n, c in bj.CONTROLLERS.items() if c.parameterisation is not None)
    assert set(FAMILIES) == {"smc-bs", "smc", "ctc", "pid-joint", "pid-op", "composite", "cascade"}
    for name in FAMILIES:
        par = _param(name)
        assert type(par) is bj.controller_class(name).parameterisation and par.name == name
        assert isinstance(par, tu.AbstractParameterisation)

    class Untunable(bj.CTC):
        name = "untunable"
        parameterisation = None

    with pytest.raises(bj.ConfigError, match="no tuning parameterisation for controller 'untunable'"):
        make_parameterisation(Untunable(PARAMS), R, poses=POSES)


def test_raw_columns():
    """The raw columns per family and option, in order (saved checkpoints and CMA-ES depend on it)."""
    assert _param("smc-bs").columns == ("r", "a", "gamma")
    assert _param("smc-bs", strict=True, tune_eps=True).columns == ("r", "a", "f", "eps")
    assert _param("smc", strict=True).columns == ("lam", "k", "f")
    assert _param("smc", tune_eps=True).columns == ("lam", "k", "eta", "eps")
    for name in ("ctc", "pid-joint", "pid-op"):
        # no switching term: strict and tune_eps change nothing
        assert _param(name, strict=True, tune_eps=True).columns == ("p", "w", "a")
        assert not _param(name).has_switching
    assert _param("smc").has_switching and _param("smc-bs").size == 6


def test_strict_start_is_made_feasible():
    par = _param("smc-bs", strict=True)
    g0 = par.controller.default_gains(10.0, jnp.asarray(POSES[0]))
    assert not par.feasible(g0, strict=True)  # gamma/eps = 800 1/s breaks the bound
    g1 = par.gains(jnp.asarray(par.raw_from_gains(g0)))
    assert par.feasible(g1, strict=True)
    np.testing.assert_allclose(np.asarray(g1.k), np.asarray(g0.k), rtol=1e-6)


# --------------------------------------------------------------------------------------
# 2. aggregations and scenarios
# --------------------------------------------------------------------------------------
def test_aggregations():
    J = jnp.array([1.0, 2.0, 3.0, 10.0])
    assert float(aggregate(J, "mean")) == pytest.approx(4.0)
    w = float(aggregate(J, "worst", temperature=0.1))
    assert 10.0 <= w <= 10.0 + 0.1 * np.log(4) + 1e-12
    assert float(aggregate(J, "cvar", alpha=0.25)) == pytest.approx(10.0)
    assert float(aggregate(J, "cvar", alpha=0.5)) == pytest.approx(6.5)
    assert float(aggregate(J, "cvar", alpha=0.375)) == pytest.approx((10 + 0.5 * 3) / 1.5)
    g = jax.grad(lambda j: aggregate(j, "worst", temperature=0.1))(J)
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.sum(g)) == pytest.approx(1.0)


def test_parse_scenarios():
    s = parse_scenarios(None, PARAMS)
    assert len(s) == 8 and s[1] == Scenario("T1", 0.816)
    assert parse_scenarios(["T2@0.4", "T1-T2"], PARAMS) == (
        Scenario("T2", 0.4), Scenario("T1", 0.0), Scenario("T1", 0.816), Scenario("T2", 0.0),
        Scenario("T2", 0.816))
    with pytest.raises(bj.ConfigError):
        parse_scenarios(["T9"], PARAMS)
    with pytest.raises(bj.ConfigError):
        parse_scenarios(["T1@-1"], PARAMS)


# --------------------------------------------------------------------------------------
# 3. the objective: gradient against finite differences, failure penalty
# --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def problem():
    # The gradient at the reference path's tolerance, where it is checked against finite
    # differences and its costs against the engine's; the default's looser one is checked
    # against it (test_the_default_gradient_tolerance_*).
    cfg = tu.TuneConfig(controller="smc-bs", plant="rigid", scenarios=tuple((s.trajectory, s.dm) for s in SCEN),
                        steps=6, checkpoint_every=2, grad_mode="forward", lr=0.1, gradient_rtol=1e-7)
    return tu.build_problem(cfg, PARAMS)


def test_baseline_scores_one(problem):
    obj = problem.objective
    v, J, aux = obj.value_gains(obj.baseline_gains)
    assert np.all(aux["failure"] == 0)
    assert v == pytest.approx(1.0, rel=1e-6)  # mean of w IAE/IAE_ref + (1-w) ISV/ISV_ref
    v2, _, _ = obj.value(problem.raw0, problem.eps_at(0))
    assert v2 == pytest.approx(1.0, rel=1e-6)


def _fd_check(problem, raw, mode, seed, rel):
    obj, eps = problem.objective, problem.eps_at(0)
    v, g, J, aux = obj.value_and_grad(raw, eps, mode)
    rng = np.random.default_rng(seed)
    d = rng.normal(size=np.shape(raw))
    d /= np.linalg.norm(d)
    h = 1e-3
    vp, _, _ = obj.value(raw + h * d, eps)
    vm, _, _ = obj.value(raw - h * d, eps)
    fd = (vp - vm) / (2 * h)
    an = float(np.sum(g * d))
    assert np.isfinite(an)
    assert an == pytest.approx(fd, rel=rel, abs=1e-4 * max(1.0, abs(v))), (an, fd)
    return v, g


def test_gradient_matches_finite_differences(problem):
    raw = problem.raw0 + np.array([[0.3, -0.2, 0.4], [-0.1, 0.2, -0.3]])
    for seed in (0, 1):
        _fd_check(problem, raw, "forward", seed, rel=2e-3)
    assert problem.objective.nonfinite_grad_entries == 0


def test_reverse_gradient_matches_finite_differences(problem):
    raw = problem.raw0 + np.array([[0.3, -0.2, 0.4], [-0.1, 0.2, -0.3]])
    _fd_check(problem, raw, "reverse", 2, rel=2e-3)
    assert problem.objective.nonfinite_grad_entries == 0


def test_fast_gradient_agrees_with_the_adaptive_one(problem):
    # Stable scenarios on the rigid plant: the fast engine's costs are verified (engine
    # code 0) and within the contract of the adaptive ones; its gradient (continuous
    # adjoint at 1 ms) within a few per cent (the adaptive one is checked against finite
    # differences above).
    obj, eps = problem.objective, problem.eps_at(0)
    raw = problem.raw0 + np.array([[0.3, -0.2, 0.4], [-0.1, 0.2, -0.3]])
    before = obj.fallbacks
    v, g, J, aux = obj.value_and_grad(raw, eps, "reverse", fast=True)
    va, ga, Ja, auxa = obj.value_and_grad(raw, eps, "reverse", fast=False)
    assert aux["engine"].tolist() == [0, 0] and auxa["engine"].tolist() == [-1, -1]
    assert obj.fallbacks == before
    np.testing.assert_allclose(J, Ja, rtol=1e-3)
    assert np.linalg.norm(g - ga) <= 0.05 * np.linalg.norm(ga)


def test_fast_gradient_recomputes_what_it_cannot_verify(problem):
    # A contract no fixed step meets (rtol 0, no floors): every scenario is recomputed on
    # the adaptive path, and the result is the adaptive one to the last bit.
    import dataclasses
    obj, eps = problem.objective, problem.eps_at(0)
    raw = problem.raw0 + np.array([[0.2, 0.1, -0.2], [0.1, -0.3, 0.2]])
    engine = obj.engine
    try:
        obj.engine = dataclasses.replace(engine, contract=bj.AccuracyContract(
            rtol=0.0, iae_floor=0.0, isv_floor=0.0, t_tol=0.0, failed_criteria=False))
        before = obj.fallbacks
        v, g, J, aux = obj.value_and_grad(raw, eps, "reverse", fast=True)
        assert obj.fallbacks - before == obj.n
    finally:
        obj.engine = engine
    va, ga, Ja, auxa = obj.value_and_grad(raw, eps, "reverse", fast=False)
    assert aux["engine"].tolist() == [-1, -1]
    np.testing.assert_array_equal(g, ga)
    np.testing.assert_array_equal(J, Ja)


def test_batched_values_equal_single_ones(problem):
    # CMA-ES and random search evaluate their candidates in batches: a candidate's value
    # must not depend on the batch it is in.
    obj, eps = problem.objective, problem.eps_at(0)
    rng = np.random.default_rng(3)
    raws = np.stack([problem.raw0] + [problem.raw0 + rng.normal(scale=0.3, size=np.shape(problem.raw0))
                                      for _ in range(4)])
    vals, J, aux = obj.values(raws, eps)
    assert J.shape == (5, obj.n) and aux["engine"].shape == (5, obj.n)
    for k in (0, 3):
        v, Jk, _ = obj.value(raws[k], eps)
        assert v == vals[k]
        np.testing.assert_array_equal(Jk, J[k])
    # and the engine's values agree with the adaptive path's within the contract
    _, Ja, _ = problem.objective.value_and_grad(raws[1], eps, "reverse", fast=False)[1:]
    np.testing.assert_allclose(J[1], Ja, rtol=1e-3)


def test_a_time_limited_random_search_draws_the_same_candidates(problem):
    # compare.py --equal-time gives the black-box methods a wall time and a budget they
    # never reach: the search stops after a block, its candidates those of a budgeted one
    from biglide_jax.tuning._baselines import RANDOM_BLOCK
    n = problem.objective.n
    timed = tu.random_search(problem, 10 ** 9, seconds=1e-9)
    budgeted = tu.random_search(problem, RANDOM_BLOCK * n)
    assert len(timed["trace"]) == RANDOM_BLOCK
    assert [t["objective"] for t in timed["trace"]] == [t["objective"] for t in budgeted["trace"]]
    assert all(t["seconds"] >= 0 for t in timed["trace"])


def test_the_comparison_run_beside_the_steps_is_the_one_run_alone(problem):
    # biglide tune runs CMA-ES and random search in a thread of their own, on the devices
    # its gradient steps leave idle (tuning/_alongside.py): their numbers are those of a
    # run alone, and every rollout is counted once
    import threading
    from biglide_jax.tuning._alongside import Alongside
    from biglide_jax.tuning._baselines import RANDOM_BLOCK
    from biglide_jax.tuning._evaluate import run_blackbox
    obj = problem.objective
    budget = 12 * obj.n  # CMA-ES: a generation of 9 and one of 3; random search: one block
    alone = run_blackbox(problem, budget)
    before = obj.rollouts
    with Alongside(jax.devices()[-1:]) as side:
        assert side.beside
        got = side.wait(side.submit(run_blackbox, problem, budget, stop=side.stopping.is_set))
    assert obj.rollouts - before == got["rollouts"] == 2 * budget
    for method in ("cma-es", "random"):
        assert [t["objective"] for t in got[method]["trace"]] == \
            [t["objective"] for t in alone[method]["trace"]]
        assert got[method]["best"] == alone[method]["best"]
    # left by an exception, it stops its task after the current batch, far short of its
    # budget, and drops the tasks not begun
    ran = []
    with pytest.raises(RuntimeError):
        with Alongside(jax.devices()[-1:]) as side:
            side.submit(run_blackbox, problem, 10 ** 6, stop=side.stopping.is_set)
            side.submit(ran.append, "dropped")
            raise RuntimeError
    first_batches = (got["cma-es"]["popsize"] + RANDOM_BLOCK) * obj.n
    assert obj.rollouts - before - got["rollouts"] <= first_batches
    assert ran == []
    # with no device to spare, a task runs in the caller's thread when its result is asked for
    side = Alongside(None)
    task = side.submit(lambda: ran.append(threading.get_ident()) or len(ran))
    assert not side.beside and ran == []
    assert side.wait(task) == 1 and side.wait(task) == 1 and ran == [threading.get_ident()]


def test_the_tuners_contract_holds_a_failed_scenario_to_its_cost():
    from biglide_jax.tuning._objective import tuner_engine
    eng = tuner_engine("fast", 2.0, 0.01)
    # J = P (1 + rho (1 - t/T)) moves by P rho dt / T: dt = rtol T / rho keeps it in rtol
    assert eng.contract.t_tol == pytest.approx(1e-3 * 2.0 / 0.01)
    assert not eng.contract.failed_criteria
    assert tuner_engine("fast", 2.0, 0.0).contract.t_tol == 2.0
    with pytest.raises(bj.ConfigError):
        tu.TuneConfig(engine="adaptive", gradient="fast").check()
    with pytest.raises(bj.ConfigError):
        tu.TuneConfig(gradient="exact").check()
    with pytest.raises(bj.ConfigError):
        tu.TuneConfig(engine_dt=0.0).check()


@pytest.fixture(scope="module")
def elastic_problem():
    cfg = tu.TuneConfig(controller="ctc", plant="elastic", scenarios=(("T2", 0.3),), steps=3,
                        checkpoint_every=3, grad_mode="forward", lr=0.1)
    return tu.build_problem(cfg, PARAMS)


def test_the_first_step_is_the_measurements_gradient(elastic_problem, tmp_path, monkeypatch):
    """The measurement of the gradient's cost ends with the first step's very call (raw0,
    eps_at(0), the reference tolerance), so the tune takes that result instead of computing
    it again: the same history as a tune that measures nothing, one gradient fewer. And on
    the elastic plant, three steps from the pole-placement start lower the objective, with
    finite gradients throughout."""
    p = elastic_problem
    plain = tu.optimise(p, out_dir=tmp_path / "plain", progress=False, measure=False)["history"]
    # the baseline scores 1 up to the difference between the batched program that computed
    # the references and the differentiable one (a lightly damped loop: 5e-6 here)
    assert len(plain) == 3 and plain[0]["objective"] == pytest.approx(1.0, rel=1e-4)
    assert all(np.isfinite(r["objective"]) for r in plain)
    assert plain[-1]["objective"] < 0.9 * plain[0]["objective"]
    assert p.objective.nonfinite_grad_entries == 0
    # the first step at the reference path's tolerance, the others at the gradient's once
    # the scenario was stable at the step before
    assert all(r["stable"] == 1 for r in plain)
    assert [r["gradient_rtol"] for r in plain] == [p.objective.solver.rtol] + [tu.DEFAULT_GRADIENT_RTOL["elastic"]] * 2
    obj = p.objective
    calls = []
    real = type(obj).value_and_grad

    def counted(self, *args, **kwargs):
        calls.append(args)
        return real(self, *args, **kwargs)

    monkeypatch.setattr(type(obj), "value_and_grad", counted)
    state = tu.optimise(p, out_dir=tmp_path / "measured", progress=False, measure=True)
    timing = ("wall_s", "step_s", "rollouts")  # the measurement's rollouts are counted too
    same = lambda hist: [{k: v for k, v in r.items() if k not in timing} for r in hist]
    assert same(state["history"]) == same(plain)
    # one compiling call and MEASURE_REPEATS timed ones, then the steps after the first
    assert len(calls) == 1 + tu._optimise.MEASURE_REPEATS + len(plain) - 1
    assert state["timings"]["forward_grad_s"] > 0


def test_a_warmed_objective_tunes_as_a_cold_one(elastic_problem, tmp_path):
    """``biglide tune`` builds its problem with ``warm=True``: the first gradient step's
    program is run once, in a thread of its own, while the references are computed, and
    the first gradient waits for it. It changes no number: the same history as the
    problem built without it."""
    p = elastic_problem
    plain = tu.optimise(p, out_dir=tmp_path / "plain", progress=False, measure=False)["history"]
    warmed = tu.build_problem(p.config, PARAMS, references=p.objective.references, warm=True)
    obj = warmed.objective
    assert obj._warming is not None
    # what the thread runs, here in this thread, where an error would surface
    obj._warm_gradient(warmed.raw0, warmed.eps_at(0), p.config.grad_mode)
    state = tu.optimise(warmed, out_dir=tmp_path / "warmed", progress=False, measure=False)
    assert obj._warming is None  # joined by the first gradient
    timing = ("wall_s", "step_s", "rollouts")
    same = lambda hist: [{k: v for k, v in r.items() if k not in timing} for r in hist]
    assert same(state["history"]) == same(plain)
    # nothing to warm where the tune takes no step, or measures both modes first
    for change in (dict(steps=0), dict(grad_mode="auto")):
        cfg = dataclasses.replace(p.config, **change)
        assert tu.build_problem(cfg, PARAMS, references=p.objective.references,
                                warm=True).objective._warming is None


def test_the_reference_tolerance_asked_for_is_the_reference_solver(problem):
    # the rigid plant's default gradient tolerance is the reference's: the same solver,
    # not a copy whose absolute tolerance differs in its last bit
    obj = problem.objective
    assert tu.TuneConfig(plant="rigid").gradient_tolerance() == obj.solver.rtol
    assert obj.gradient_solver("reverse", obj.solver.rtol) == obj.gradient_solver("reverse")
    assert obj.gradient_solver("reverse").atol == obj.solver.atol
    loose = obj.gradient_solver("reverse", 1e-5)
    assert loose.rtol == 1e-5 and loose.atol == pytest.approx(1e-8, rel=1e-12)


def test_the_default_gradient_tolerance_keeps_the_direction(elastic_problem):
    """The looser tolerance of a settled tune's steps (1e-5) against the reference path's
    (1e-7): the same direction, and costs near the verified ones."""
    obj, eps = elastic_problem.objective, elastic_problem.eps_at(0)
    raw = np.asarray(elastic_problem.raw0) + 0.2
    assert obj.gradient_solver("forward", tu.DEFAULT_GRADIENT_RTOL["elastic"]).rtol == tu.DEFAULT_GRADIENT_RTOL["elastic"]
    v_ref, g_ref, J_ref, _ = obj.value_and_grad(raw, eps, "forward")
    v, g, J, _ = obj.value_and_grad(raw, eps, "forward", rtol=tu.DEFAULT_GRADIENT_RTOL["elastic"])
    assert not np.array_equal(g, g_ref)  # another solve
    cos = float(np.sum(g * g_ref) / (np.linalg.norm(g) * np.linalg.norm(g_ref)))
    assert cos > 0.999, cos
    assert v == pytest.approx(v_ref, rel=3e-3)
    verified, _, _ = obj.value(raw, eps)
    assert v == pytest.approx(verified, rel=3e-3)


def test_failure_penalty_is_finite_and_pushes_back(problem):
    obj = problem.objective
    raw = np.array(problem.raw0)
    raw[1, 2] = -8.0  # gamma_y ~ 0.07 m/s^2: the payload of T1 pulls the robot into the singularity
    v, g, J, aux = obj.value_and_grad(raw, problem.eps_at(0), "forward")
    assert aux["failure"][0] != 0 and aux["failure"][1] == 0
    P = obj.fail_penalty
    assert P <= J[0] <= P * (1 + obj.survival_weight) and np.isfinite(v)
    assert np.all(np.isfinite(g)) and np.linalg.norm(g) > 0
    assert obj.nonfinite_grad_entries == 0  # finite by itself, not by the sanitiser
    # the gradient raises gamma_y (delays the fall): a step along -g delays the failure
    assert g[1, 2] < 0
    _, _, aux2 = obj.value(raw - 0.5 * g / np.linalg.norm(g), problem.eps_at(0))
    assert aux2["failure"][0] == 0 or aux2["t_end"][0] > aux["t_end"][0]


# --------------------------------------------------------------------------------------
# 4. a short tune lowers the objective; resume continues the same history
# --------------------------------------------------------------------------------------
_COMPARE = ("objective", "iae_term", "isv_term", "k_x", "k_y", "beta_x", "beta_y", "gamma_x", "gamma_y")


def test_short_tune_lowers_objective_and_resumes(problem, tmp_path):
    full = tu.optimise(problem, out_dir=tmp_path / "full", progress=False, measure=False)
    hist = full["history"]
    assert len(hist) == 6 and hist[0]["objective"] == pytest.approx(1.0, rel=1e-6)
    assert min(r["objective"] for r in hist[1:]) < 0.95 * hist[0]["objective"]
    assert hist[-1]["objective"] < hist[0]["objective"]

    # interrupted after step index 2 (the checkpoint holds steps 0-1), then resumed
    def stop(k, row):
        if k == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        tu.optimise(problem, out_dir=tmp_path / "cut", progress=False, measure=False, callback=stop)
    again = tu.optimise(problem, out_dir=tmp_path / "cut", progress=False, measure=False)
    assert again["resumed_at"] == 2
    assert len(again["history"]) == len(hist)
    for a, b in zip(again["history"], hist):
        for k in _COMPARE:
            assert a[k] == pytest.approx(b[k], rel=1e-9, abs=1e-12), (k, a["step"])
    np.testing.assert_allclose(again["raw"], full["raw"], rtol=1e-9)
    # the iterates kept for the selection: the lowest along the history, resumed or not
    want = sorted((r["objective"], r["step"]) for r in hist)[:tu.RECHECKED - 1]
    assert [(e["objective"], e["step"]) for e in full["lowest"]] == want
    assert [e["step"] for e in again["lowest"]] == [s for _, s in want]
    # the checkpoint of another configuration is refused
    other = tu.Problem(problem.config.__class__(**{**problem.config.__dict__, "lr": 0.05}),
                       problem.params, problem.scenarios, problem.param, problem.objective,
                       problem.raw0, problem.radius)
    with pytest.raises(bj.ConfigError):
        tu.optimise(other, out_dir=tmp_path / "cut", progress=False, measure=False)


def test_the_tuned_point_is_chosen_by_verified_costs(problem):
    """The steps' objectives are the gradient's own runs, unverified: the selection
    evaluates the lowest iterates and the last update again on the engine and takes the
    lowest verified value, whatever the history claimed."""
    obj, eps = problem.objective, problem.final_eps
    rng = np.random.default_rng(5)
    raws = [np.asarray(problem.raw0) + rng.normal(scale=0.3, size=np.shape(problem.raw0)) for _ in range(4)]
    vals, J, _ = obj.values(np.stack(raws), eps)
    order = np.argsort(vals)
    assert vals[order[0]] < vals[order[1]]
    # the history ranks them the wrong way round: the worst point claims the lowest value
    claimed = {int(i): float(c) for i, c in zip(order[::-1], (0.1, 0.2, 0.3))}
    lowest = [dict(objective=claimed[i], raw=raws[i], step=10 + i) for i in order[::-1][:3]]
    sel = tu.select_tuned(problem, dict(lowest=lowest, raw=raws[order[0]]))
    np.testing.assert_array_equal(sel.raw, raws[order[0]])
    assert sel.step is None and "last update" in sel.description
    assert sel.value == vals[order[0]]
    np.testing.assert_array_equal(sel.J, J[order[0]])
    assert sel.history_gap == pytest.approx(max(abs(vals[i] - c) for i, c in claimed.items()), rel=1e-12)
    # the best among the iterates of the history: its step
    lowest = [dict(objective=0.5, raw=raws[i], step=10 + i) for i in order[:3]]
    sel = tu.select_tuned(problem, dict(lowest=lowest, raw=raws[order[3]]))
    assert sel.step == 10 + order[0] and sel.value == vals[order[0]]
    # under eps annealing the earlier iterates were scored at wider eps: the last update
    annealed = tu.Problem(problem.config.__class__(**{**problem.config.__dict__, "eps_final": 0.02}),
                          problem.params, problem.scenarios, problem.param, problem.objective,
                          problem.raw0, problem.radius)
    sel = tu.select_tuned(annealed, dict(lowest=lowest, raw=raws[order[3]]))
    np.testing.assert_array_equal(sel.raw, raws[order[3]])
    assert sel.history_gap is None and "annealed" in sel.description


def test_tuned_gains_from_dir(tmp_path):
    d = tmp_path / "smc-bs-rigid"
    d.mkdir()
    (d / "gains.json").write_text(json.dumps({"k": [12.0, 11.0], "beta": [10.0, 9.0],
                                              "gamma": [90.0, 80.0], "eps": [0.05, 0.05]}))
    (d / "result.json").write_text(json.dumps({"controller": "smc-bs", "plant": "rigid"}))
    out = tu.tuned_gains_from_dir(tmp_path)
    assert set(out) == {"smc-bs"} and isinstance(out["smc-bs"], bj.SMCBSGains)
    np.testing.assert_allclose(np.asarray(out["smc-bs"].gamma), [90.0, 80.0])
    assert tu.tuned_gains_from_dir(d, as_dict=True)["smc-bs"]["k"] == [12.0, 11.0]
    with pytest.raises(bj.ConfigError):
        tu.tuned_gains_from_dir(tmp_path / "missing")
    # the tune made on the plant asked for wins, and the source says which one was taken
    e = tmp_path / "smc-bs-elastic"
    e.mkdir()
    (e / "gains.json").write_text(json.dumps({"k": [3.0, 3.0], "beta": [1.0, 1.0],
                                              "gamma": [1.0, 1.0], "eps": [0.05, 0.05]}))
    (e / "result.json").write_text(json.dumps({"controller": "smc-bs", "plant": "elastic"}))
    for plant, want in (("rigid", 12.0), ("elastic", 3.0)):
        g, src = tu.tuned_gains_from_dir(tmp_path, plant=plant, with_source=True)["smc-bs"]
        assert float(np.asarray(g.k)[0]) == want and src["plant"] == plant
    (e / "result.json").write_text("{not json")
    with pytest.raises(bj.ConfigError, match="malformed"):
        tu.tuned_gains_from_dir(tmp_path)


def test_reproduce_adds_tuned_controllers(tmp_path):
    """``biglide reproduce --tuned``: the tuned rows are the same rollouts as ``biglide eval``
    of those gains, and the report compares them with the baseline."""
    d = tmp_path / "tune" / "smc-bs-rigid"
    d.mkdir(parents=True)
    gains = {"k": [14.0, 14.0], "beta": [12.0, 12.0], "gamma": [150.0, 150.0], "eps": [0.05, 0.05]}
    (d / "gains.json").write_text(json.dumps(gains))
    (d / "result.json").write_text(json.dumps({"controller": "smc-bs", "plant": "rigid"}))
    tuned = rp._load_tuned(tmp_path / "tune")
    assert set(tuned["rigid"]) == set(tuned["elastic"]) == {"smc-bs"}
    p = bj.paper_params()
    trajs, dms = ["T1", "T2"], [0.0, 0.816]
    rows, series = rp._tuned_study(p, "rigid", tuned["rigid"], trajs, dms)
    assert [r["controller"] for r in rows] == ["smc-bs-tuned"] * 4
    assert set(series) == {("smc-bs-tuned", t, dm) for t in trajs for dm in dms}
    tu.write_gain_table(tmp_path / "gains.csv", {"tuned": gains})
    table = bj.parse_gain_table(bj.read_gain_table(tmp_path / "gains.csv"), "smc-bs")
    # the adaptive path, as the plotted (time-series) runs of reproduce
    ev = bj.evaluate("smc-bs", table, trajectories=trajs, dms=dms, params=p, plant="rigid",
                     engine="adaptive")
    by = {(r["trajectory"], r["dm"]): r for r in ev.to_dict("records")}
    for r in rows:
        np.testing.assert_allclose(r["iae_x"], by[(r["trajectory"], r["dm"])]["iae_x"], rtol=1e-9)
    base, _ = rp.study(p, "rigid", ["smc-bs"], trajs, dms)
    cap = {"rigid": {"smc-bs": 0.816, "smc-bs-tuned": 0.5}}
    text = "\n".join(rp._tuned_section({"rigid": base + rows}, cap, {"rigid": tuned["rigid"]}))
    assert "| rigid | smc-bs | rigid (`" in text and "0.816 -> 0.5" in text


def test_reproduce_runs_on_device_workers_as_it_runs_alone():
    """``biglide reproduce`` gives its runs to one worker thread per device
    (``sim/_workers.py``): two threads tracing and running the same program at once give
    the rows of a run in the caller's thread, each task's batches on its own group."""
    from biglide_jax.sim._workers import DeviceWorkers
    p = bj.paper_params()
    trajs, dms = ["T1", "T2"], [0.0, 0.816]
    alone = rp.study(p, "rigid", ["smc-bs"], trajs, dms)
    dev = jax.devices()[0]
    seen = []

    def task(kind):
        seen.append(bj.batch_devices())
        return rp.study(p, kind, ["smc-bs"], trajs, dms)

    with DeviceWorkers([(dev,), (dev,)]) as workers:
        assert workers.beside
        handles = [workers.submit(task, "rigid") for _ in range(3)]
        got = [workers.wait(h) for h in handles]
    assert seen == [[dev]] * 3
    for rows, series in got:
        assert rows == alone[0]
        for key, s in alone[1].items():
            np.testing.assert_array_equal(series[key]["P"], s["P"])
    with pytest.raises(ValueError, match="at least one device"):
        DeviceWorkers([(dev,), ()])
    # no workers: the task runs in the caller's thread when its result is asked for
    lazy = DeviceWorkers().submit(task, "rigid")
    assert len(seen) == 3 and lazy.result()[0] == alone[0] and len(seen) == 4


def test_studies_without_figures_run_the_program_of_the_one_with_them(caplog):
    """On the adaptive engine a study without time series (the sensitivity study) and a
    payload-capacity search run the compiled program of the study with them
    (``studies/_runs.saved_samples``): nothing is traced or compiled again, and the rows
    are those of the study with series, bit for bit."""
    from biglide_jax.studies._capacity import payload_capacity
    p = bj.paper_params()
    trajs, dms = ["T1", "T2"], [0.0, 0.816]
    with_series, series = rp.study(p, "rigid", ["smc-bs"], trajs, dms)
    assert set(series) == {("smc-bs", t, dm) for t in trajs for dm in dms}
    ctrl = bj.make_controller("smc-bs", p)
    gains = {t: ctrl.default_gains(bj.DEFAULT_OMEGA, bj.paper_trajectory(t).start) for t in trajs}
    with jax.log_compiles(True), caplog.at_level("WARNING"):
        caplog.clear()
        rows, none = rp.study(p, "rigid", ["smc-bs"], trajs, dms, n_save=0, engine="adaptive")
        cap = payload_capacity(p, "rigid", "smc-bs", dm_max=0.816, iters=1, gains=gains,
                               engine="adaptive")
    # the library's programs are jax.jit's "call" (sim/_jit.py) or "flat" (sim/_traced.py)
    compiled = [r.getMessage() for r in caplog.records if re.search(r"\b(call|flat)\b", r.getMessage())]
    assert compiled == [], compiled
    assert none == {} and rows == with_series
    assert set(cap) == set(trajs)


def test_config_is_validated():
    with pytest.raises(bj.ConfigError):
        tu.TuneConfig(controller="nope").check()
    with pytest.raises(bj.ConfigError):
        tu.TuneConfig(objective="median").check()
    with pytest.raises(bj.ConfigError, match="measurement"):
        tu.TuneConfig(measurement="camera").check()
    with pytest.raises(bj.ConfigError, match="friction"):
        tu.TuneConfig(friction="viscous").check()
    with pytest.raises(bj.ConfigError):
        tu.TuneConfig(tune_eps=True, eps_final=0.02).check()
    with pytest.raises(bj.ConfigError):
        tu.TuneConfig(eps_final=0.001).check()  # below the floor
    with pytest.raises(bj.ConfigError, match="gradient tolerance"):
        tu.TuneConfig(gradient_rtol=0.5).check()
    assert tu.TuneConfig(plant="rigid").gradient_tolerance() == 1e-7
    assert tu.TuneConfig(plant="rigid", gradient_rtol=1e-6).gradient_tolerance() == 1e-6


@pytest.mark.slow
def test_cli_tune_writes_outputs(tmp_path, capsys):
    out = tmp_path / "t"
    rc = cli_main(["tune", "--controller", "smc-bs", "--plant", "rigid", "--steps", "3",
                  "--scenarios", "T2@0.816", "--out", str(out), "--json", "--no-progress",
                  "--grad-mode", "forward", "--capacity-iters", "1", "--no-exact"])
    assert rc == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for k in ("gains", "baseline_gains", "objective", "baseline_objective", "rollouts", "poles"):
        assert k in last
    assert set(json.loads((out / "gains.json").read_text())) == {"k", "beta", "gamma", "eps"}
    for f in ("history.csv", "convergence.png", "report.md", "result.json"):
        assert (out / f).is_file()
    assert len(tu.read_history(out / "history.csv")) == 3
