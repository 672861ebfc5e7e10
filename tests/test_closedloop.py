"""The closed loop (``bj.rollout``): accuracy, convergence, gradients, batching, failure.

What is checked, and why each check can fail:

* ``ctc`` on the rigid plant with ``dm = 0``, started on the trajectory, is an exact
  feedback linearisation: the tracking error is pure integration error, so it must be at
  solver tolerance and shrink when the tolerance tightens (MODEL.md, "Checks").
* The criteria (IAE, ISV) are converged at the default tolerances: halving them changes
  them by < 0.1 % (the ``SolverConfig`` docstring promises this).
* Gradients of the criteria with respect to every gain of every controller, by reverse
  mode (``jax.jacrev``, ``RecursiveCheckpointAdjoint``) and forward mode (``jax.jacfwd``,
  ``differentiation="forward"``), equal central finite differences; under ``jax.vmap`` over a
  batch of gain sets they equal the unbatched ones, fixed-step and adaptive. (IAE
  integrates |e|: its gradient is exact for the discrete solve, but as a quadrature of
  sign(e) de/dgain it is only first-order accurate where e crosses zero, so comparisons
  across different step sequences hold IAE to ~1e-3 and the smooth ISV to 1e-8.)
* A diverging member of a batch changes nothing for the others; a failed rollout is
  flagged with a reason and a time and never produces NaN.
* The ``tanh`` / ``sat`` switching tends to the exact sign as ``eps -> 0`` (sampled mode).

Runtime is dominated by tracing and XLA compilation (each static solver configuration
and each derivative is a separate compile; a reverse-mode gradient of a rollout takes
~10 s of CPU); horizons are short and compiled functions are cached. The default run
checks single-rollout gradients of every controller and vmapped adaptive gradients of
one; the rest of the matrix (vmapped fixed-step gradients of every controller, adaptive
ones of the others, forward-mode adaptive ones, the ``sat`` law) is marked ``slow``
(``pytest -m slow``).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj

PARAMS = bj.paper_params()
ROLLOUT = eqx.filter_jit(bj.rollout)

# A short T1-like move (low, near the low singularity, where the coupling is strongest),
# finished inside the horizon so the hold phase is in the criteria too.
SHORT_T1 = bj.Quintic((-0.04, 0.025), (0.04, 0.025), move_time=0.4, horizon=0.5)

FIXED = bj.SolverConfig(solver="tsit5", dt=1e-3, max_steps=1000)
FIXED_FWD = bj.SolverConfig(solver="tsit5", dt=1e-3, max_steps=1000, differentiation="forward")
ADAPTIVE_TIGHT = bj.SolverConfig(rtol=1e-10, atol=1e-13, max_steps=20000)


def _elastic_zeta06(dm=0.0):
    """The elastic plant with the lower mode damped at 0.6 (stable for the pole placers)."""
    return bj.ElasticPlant(PARAMS.replace(b_t=bj.calibrate_damping(PARAMS, 0.6)), dm)


def _np(tree):
    return jax.tree.map(np.asarray, tree)


# --------------------------------------------------------------------------------------
# 1. ctc on the rigid nominal plant tracks to solver tolerance
# --------------------------------------------------------------------------------------


def test_ctc_on_trajectory_tracks_to_solver_tolerance():
    traj = bj.paper_trajectory("T1", horizon=1.0)
    plant = bj.RigidPlant(PARAMS, 0.0)
    ctrl = bj.make_controller("ctc", PARAMS)
    gains = ctrl.default_gains(10.0, traj.start)
    results = {}
    for tol in [(1e-7, 1e-10), (1e-10, 1e-13)]:
        cfg = bj.SolverConfig(rtol=tol[0], atol=tol[1])
        r = _np(ROLLOUT(plant, ctrl, gains, traj, solver=cfg, n_save=201))
        assert r.failure == 0
        assert r.t_end == pytest.approx(traj.horizon)
        # At dm = 0 the equilibrium start is exactly on the trajectory, at rest.
        np.testing.assert_allclose(r.state0[:2], np.asarray(traj.start), rtol=0, atol=1e-13)
        np.testing.assert_allclose(r.state0[2:], 0.0, atol=1e-13)
        assert np.all(np.isfinite(r.P)) and r.P.shape == (201, 2)
        # The reference really moves (otherwise zero error would be trivial).
        assert np.ptp(r.P_ref[:, 0]) == pytest.approx(0.08, rel=1e-9)
        max_err = float(np.max(np.abs(r.P - r.P_ref)))
        results[tol] = (max_err, float(np.sum(r.iae)))
    (e_loose, iae_loose), (e_tight, iae_tight) = results[(1e-7, 1e-10)], results[(1e-10, 1e-13)]
    # Default tolerance: errors far below a micrometre (the motion is 80 mm).
    assert e_loose < 1e-8, results
    assert iae_loose < 1e-6, results
    assert e_tight < 1e-11, results
    assert iae_tight < 1e-8, results
    # And they are integration error: they shrink with the tolerance.
    assert e_tight < 0.05 * e_loose, results
    assert iae_tight < 0.1 * iae_loose, results


def test_ctc_tracking_error_is_not_trivially_zero_with_payload():
    """The same run with an unmodelled payload has errors many orders larger (sanity)."""
    traj = bj.paper_trajectory("T1", horizon=1.0)
    ctrl = bj.make_controller("ctc", PARAMS)
    gains = ctrl.default_gains(10.0, traj.start)
    # (the same static arguments as the test above: no new compile)
    r0 = ROLLOUT(bj.RigidPlant(PARAMS, 0.0), ctrl, gains, traj, solver=bj.SolverConfig(), n_save=201)
    r3 = ROLLOUT(bj.RigidPlant(PARAMS, 0.3), ctrl, gains, traj, solver=bj.SolverConfig(), n_save=201)
    assert int(r0.failure) == 0 and int(r3.failure) == 0
    assert float(jnp.sum(r3.iae)) > 1e3 * float(jnp.sum(r0.iae))


# --------------------------------------------------------------------------------------
# 2. Criteria converge with the solver tolerance
# --------------------------------------------------------------------------------------

CONVERGENCE_CASES = {
    "ctc-elastic-zeta0.6-T2": ("ctc", _elastic_zeta06, "T2"),
    "smc-bs-elastic-zeta0.6-T2": ("smc-bs", _elastic_zeta06, "T2"),
    "pid-joint-rigid-dm0.3-T2": ("pid-joint", lambda: bj.RigidPlant(PARAMS, 0.3), "T2"),
}


# ctc in the slow run (13 s): the elastic plant is converged by default under smc-bs
@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.slow) if c.startswith("ctc-") else c
                                  for c in CONVERGENCE_CASES])
def test_criteria_converge_when_tolerances_halve(case):
    name, make_plant, tname = CONVERGENCE_CASES[case]
    traj = bj.paper_trajectory(tname)  # the full 2 s horizon
    plant = make_plant()
    ctrl = bj.make_controller(name, PARAMS)
    gains = ctrl.default_gains(10.0, traj.start)
    default = bj.SolverConfig()
    half = bj.SolverConfig(rtol=default.rtol / 2, atol=default.atol / 2)
    r1 = _np(ROLLOUT(plant, ctrl, gains, traj, solver=default))
    r2 = _np(ROLLOUT(plant, ctrl, gains, traj, solver=half))
    assert r1.failure == 0 and r2.failure == 0, (bj.failure_reason(r1.failure), bj.failure_reason(r2.failure))
    for key in ("iae", "isv"):
        a, b = getattr(r1, key), getattr(r2, key)
        assert np.all(np.isfinite(a)) and np.all(a > 0), (key, a)
        rel = np.abs(a - b) / np.abs(b)
        assert np.all(rel < 1e-3), (key, a, b, rel)


# --------------------------------------------------------------------------------------
# 3. Gradients: reverse and forward mode against finite differences, batched and not
# --------------------------------------------------------------------------------------


def _flat(gains):
    return jnp.concatenate([jnp.asarray(getattr(gains, k), dtype=float) for k in gains.KEYS])


def _unflat(template, v):
    return template.replace(**{k: v[2 * i: 2 * i + 2] for i, k in enumerate(template.KEYS)})


def _gain_batch(name, traj):
    """Three different, stable gain sets: the default and two distorted ones."""
    ctrl = bj.make_controller(name, PARAMS)
    g = ctrl.default_gains(10.0, traj.start)
    v0 = _flat(g)
    n = v0.shape[0]
    f1 = 1.0 + 0.15 * jnp.cos(jnp.arange(n))  # 0.85 .. 1.15, per gain and axis
    f2 = 1.0 + 0.2 * jnp.sin(1.0 + 2.0 * jnp.arange(n))
    return ctrl, g, jnp.stack([v0, v0 * f1, v0 * f2])


@functools.lru_cache(maxsize=None)
def _grad_problem(name, cfg_key):
    """Compiled jacobians of the criteria J = [sum IAE, sum ISV], single and vmapped.

    ``cfg_key`` is "fixed" (Tsit5, dt = 1 ms) or "adaptive" (rtol 1e-10). Each function is
    built lazily and cached, so a test compiles only what it uses. Every function returns
    ``(jacobian, (J, failure))``; ``value(v, kind)`` evaluates J (for finite differences)
    with an already compiled ``kind``, asserting the run is stable; compiling a separate
    primal would cost more than the few extra derivative evaluations.
    """
    plant = bj.RigidPlant(PARAMS, 0.3)  # an unmodelled payload: errors are not zero
    traj = SHORT_T1
    ctrl, g, V = _gain_batch(name, traj)
    if cfg_key == "fixed":
        rev_cfg, fwd_cfg = FIXED, FIXED_FWD
    else:
        rev_cfg = ADAPTIVE_TIGHT
        fwd_cfg = bj.SolverConfig(rtol=1e-10, atol=1e-13, max_steps=20000, differentiation="forward")

    def crit(v, cfg):
        r = bj.rollout(plant, ctrl, _unflat(g, v), traj, solver=cfg)
        return jnp.stack([jnp.sum(r.iae), jnp.sum(r.isv)]), r.failure

    def crit_rev(v):
        J, failure = crit(v, rev_cfg)
        return J, (J, failure)

    def crit_fwd(v):
        J, failure = crit(v, fwd_cfg)
        return J, (J, failure)

    builders = {
        "rev": lambda: jax.jit(jax.jacrev(crit_rev, has_aux=True)),
        "fwd": lambda: jax.jit(jax.jacfwd(crit_fwd, has_aux=True)),
        "vrev": lambda: jax.jit(jax.vmap(jax.jacrev(crit_rev, has_aux=True))),
        "vfwd": lambda: jax.jit(jax.vmap(jax.jacfwd(crit_fwd, has_aux=True))),
    }
    cache = {}

    def get(kind):
        if kind not in cache:
            cache[kind] = builders[kind]()
        return cache[kind]

    def jac(kind, v):
        D, (J, failure) = get(kind)(v)
        assert np.all(np.asarray(failure) == 0), failure
        assert np.all(np.isfinite(np.asarray(J))), J
        return np.asarray(D)

    def value(v, kind):
        _, (J, failure) = get(kind)(v)
        assert int(failure) == 0, bj.failure_reason(failure)
        return np.asarray(J)

    return jac, value, V


def _central_fd(f, v, rel_step):
    cols = []
    for i in range(v.shape[0]):
        h = rel_step * abs(float(v[i]))
        cols.append((np.asarray(f(v.at[i].add(h))) - np.asarray(f(v.at[i].add(-h)))) / (2 * h))
    return np.stack(cols, axis=1)  # [output, gain]


def _assert_grad_close(ad, ref, v, rtol, what, floor=1e-6):
    """Compare scaled sensitivities v_k dJ/dv_k per criterion (the gains have mixed units).

    Each entry must agree to ``rtol`` relative, with a floor of ``floor`` times the
    largest sensitivity of that criterion (for gains that hardly matter).
    """
    ad, ref, v = np.asarray(ad), np.asarray(ref), np.asarray(v)
    s_ad, s_ref = ad * v, ref * v
    tiny = floor * np.max(np.abs(s_ref), axis=1, keepdims=True)
    err = np.abs(s_ad - s_ref)
    ok = err <= rtol * np.abs(s_ref) + tiny
    assert np.all(np.isfinite(ad)), (what, ad)
    assert np.all(ok), (f"{what}: max rel err {np.max(err / (np.abs(s_ref) + tiny)):.3g}\n"
                        f"AD  {s_ad}\nref {s_ref}")


ALL_CONTROLLERS = list(bj.PAPER_CONTROLLERS)  # the new laws: tests/test_elastic_control.py


def _params_with_default(names_default, *extra):
    """pytest params over ALL_CONTROLLERS (x extra), ``slow`` outside names_default."""
    out = []
    for name in ALL_CONTROLLERS:
        for e in extra or (None,):
            vals = (name,) if e is None else (name, e)
            fast = name in names_default and (e is None or e in names_default[name])
            out.append(pytest.param(*vals, marks=() if fast else pytest.mark.slow))
    return out


# One model-based and one sliding-mode law by default (the default run stays under 10
# minutes on 2 cores); the PID laws and smc in the slow variants.
# smc-bs by default (the sliding-mode law, and the implicit derivative of its sag-offset
# equilibrium); ctc joins the rest in the slow run (the default run stays under 10 minutes)
@pytest.mark.parametrize("name", _params_with_default({"smc-bs": None}))
def test_gradients_match_finite_differences(name):
    """Single rollout, fixed step: jacrev and jacfwd of [IAE, ISV] vs central FD, every gain.

    The equilibrium start depends on the gains (integrator state, or the sag offset of the
    sliding modes), so this also checks the implicit derivative of the root solve.
    """
    jac, value, V = _grad_problem(name, "fixed")
    v = V[0]
    rev = jac("rev", v)
    fwd = jac("fwd", v)
    J = value(v, "fwd")
    assert np.all(J > 0)
    fd = _central_fd(lambda w: value(w, "fwd"), v, 1e-5)
    _assert_grad_close(rev, fd, v, 1e-4, f"{name} jacrev vs FD")
    _assert_grad_close(fwd, fd, v, 1e-4, f"{name} jacfwd vs FD")
    # The two modes differentiate the same discrete solve: they agree to rounding.
    _assert_grad_close(rev, fwd, v, 1e-9, f"{name} jacrev vs jacfwd")


# vmapped fixed-step gradients: all marked slow, as are the vmapped adaptive ones below
# (44 s for one law); the default run checks a vmapped adaptive reverse gradient, the
# tuner's, against finite differences (tests/test_tuning.py). Run with -m slow.
@pytest.mark.parametrize("name", _params_with_default({}))
def test_vmapped_gradients_equal_unbatched_and_fd(name):
    """jax.vmap over 3 gain sets: each member's gradient is its unbatched gradient and FD."""
    jac, value, V = _grad_problem(name, "fixed")
    vrev = jac("vrev", V)
    vfwd = jac("vfwd", V)
    assert vrev.shape == (3, 2, V.shape[1])
    for b in range(3):
        v = V[b]
        rev = jac("rev", v)
        _assert_grad_close(vrev[b], rev, v, 1e-10, f"{name}[{b}] vmapped jacrev vs unbatched")
        _assert_grad_close(vfwd[b], rev, v, 1e-9, f"{name}[{b}] vmapped jacfwd vs unbatched jacrev")
        fd = _central_fd(lambda w: value(w, "fwd"), v, 1e-5)
        _assert_grad_close(vrev[b], fd, v, 1e-4, f"{name}[{b}] vmapped jacrev vs FD")
    # The three gain sets really differ in their gradients (the batch is not degenerate).
    assert np.max(np.abs(vrev[1] - vrev[0])) > 1e-3 * np.max(np.abs(vrev[0]))


