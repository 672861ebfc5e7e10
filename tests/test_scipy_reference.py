"""The closed loop on the rigid plant against an independent SciPy integration.

Everything on the reference side is written here again from ``shared/spec/MODEL.md`` in
plain Python/NumPy and integrated with ``scipy.integrate.solve_ivp`` (DOP853, rtol 1e-10,
atol 1e-12); nothing of ``biglide_jax`` is used there except the parameter values:

* the rigid dynamics ``Gamma = M(P) ddP + N(P, dP)`` (plant: ``m + dm``; controllers: the
  nominal ``m``), the closed-form ``M`` and ``N`` of MODEL.md;
* the quintic reference ``P0 + (P1 - P0) s(t / move_time)`` held after ``move_time``;
* ``ctc`` with its integrator as an ODE state, ``smc-bs`` with ``tanh(S / eps)``;
* the criteria IAE (of ``P_d - P``, the true pose) and ISV as four extra ODE states;
* the failure event ``y <= y_min`` / ``y >= a - y_margin`` / ``|q| > stroke``.

The initial states are computed here too: ``rest`` is the start pose at rest with the
controller state zero; ``equilibrium`` is the closed loop at rest with the reference
frozen at ``P0`` (for ``ctc`` the integrator that supplies the acceleration the nominal
model lacks to hold the payload, ``ki I = M_nom^-1 (N_plant - N_nom)`` at ``e = 0``; for
``smc-bs``, without integral action, the rest offset solved by ``scipy.optimize.fsolve``).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj

scipy_integrate = pytest.importorskip("scipy.integrate")
scipy_optimize = pytest.importorskip("scipy.optimize")

PARAMS = bj.paper_params()
P = {name: float(getattr(PARAMS, name)) for name in bj.PARAM_NAMES}
OMEGA = 10.0
RTOL_CRITERIA = 0.01  # the brief: every criterion within 1 %
IAE_NOISE = 1e-7  # m s: below this on both sides an IAE is solver noise (see _compare)

ROLLOUT = eqx.filter_jit(bj.rollout)

TRAJECTORIES = {
    # name: (P0, P1, move_time, horizon)
    "T1": ((-0.04, 0.025), (0.04, 0.025), 1.0, 2.0),
    "move": ((-0.02, 0.045), (0.03, 0.055), 0.8, 1.5),
}


# --------------------------------------------------------------------------------------
# The reference model (MODEL.md, written out in plain Python floats)
# --------------------------------------------------------------------------------------


def model_terms(y, dy, m):
    """(M as m11, m12, m21, m22; N as n1, n2) of MODEL.md with platform mass ``m``."""
    a, m1, m2, g = P["a"], P["m1"], P["m2"], P["g"]
    lam1, lam2 = P["ms1"] / a, P["ms2"] / a
    Jt = P["J1"] + P["J2"]
    C = math.sqrt(a * a - y * y)
    M11 = m1 + (m - lam1 + lam2) / 2.0
    M21 = m2 + (m - lam2 + lam1) / 2.0
    f1 = ((2 * m1 - 3 * lam1 - lam2) * y**2 + m * C**2 + Jt) / (2 * C * y)
    f2 = -((2 * m2 - 3 * lam2 - lam1) * y**2 + m * C**2 + Jt) / (2 * C * y)
    c1 = ((2 * m1 - 3 * lam1 - lam2) * a**2 + Jt) * dy**2 / (2 * C**3)
    c2 = -((2 * m2 - 3 * lam2 - lam1) * a**2 + Jt) * dy**2 / (2 * C**3)
    p = (m + lam1 + lam2) * g * C / (2 * y)
    return (M11, f1, M21, f2), (c1 + p, c2 - p)


def apply_model(y, dy, m, acc):
    """Gamma = M acc + N."""
    (M11, M12, M21, M22), (n1, n2) = model_terms(y, dy, m)
    return (M11 * acc[0] + M12 * acc[1] + n1, M21 * acc[0] + M22 * acc[1] + n2)


def solve_model(y, dy, m, gamma):
    """ddP = M^-1 (Gamma - N) by Cramer's rule."""
    (M11, M12, M21, M22), (n1, n2) = model_terms(y, dy, m)
    r1, r2 = gamma[0] - n1, gamma[1] - n2
    det = M11 * M22 - M12 * M21
    return ((M22 * r1 - M12 * r2) / det, (M11 * r2 - M21 * r1) / det)


