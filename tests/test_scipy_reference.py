"""The closed loop on the rigid plant against an independent SciPy integration.

The reference side is the NumPy model of ``benchmarks/reference_model.py``, written from
``shared/spec/MODEL.md`` without the library, integrated with
``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-10, atol 1e-12); nothing of
``biglide_jax`` is used there except the parameter values:

* the rigid dynamics ``Gamma = M(P) ddP + N(P, dP)`` (plant: ``m + dm``; controllers: the
  nominal ``m``), the closed-form ``M`` and ``N`` of MODEL.md;
* the quintic reference ``P0 + (P1 - P0) s(t / move_time)`` held after ``move_time``;
* ``ctc`` with its integrator as an ODE state, ``smc-bs`` with ``tanh(S / eps)``;
* the criteria IAE (of ``P_d - P``, the true pose) and ISV as four extra ODE states;
* the failure event ``y <= y_min`` / ``y >= a - y_margin`` / ``|q| > stroke``.

The initial states are computed on the reference side too: ``rest`` is the start pose at
rest with the controller state zero; ``equilibrium`` is the closed loop at rest with the
reference frozen at ``P0`` (for ``ctc`` the integrator that supplies the acceleration the
nominal model lacks to hold the payload, ``ki I = M_nom^-1 (N_plant - N_nom)`` at
``e = 0``, in closed form and checked against the model's ``fsolve``; for ``smc-bs``,
without integral action, the rest offset solved by ``fsolve``).

The field itself, over every plant, controller and sign option, is compared with the
library's at random states in ``tests/test_reference_field.py``.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj
import reference_model as rm

PARAMS = bj.paper_params()
P = PARAMS.as_dict()
NOMINAL = rm.nominal_masses(P)
OMEGA = 10.0
RTOL_CRITERIA = 0.01  # the brief: every criterion within 1 %
IAE_NOISE = 1e-7  # m s: below this on both sides an IAE is solver noise (see _compare)

ROLLOUT = eqx.filter_jit(bj.rollout)

TRAJECTORIES = {
    # name: (P0, P1, move_time, horizon)
    "T1": ((-0.04, 0.025), (0.04, 0.025), 1.0, 2.0),
    "move": ((-0.02, 0.045), (0.03, 0.055), 0.8, 1.5),
}


def reference_initial(law, gains, traj, dm, start):
    """(P, dP, controller state) of the start, computed from the reference model alone."""
    P0 = np.asarray(traj[0], dtype=float)
    plant, ctrl = rm.RigidPlant(P, dm), rm.Controller(law, P)
    if start == "rest":
        return P0, np.zeros(2), np.zeros(ctrl.n_state)
    if law == "ctc":
        # e = 0 at rest: the integrator supplies the acceleration the nominal model lacks,
        # M_nom^-1 (N_plant - N_nom) = solve_model(nominal, gamma = N_plant).
        zero = np.zeros(2)
        _, n_plant = rm.model_terms(P, P0[1], 0.0, P["m"] + dm, P["m1"], P["m2"])
        integ = rm.solve_model(P, NOMINAL, P0, zero, n_plant) / np.asarray(gains["ki"])
        x_eq, c_eq = rm.equilibrium(plant, ctrl, gains, P0, tol=1e-11)
        np.testing.assert_allclose(c_eq, integ, rtol=1e-9, atol=1e-14)
        np.testing.assert_allclose(x_eq, np.concatenate([P0, zero]), rtol=0, atol=1e-13)
        return P0, zero, integ
    x_eq, c_eq = rm.equilibrium(plant, ctrl, gains, P0, tol=1e-11)
    return x_eq[:2], x_eq[2:], c_eq


def reference_rollout(law, gains, traj, dm, start, t_stop=None):
    """The reference run; ``t_stop`` given: integrate to it without the failure events."""
    P0, P1, tm, T = traj
    P0r, dP0r, c0 = reference_initial(law, gains, traj, dm, start)
    r = rm.rollout(rm.RigidPlant(P, dm), rm.Controller(law, P), gains, rm.Quintic(P0, P1, tm),
                   T if t_stop is None else t_stop, x0=np.concatenate([P0r, dP0r]), c0=c0,
                   method="DOP853", rtol=1e-10, atol=1e-12, events=t_stop is None)
    return dict(iae=r["iae"], isv=r["isv"], failed=r["failed"], t_end=r["t_end"],
                state0=np.concatenate([P0r, dP0r]), c0=c0, final=r["final"])


# --------------------------------------------------------------------------------------
# Self-checks of the reference (so that it cannot agree with the library by accident)
# --------------------------------------------------------------------------------------


def test_reference_quintic_matches_finite_differences():
    P0, P1, tm, _ = TRAJECTORIES["move"]
    quintic = rm.Quintic(P0, P1, tm)
    h = 1e-5
    for t in (0.1, 0.37, 0.6, 0.79):
        Pm, dPm, ddPm = quintic(t)
        Pp, Pn = quintic(t + h), quintic(t - h)
        np.testing.assert_allclose((Pp[0] - Pn[0]) / (2 * h), dPm, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose((Pp[1] - Pn[1]) / (2 * h), ddPm, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(quintic(0.0)[0], P0, rtol=1e-15)
    np.testing.assert_allclose(quintic(tm)[0], P1, rtol=1e-15)
    held = quintic(tm + 0.3)
    np.testing.assert_allclose(held[0], P1, rtol=1e-15)
    np.testing.assert_array_equal(np.stack(held[1:]), np.zeros((2, 2)))
    # batched times give the same numbers as scalar ones
    ts = np.array([0.1, 0.37, tm + 0.3])
    for k, v in enumerate(quintic(ts)):
        np.testing.assert_array_equal(v, np.stack([quintic(t)[k] for t in ts], -1))
    hold = rm.Hold((0.01, 0.035))(ts)
    np.testing.assert_array_equal(hold[0], np.broadcast_to([[0.01], [0.035]], (2, 3)))
    np.testing.assert_array_equal(np.stack(hold[1:]), np.zeros((2, 2, 3)))


def test_reference_model_static_load_and_massless_limit():
    """The NumPy M, N: static load is (m + lam) g at the platform; M acc, N balance."""
    y = 0.031
    _, (n1, n2) = rm.model_terms(P, y, 0.0, *NOMINAL)
    C = math.sqrt(P["a"] ** 2 - y**2)
    # Gamma = J^-T F with F = (0, W): (W C / (2y), -W C / (2y)).
    W = (P["m"] + (P["ms1"] + P["ms2"]) / P["a"]) * P["g"]
    assert n1 == pytest.approx(W * C / (2 * y), rel=1e-14)
    assert n2 == pytest.approx(-W * C / (2 * y), rel=1e-14)
    Py, dPy, acc = np.array([0.01, y]), np.array([0.2, 0.2]), np.array([0.3, -1.7])
    gam = rm.apply_model(P, NOMINAL, Py, dPy, acc)
    np.testing.assert_allclose(rm.solve_model(P, NOMINAL, Py, dPy, gam), acc, rtol=1e-12)
    # J^-T is the inverse transpose of J: J^T (J^-T F) = F.
    F = np.array([0.7, -1.3])
    gamma = rm.joint_force(P["a"], Py, F)
    r = y / C
    np.testing.assert_allclose([gamma[0] + gamma[1], r * (gamma[0] - gamma[1])], F, rtol=1e-14)


def test_reference_elastic_rest_state_and_friction():
    """The elastic plant at its rest state, driven by the springs' load, stays at rest;
    the exact friction holds a cart in its stick band and slides with sign(v) outside."""
    p6 = PARAMS.replace(zeta_t=0.6, b_t=bj.calibrate_damping(PARAMS, 0.6)).as_dict()
    for friction in rm.FRICTIONS:
        plant = rm.ElasticPlant(p6, 0.1, friction=friction)
        x = plant.rest_state((0.01, 0.03))
        hold = plant.joint_force(x)
        np.testing.assert_allclose(plant.field(x, hold), np.zeros(8), atol=1e-12)
    v = np.array([0.0, 0.5 * rm.V_STICK, 2.0 * rm.V_STICK, -1.0])
    applied = np.array([0.3 * p6["Gfs"], -0.2 * p6["Gfs"], 5.0, 5.0])
    got = rm.friction_force(p6, "exact", v, applied)
    assert got[0] == applied[0]
    assert got[1] == pytest.approx(applied[1] + p6["m_a"] * v[1] / rm.TAU_STICK, rel=1e-14)
    assert got[2] == pytest.approx(rm.stribeck(p6, v[2]), rel=1e-14)
    assert got[3] == pytest.approx(-(p6["Gfc"] + (p6["Gfs"] - p6["Gfc"]) * math.exp(-(1.0 / p6["vs"]) ** 2)))
    assert rm.friction_force(p6, "smooth", np.zeros(1), np.ones(1))[0] == 0.0
    assert rm.stribeck(p6, 0.0) == pytest.approx(p6["Gfs"], rel=1e-15)


def test_reference_agrees_with_library_model_pointwise():
    """The hand-written M, N equal the library's at a few poses (cheap, catches typos early)."""
    for y, dy, dm in ((0.02, 0.3, 0.0), (0.05, -0.7, 0.3), (0.065, 0.1, 0.816)):
        mats, ns = rm.model_terms(P, y, dy, P["m"] + dm, P["m1"], P["m2"])
        Pj, dPj = jnp.array([0.01, y]), jnp.array([0.2, dy])
        np.testing.assert_allclose(np.asarray(bj.mass_matrix(PARAMS, Pj, dm)).ravel(), mats,
                                   rtol=1e-12)
        np.testing.assert_allclose(np.asarray(bj.nonlinear_forces(PARAMS, Pj, dPj, dm)), ns,
                                   rtol=1e-12)