@pytest.mark.parametrize("name,mode", _params_with_default({}, "rev", "fwd"))
def test_vmapped_adaptive_gradients_equal_unbatched(name, mode):
    """Adaptive steps (rtol 1e-10): vmapped gradients equal the unbatched ones.

    Under vmap every member keeps its own step-size sequence; a batched adjoint that mixed
    them, or dropped the cotangents of members that finished early, would show here.

    The smooth criterion (ISV, the integral of F^2) must agree to 1e-8. The IAE gradient
    is the quadrature of sign(e) de/dgain, discontinuous at every zero crossing of e, so it
    is only first-order accurate in the local step: vmap's different rounding (~1e-16)
    tips an occasional accept/reject decision, the step sequences then differ, and the IAE
    gradients move by up to ~1e-3 of the largest sensitivity (the primal IAE by ~1e-8).
    That is accuracy, not batching (the ISV shows it), so IAE is held to 2e-3 only.
    Both are also checked against central finite differences of the adaptive criteria.
    (The FD step must stay small: IAE is not smooth everywhere in the gains. For
    pid-joint the y error of the hold phase is nearly one gain-dependent constant that
    passes through zero at gp_x about 5e-4 above the default, so IAE_y has a V-shaped
    minimum there and a 1e-3 step gives half the derivative.)
    """
    jac, value, V = _grad_problem(name, "adaptive")
    batched = jac("v" + mode, V)
    for b in range(3):
        v = V[b]
        single = jac(mode, v)
        _assert_grad_close(batched[b][1:], single[1:], v, 1e-8,
                           f"{name}[{b}] adaptive vmapped {mode} vs unbatched, ISV")
        _assert_grad_close(batched[b][:1], single[:1], v, 2e-3,
                           f"{name}[{b}] adaptive vmapped {mode} vs unbatched, IAE", floor=2e-3)
    fd = _central_fd(lambda w: value(w, mode), V[0], 1e-5)
    _assert_grad_close(batched[0][1:], fd[1:], V[0], 1e-4, f"{name} adaptive {mode} vs FD, ISV",
                       floor=1e-5)
    _assert_grad_close(batched[0][:1], fd[:1], V[0], 2e-3, f"{name} adaptive {mode} vs FD, IAE",
                       floor=2e-3)