def quintic(t, P0, P1, move_time):
    """(P_d, dP_d, ddP_d) of the fifth-order move, held at P1 after move_time."""
    tau = min(max(t / move_time, 0.0), 1.0)
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / move_time
    dds = (60 * tau - 180 * tau**2 + 120 * tau**3) / move_time**2
    return tuple(tuple(P0[i] + (P1[i] - P0[i]) * v if k == 0 else (P1[i] - P0[i]) * v
                       for i in range(2))
                 for k, v in enumerate((s, ds, dds)))


def ctc_force(gains, Pm, dPm, ref, integ):
    (Pd, dPd, ddPd) = ref
    e = [Pd[i] - Pm[i] for i in range(2)]
    de = [dPd[i] - dPm[i] for i in range(2)]
    lam = [ddPd[i] + gains["kd"][i] * de[i] + gains["kp"][i] * e[i] + gains["ki"][i] * integ[i]
           for i in range(2)]
    return apply_model(Pm[1], dPm[1], P["m"], lam), e


def smcbs_force(gains, Pm, dPm, ref, _state):
    (Pd, dPd, ddPd) = ref
    e = [Pm[i] - Pd[i] for i in range(2)]
    de = [dPm[i] - dPd[i] for i in range(2)]
    K, beta, gamma, eps = gains["k"], gains["beta"], gains["gamma"], gains["eps"]
    S = [de[i] + K[i] * e[i] for i in range(2)]
    psi = [ddPd[i] - K[i] * de[i] - e[i] - gamma[i] * math.tanh(S[i] / eps[i]) - beta[i] * S[i]
           for i in range(2)]
    return apply_model(Pm[1], dPm[1], P["m"], psi), []


LAWS = {"ctc": (ctc_force, 2), "smc-bs": (smcbs_force, 0)}


def closed_loop_rhs(law, gains, traj, dm):
    force, nc = LAWS[law]
    P0, P1, tm, _ = traj

    def rhs(t, z):
        x, y, dx, dy = z[0], z[1], z[2], z[3]
        c = z[4:4 + nc]
        ref = quintic(t, P0, P1, tm)
        gam, dc = force(gains, (x, y), (dx, dy), ref, c)
        ddx, ddy = solve_model(y, dy, P["m"] + dm, gam)
        Pd = ref[0]
        out = [dx, dy, ddx, ddy, *dc,
               abs(Pd[0] - x), abs(Pd[1] - y), gam[0] ** 2, gam[1] ** 2]
        return out

    return rhs


def failure_events():
    a = P["a"]

    def low(t, z):
        return z[1] - P["y_min"]

    def high(t, z):
        return (a - P["y_margin"]) - z[1]

    def stroke(t, z):
        C = math.sqrt(max(a * a - z[1] ** 2, 0.0))
        return P["stroke"] - max(abs(z[0] - C), abs(z[0] + C))

    for ev in (low, high, stroke):
        ev.terminal = True
        ev.direction = -1
    return [low, high, stroke]


def reference_initial(law, gains, traj, dm, start):
    """(P, dP, controller state) of the start, computed from MODEL.md alone."""
    P0 = np.asarray(traj[0], dtype=float)
    if start == "rest":
        return P0, np.zeros(2), np.zeros(LAWS[law][1])
    hold = (tuple(P0), (0.0, 0.0), (0.0, 0.0))
    if law == "ctc":
        # e = 0 at rest: the integrator supplies the acceleration the nominal model lacks.
        # solve_model(y, 0, m_nom, N_plant) = M_nom^-1 (N_plant - N_nom).
        n_plant = model_terms(P0[1], 0.0, P["m"] + dm)[1]
        lacking = solve_model(P0[1], 0.0, P["m"], n_plant)
        integ = np.asarray(lacking) / np.asarray(gains["ki"])
        return P0, np.zeros(2), integ

    def residual(Pr):
        gam, _ = smcbs_force(gains, tuple(Pr), (0.0, 0.0), hold, None)
        n = model_terms(Pr[1], 0.0, P["m"] + dm)[1]
        return [gam[0] - n[0], gam[1] - n[1]]

    Pr, info, ier, msg = scipy_optimize.fsolve(residual, P0, xtol=1e-13, full_output=True)
    # ier 3 ("xtol too small, no further improvement") is fine: check the residual itself.
    assert ier in (1, 3), msg
    assert np.max(np.abs(residual(Pr))) < 1e-11, msg
    return Pr, np.zeros(2), np.zeros(0)