# --------------------------------------------------------------------------------------
# Library against the reference
# --------------------------------------------------------------------------------------


def _gains(law):
    ctrl = bj.make_controller(law, PARAMS)
    gains = ctrl.default_gains(OMEGA, jnp.asarray(TRAJECTORIES["T1"][0]))
    as_np = {k: np.asarray(getattr(gains, k), dtype=float) for k in gains.KEYS}
    return ctrl, gains, as_np


def _compare(name, lib, ref, rtol):
    """Relative comparison; an IAE where both sides are below IAE_NOISE is not compared.

    Such an IAE is the error of a loop that is exact in theory: on the rigid plant with
    dm = 0 the nominal model is the plant, ctc and smc-bs start on the reference, and the
    error stays identically zero (and IAE_y of T1, whose reference y is constant, too).
    What both integrators report there (1e-18 .. 6e-8 m s) is their own truncation
    error at their tolerances, not a property of the loop, and has no relative accuracy.
    """
    lib, ref = np.asarray(lib, dtype=float), np.asarray(ref, dtype=float)
    for i in range(lib.size):
        if name == "iae" and abs(lib[i]) < IAE_NOISE and abs(ref[i]) < IAE_NOISE:
            continue
        assert lib[i] == pytest.approx(ref[i], rel=rtol), (
            f"{name}[{i}]: library {lib[i]:.10g}, SciPy reference {ref[i]:.10g}")