# --------------------------------------------------------------------------------------
# 3b. The two state layouts of the adaptive path agree
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("case", [pytest.param("pid-joint-elastic-sampled-series", marks=pytest.mark.slow),
                                  "ctc-rigid-failing"])
def test_row_layout_equals_array_layout(case):
    """Under vmap the state is carried as rows (``vmapped_rollout`` from 640 members on),
    one ``rollout`` as arrays: the same solve, the error norm summed in another order. Criteria, failure bits and times and
    the saved series agree to far below the solver's tolerance, for a controller with a
    state (PID's integrators) under sampled control with series, and for a failing member
    (its crossing located) next to stable ones."""
    if case.startswith("pid"):
        plant, name, dm = _elastic_zeta06(0.2), "pid-joint", 0.2
        kw = dict(sample_rate=500.0, n_save=26)
        omegas = (8.0, 10.0)
    else:
        plant, name, dm = bj.RigidPlant(PARAMS, 0.3), "ctc", 0.3
        kw = dict(start="rest")
        omegas = (10.0, 30.0)  # from rest with the payload: 10 rad/s falls, 30 holds
    ctrl = bj.make_controller(name, PARAMS)
    traj = SHORT_T1
    gains = bj.stack([ctrl.default_gains(w, traj.start) for w in omegas])
    n = len(omegas)
    plants, trajs = bj.stack([plant] * n), bj.stack([traj] * n)
    # (vmapped_rollout carries rows from 640 members on; two are enough to check them)
    rows_ = _np(eqx.filter_jit(jax.vmap(lambda pl, g, tr: bj.rollout(pl, ctrl, g, tr, layout="rows", **kw)))(
        plants, gains, trajs))
    for i in range(n):
        g = jax.tree.map(lambda x: x[i], gains)
        one = _np(ROLLOUT(plant, ctrl, g, traj, **kw))
        assert rows_.failure[i] == one.failure
        np.testing.assert_allclose(rows_.t_end[i], one.t_end, rtol=0, atol=1e-9)
        for k in ("iae", "isv"):
            np.testing.assert_allclose(getattr(rows_, k)[i], getattr(one, k), rtol=1e-7, atol=1e-14)
        if "n_save" in kw:
            fin = np.isfinite(one.P)
            np.testing.assert_allclose(rows_.P[i][fin], one.P[fin], rtol=0, atol=1e-10)
            np.testing.assert_allclose(rows_.force[i][fin], one.force[fin], rtol=1e-7, atol=1e-9)
    if case.startswith("ctc"):
        assert rows_.failure[0] != 0 and rows_.failure[1] == 0  # a real mix