def reference_rollout(law, gains, traj, dm, start, t_stop=None):
    """The reference run; ``t_stop`` given: integrate to it without the failure events."""
    P0r, dP0r, c0 = reference_initial(law, gains, traj, dm, start)
    z0 = np.concatenate([P0r, dP0r, c0, np.zeros(4)])
    rhs = closed_loop_rhs(law, gains, traj, dm)
    events = failure_events() if t_stop is None else None
    _, _, tm, T = traj
    T = T if t_stop is None else t_stop
    z, t_end, failed = z0, T, False
    # Two pieces: the reference's jerk jumps at move_time.
    for t0, t1 in ((0.0, min(tm, T)), (min(tm, T), T)):
        if t1 <= t0:
            continue
        sol = scipy_integrate.solve_ivp(rhs, (t0, t1), z, method="DOP853", rtol=1e-10,
                                        atol=1e-12, events=events)
        assert sol.status in (0, 1), sol.message
        z = sol.y[:, -1]
        if sol.status == 1:
            failed, t_end = True, float(sol.t[-1])
            break
    nc = LAWS[law][1]
    return dict(iae=z[4 + nc:6 + nc], isv=z[6 + nc:8 + nc], failed=failed, t_end=t_end,
                state0=np.concatenate([P0r, dP0r]), c0=c0, final=z[:4])


# --------------------------------------------------------------------------------------
# Self-checks of the reference (so that it cannot agree with the library by accident)
# --------------------------------------------------------------------------------------


def test_reference_quintic_matches_finite_differences():
    P0, P1, tm, _ = TRAJECTORIES["move"]
    h = 1e-5
    for t in (0.1, 0.37, 0.6, 0.79):
        Pm, dPm, ddPm = quintic(t, P0, P1, tm)
        Pp = quintic(t + h, P0, P1, tm)
        Pn = quintic(t - h, P0, P1, tm)
        for i in range(2):
            fd = (Pp[0][i] - Pn[0][i]) / (2 * h)
            fdd = (Pp[1][i] - Pn[1][i]) / (2 * h)
            assert fd == pytest.approx(dPm[i], rel=1e-6, abs=1e-9)
            assert fdd == pytest.approx(ddPm[i], rel=1e-6, abs=1e-8)
    assert quintic(0.0, P0, P1, tm)[0] == pytest.approx(P0)
    assert quintic(tm, P0, P1, tm)[0] == pytest.approx(P1)
    held = quintic(tm + 0.3, P0, P1, tm)
    assert held[0] == pytest.approx(P1, rel=1e-15)
    assert held[1:] == ((0.0, 0.0), (0.0, 0.0))


def test_reference_model_static_load_and_massless_limit():
    """The NumPy M, N: static load is (m + lam) g at the platform; M acc, N balance."""
    y = 0.031
    (M11, M12, M21, M22), (n1, n2) = model_terms(y, 0.0, P["m"])
    C = math.sqrt(P["a"] ** 2 - y**2)
    # Gamma = J^-T F with F = (0, W): (W C / (2y), -W C / (2y)).
    W = (P["m"] + (P["ms1"] + P["ms2"]) / P["a"]) * P["g"]
    assert n1 == pytest.approx(W * C / (2 * y), rel=1e-14)
    assert n2 == pytest.approx(-W * C / (2 * y), rel=1e-14)
    acc = (0.3, -1.7)
    gam = apply_model(y, 0.2, P["m"], acc)
    assert solve_model(y, 0.2, P["m"], gam) == pytest.approx(acc, rel=1e-12)


def test_reference_agrees_with_library_model_pointwise():
    """The hand-written M, N equal the library's at a few poses (cheap, catches typos early)."""
    for y, dy, dm in ((0.02, 0.3, 0.0), (0.05, -0.7, 0.3), (0.065, 0.1, 0.816)):
        mats, ns = model_terms(y, dy, P["m"] + dm)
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


CASES = [
    pytest.param(law, traj, dm, start, id=f"{law}-{traj}-dm{dm}-{start}")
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
        # singularity, at t = 0.128 s). The library's boolean event stops the solve at the
        # end of the step on which y <= y_min first holds (0.7 ms after the crossing),
        # the reference at the located root. The failure times agree; the criteria,
        # which grow fast there, are compared over the library's own interval [0, t_end]
        # (the reference integrated past the crossing to that time, y still > 0).
        assert bj.failure_reason(failure) == "low_singularity"
        t_lib = float(lib.t_end)
        assert ref["t_end"] <= t_lib + 1e-9
        assert t_lib == pytest.approx(ref["t_end"], rel=RTOL_CRITERIA)
        ref = reference_rollout(law, gains_np, traj, dm, start, t_stop=t_lib)
        assert 0.0 < ref["final"][1] <= P["y_min"]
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