# T1 by default; the short move (the same code on another quintic) in the slow run, where
# tests/test_reference_loops.py checks every law on both plants against the reference model
CASES = [
    pytest.param(law, traj, dm, start, id=f"{law}-{traj}-dm{dm}-{start}",
                 marks=pytest.mark.slow if traj == "move" else ())
    for law in ("ctc", "smc-bs")
    for traj in ("T1", "move")
    for dm in (0.0, 0.3)
    for start in ("equilibrium", "rest")
]


@pytest.mark.parametrize("law,traj_name,dm,start", CASES)
def test_rigid_rollout_matches_scipy(law, traj_name, dm, start):
    traj = TRAJECTORIES[traj_name]
    ctrl, gains, gains_np = _gains(law)
    ref = reference_rollout(law, gains_np, traj, dm, start)
    P0, P1, tm, T = traj
    lib = ROLLOUT(bj.RigidPlant(PARAMS, dm), ctrl, gains, bj.Quintic(P0, P1, tm, T), start=start)

    # The start itself (the equilibrium root solve against fsolve / the closed form).
    np.testing.assert_allclose(np.asarray(lib.state0), ref["state0"], rtol=0, atol=1e-10)
    if law == "ctc" and start == "equilibrium":
        _, c0, flag = bj.equilibrium_state(bj.RigidPlant(PARAMS, dm), ctrl, gains, jnp.asarray(P0))
        assert int(flag) == 0
        np.testing.assert_allclose(np.asarray(c0), ref["c0"], rtol=1e-8, atol=1e-13)

    failure = int(lib.failure)
    assert (failure != 0) == ref["failed"], (failure, ref["t_end"])
    if ref["failed"]:
        # Only the cold start of ctc on T1 with the payload falls (into the low
        # singularity, at t = 0.128 s). Both sides locate the crossing (the reference by
        # solve_ivp's event, the library by bisection of its interpolant): the failure
        # times agree to 1e-5 s, and the criteria, which grow fast there, are compared
        # over the library's own interval [0, t_end] (the reference integrated to that
        # time, on the limit too).
        assert bj.failure_reason(failure) == "low_singularity"
        t_lib = float(lib.t_end)
        assert abs(t_lib - ref["t_end"]) < 1e-5
        ref = reference_rollout(law, gains_np, traj, dm, start, t_stop=t_lib)
        assert abs(ref["final"][1] - P["y_min"]) < 1e-8
        np.testing.assert_allclose(np.asarray(lib.final_state), ref["final"], rtol=1e-3,
                                   atol=1e-7)
    else:
        assert float(lib.t_end) == pytest.approx(T, abs=1e-12)
        np.testing.assert_allclose(np.asarray(lib.final_state), ref["final"], rtol=1e-4,
                                   atol=1e-7)
    _compare("iae", lib.iae, ref["iae"], RTOL_CRITERIA)
    _compare("isv", lib.isv, ref["isv"], RTOL_CRITERIA)


def test_dm0_tracking_error_is_at_solver_noise():
    """What the IAE skip above relies on: with dm = 0 the reference's own error is tiny."""
    _, _, gains_np = _gains("ctc")
    ref = reference_rollout("ctc", gains_np, TRAJECTORIES["move"], 0.0, "rest")
    assert np.all(ref["iae"] < IAE_NOISE)