# --------------------------------------------------------------------------------------
# 4. A diverging batch member does not touch the others
# --------------------------------------------------------------------------------------


def test_diverging_batch_member_leaves_the_others_untouched():
    """ctc from rest with a 0.3 kg payload: omega = 10 rad/s falls, 20 and 30 hold it.

    Batched with the falling member or with a stable one in its place, the others are
    bit-identical (the failure does not leak), with adaptive and with fixed steps. Against
    the same run alone they agree to 1e-12 with fixed steps. (With adaptive steps vmap's
    different rounding, ~1e-16, can tip a step-size decision: about 1e-9 relative at the
    default rtol 1e-7, so that comparison is made with fixed steps.)
    """
    traj = bj.paper_trajectory("T1", horizon=0.5)
    plant = bj.RigidPlant(PARAMS, 0.3)
    ctrl = bj.make_controller("ctc", PARAMS)
    g = ctrl.default_gains(10.0, traj.start)
    keys = ("iae", "isv", "t_end", "final_state", "P", "force")

    for cfg in (bj.SolverConfig(), FIXED):
        def run(w, cfg=cfg):
            gains = g.replace(kp=g.kp * w**2, kd=g.kd * w, ki=g.ki * w**3)
            return bj.rollout(plant, ctrl, gains, traj, start="rest", solver=cfg, n_save=51)

        batched = eqx.filter_jit(jax.vmap(run))
        with_fail = _np(batched(jnp.array([2.0, 1.0, 3.0])))
        without = _np(batched(jnp.array([2.0, 2.5, 3.0])))
        if cfg is FIXED:
            single = eqx.filter_jit(run)
            alone = [_np(single(jnp.asarray(w))) for w in (2.0, 1.0, 3.0)]
        else:
            alone = None

        assert with_fail.failure[1] != 0
        assert "low_singularity" in bj.failure_reason(with_fail.failure[1])
        assert with_fail.t_end[1] < 0.5 * traj.horizon
        assert np.all(without.failure == 0)
        for b in (0, 2):
            assert with_fail.failure[b] == 0
            assert with_fail.t_end[b] == pytest.approx(traj.horizon)
            for key in keys:
                got = getattr(with_fail, key)[b]
                assert np.all(np.isfinite(got)), (b, key)
                np.testing.assert_array_equal(got, getattr(without, key)[b], err_msg=f"member {b} {key}")
                if alone is not None:
                    np.testing.assert_allclose(got, getattr(alone[b], key), rtol=1e-12, atol=0,
                                               err_msg=f"member {b} {key} vs alone")
        # The failing member: finite criteria up to the failure, the same time batched and
        # alone, samples after it marked inf, nowhere NaN.
        if alone is not None:
            assert alone[1].failure == with_fail.failure[1]
            np.testing.assert_allclose(with_fail.t_end[1], alone[1].t_end, rtol=1e-12)
            np.testing.assert_allclose(with_fail.iae[1], alone[1].iae, rtol=1e-12)
        for key in keys + ("P_ref", "ts"):
            assert not np.any(np.isnan(getattr(with_fail, key))), key
        assert np.all(np.isfinite(with_fail.iae[1])) and np.all(np.isfinite(with_fail.isv[1]))
        after = ~np.isfinite(with_fail.ts[1])
        assert after.any() and np.all(np.isinf(with_fail.P[1][after]))
        assert np.all(np.isfinite(with_fail.P[1][~after]))


# --------------------------------------------------------------------------------------
# 5. tanh / sat switching -> exact sign as eps -> 0 (sampled control)
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("sign", ["tanh", pytest.param("sat", marks=pytest.mark.slow)])
def test_boundary_layer_tends_to_exact_sign_in_sampled_mode(sign):
    """smc-bs at 500 Hz, rigid plant with a 0.3 kg payload, cold start.

    At 500 Hz the exact-sign loop chatters (S moves by about gamma h = 0.08 m/s per
    sample), so for eps much below that the IAE of the boundary-layer law is *not* a
    smooth function of eps (for eps = 1e-2, 1e-3, 1e-4, 1e-5 the relative IAE difference
    is about 0.58, 0.19, 0.28, 0.44): the two runs coincide until the first sample at
    which |S| < ~20 eps (where tanh(S/eps) differs from sign(S) in double precision) and
    then part ways. What is monotone, and is checked: the first sample at which the
    forces disagree never comes earlier as eps decreases, the IAE difference vanishes
    once eps is below the smallest sampled |S|, and it is small one decade before.
    """
    traj = bj.paper_trajectory("T1", horizon=0.5)
    plant = bj.RigidPlant(PARAMS, 0.3)
    eps_list = jnp.array([1e-2, 1e-3, 1e-4, 1e-6, 1e-8])
    exact = bj.make_controller("smc-bs", PARAMS, sign="exact")
    g = exact.default_gains(10.0, traj.start)
    ex = _np(ROLLOUT(plant, exact, g, traj, start="rest", sample_rate=500.0, n_save=1))
    assert ex.failure == 0 and ex.force.shape == (250, 2)
    assert np.all(np.isfinite(ex.force))

    ctrl = bj.make_controller("smc-bs", PARAMS, sign=sign)

    def one(eps):
        return bj.rollout(plant, ctrl, g.replace(eps=jnp.full(2, eps)), traj, start="rest",
                          sample_rate=500.0, n_save=1)

    r = _np(eqx.filter_jit(jax.vmap(one))(eps_list))
    assert np.all(r.failure == 0), r.failure
    d_iae = np.sum(np.abs(r.iae - ex.iae), axis=1) / np.sum(ex.iae)
    d_isv = np.sum(np.abs(r.isv - ex.isv), axis=1) / np.sum(ex.isv)
    differs = np.any(np.abs(r.force - ex.force[None]) > 1e-9, axis=2)  # [eps, sample]
    first = np.where(differs.any(axis=1), differs.argmax(axis=1), differs.shape[1])
    assert np.all(np.diff(first) >= 0), first
    assert first[0] < 10, first  # eps = 1e-2: the boundary layer acts at once
    assert first[-1] == differs.shape[1], first  # eps = 1e-8: never differs
    assert d_iae[-1] < 1e-12 and d_isv[-1] < 1e-12, (d_iae, d_isv)
    assert d_iae[-2] < 1e-2 and d_isv[-2] < 1e-2, (d_iae, d_isv)
    assert d_iae[-2] < d_iae[0], d_iae


# --------------------------------------------------------------------------------------
# 6. Failures are flagged, timed and never NaN
# --------------------------------------------------------------------------------------


def _check_failed(r, horizon, expect):
    r = _np(r)
    assert r.failure != 0
    reason = bj.failure_reason(r.failure)
    assert reason and expect in reason.split("+"), reason
    for part in reason.split("+"):
        assert bj.FAILURE_TEXT[part]
    assert 0.0 <= r.t_end < horizon
    for key in ("iae", "isv", "t_end", "final_state"):
        assert not np.any(np.isnan(getattr(r, key))), (key, getattr(r, key))
    assert np.all(np.isfinite(r.state0))
    return r


def test_failure_reason_decoding():
    assert bj.failure_reason(0) == ""
    for bit, name in bj.FAILURE_REASONS.items():
        assert bj.failure_reason(bit) == name
        assert name in bj.FAILURE_TEXT
    both = sum(bj.FAILURE_REASONS)  # every bit at once
    assert bj.failure_reason(both).split("+") == list(bj.FAILURE_REASONS.values())


def test_ctc_with_paper_payload_from_rest_fails_cleanly():
    """MODEL.md: ctc (omega = 10) falls into the low singularity from a cold start."""
    traj = bj.paper_trajectory("T1", horizon=1.0)
    ctrl = bj.make_controller("ctc", PARAMS)
    gains = ctrl.default_gains(10.0, traj.start)
    plant = bj.RigidPlant(PARAMS, 0.816)
    r = _check_failed(ROLLOUT(plant, ctrl, gains, traj, start="rest", n_save=21), 1.0, "low_singularity")
    assert np.all(np.isfinite(r.iae)) and np.all(r.iae > 0)
    assert r.final_state[1] <= PARAMS.y_min + 1e-3  # it stopped at the margin, not far past
    assert not np.any(np.isnan(r.P)) and np.isinf(r.P[-1]).all()
    # Sampled control fails the same way, at a similar time.
    rs = _check_failed(ROLLOUT(plant, ctrl, gains, traj, start="rest", sample_rate=200.0), 1.0,
                       "low_singularity")
    assert abs(rs.t_end - r.t_end) < 0.05


def test_no_equilibrium_start_is_flagged_not_nan():
    """smc-bs with gamma = 0.2 cannot hold the 0.816 kg payload anywhere in the workspace."""
    traj = bj.paper_trajectory("T1", horizon=1.0)
    ctrl = bj.make_controller("smc-bs", PARAMS)
    gains = ctrl.default_gains(10.0, traj.start).replace(gamma=jnp.full(2, 0.2))
    r = _check_failed(ROLLOUT(bj.RigidPlant(PARAMS, 0.816), ctrl, gains, traj), 1.0, "no_equilibrium")
    assert not np.any(np.isnan(r.iae))


# --------------------------------------------------------------------------------------
# Found while writing the above (see the report): these check library behaviour directly.
# --------------------------------------------------------------------------------------


def test_equilibrium_start_with_a_steep_boundary_layer():
    """A rest state exists for smc-bs with eps = 1e-3 (the tanh is steep but monotone).

    With a 0.3 kg payload (demand ~8.6 m/s^2 < gamma = 40) smc-bs sits just below P0.
    The Newton residual is ~1e-13 m/s^2 there; the solve must not be reported as failed.
    """
    traj = bj.paper_trajectory("T1", horizon=0.5)
    plant = bj.RigidPlant(PARAMS, 0.3)
    ctrl = bj.make_controller("smc-bs", PARAMS)
    g = ctrl.default_gains(10.0, traj.start)
    for eps in (1e-2, 1e-3, 1e-4):
        x, c, flag = eqx.filter_jit(bj.equilibrium_state)(plant, ctrl, g.replace(eps=jnp.full(2, eps)),
                                                          traj.start)
        assert int(flag) == 0, (eps, x)
        dy = float(x[1] - traj.start[1])
        assert -1e-3 < dy < 0.0, (eps, dy)


def test_the_start_solve_stops_once_converged_for_every_member():
    """Newton's stopping test does not wait on rounding: at the T2/T3 start (0.04, 0.06) m
    the accelerations' rounding at the root is about optimistix's atol of 1e-13 m/s^2,
    and in plain units some of these members ran all 100 iterations (and every vmapped
    batch they were in with them: the start states cost a third of a 2 ms pass). Each
    must stop within a few iterations of quadratic convergence at a root whose residual
    is rounding."""
    from biglide_jax.sim._closedloop import rest_problem, rest_root

    ctrl = bj.make_controller("smc-bs", PARAMS)
    P0 = jnp.array([0.04, 0.06])
    gains = ctrl.default_gains(10.0, P0)
    p = PARAMS.replace(zeta_t=0.6, b_t=bj.calibrate_damping(PARAMS, 0.6))

    def solve(dm, m_a):
        residual, z0 = rest_problem(bj.ElasticPlant(p.replace(m_a=m_a), dm), ctrl, gains, P0)
        sol = rest_root(residual, z0, 100)
        return sol.stats["num_steps"], jnp.max(jnp.abs(residual(sol.value)))

    dm, m_a = (a.ravel() for a in jnp.meshgrid(jnp.linspace(0.0, 0.8, 16), jnp.linspace(0.3, 0.5, 16)))
    steps, residual = jax.jit(jax.vmap(solve))(dm, m_a)
    assert int(jnp.max(steps)) <= 10, np.bincount(np.asarray(steps))
    assert float(jnp.max(residual)) < 1e-11


@pytest.mark.slow  # 10 s; rk4 is checked against diffrax's rk4 by default (test_fixedstep.py) and for accuracy by the benchmark
def test_rk4_fixed_step_matches_tsit5():
    """``SolverConfig(solver="rk4", dt=...)`` is documented; it must run and be accurate."""
    traj = SHORT_T1
    plant = bj.RigidPlant(PARAMS, 0.3)
    ctrl = bj.make_controller("ctc", PARAMS)
    gains = ctrl.default_gains(10.0, traj.start)
    r4 = _np(ROLLOUT(plant, ctrl, gains, traj, solver=bj.SolverConfig(solver="rk4", dt=1e-3)))
    r5 = _np(ROLLOUT(plant, ctrl, gains, traj, solver=FIXED))
    assert r4.failure == 0 and r5.failure == 0
    # ISV is smooth: both fourth/fifth-order solutions agree closely. IAE integrates |e|,
    # whose kinks at zero crossings make any RK quadrature low order there.
    np.testing.assert_allclose(r4.isv, r5.isv, rtol=1e-7)
    np.testing.assert_allclose(r4.iae, r5.iae, rtol=1e-5)
