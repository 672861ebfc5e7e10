"""The benchmarked closed loop as a user would write it: NumPy vector field + SciPy.

smc-bs (``tanh`` switching, link measurement) on the elastic plant (smooth Stribeck
friction) along a quintic reference, with IAE and ISV as four extra ODE states; written
from ``shared/spec/MODEL.md`` alone (nothing of ``biglide_jax`` is imported here, the
parameters come in as a plain dict). State (12 numbers)::

    [q_a1, q_a2, x, y, dq_a1, dq_a2, dx, dy, IAE_x, IAE_y, ISV_1, ISV_2]

It serves three purposes in ``biglide bench``: the SciPy ``solve_ivp`` (LSODA) baseline,
the DOP853 rtol 1e-10 reference every method's IAE is checked against, and the
independent equilibrium start (``scipy.optimize.fsolve``) that is compared with the
library's.
"""

from __future__ import annotations

import numpy as np


def model_terms(pr, y, dy, m, m1, m2):
    """M (m11, m12, m21, m22) and N (n1, n2) of MODEL.md with masses m, m1, m2."""
    a = pr["a"]
    lam1, lam2 = pr["ms1"] / a, pr["ms2"] / a
    jt = pr["J1"] + pr["J2"]
    C = np.sqrt(a * a - y * y)
    k1 = 2.0 * m1 - 3.0 * lam1 - lam2
    k2 = 2.0 * m2 - 3.0 * lam2 - lam1
    m11 = m1 + 0.5 * (m - lam1 + lam2)
    m21 = m2 + 0.5 * (m - lam2 + lam1)
    mc2 = m * C * C + jt
    f1 = (k1 * y * y + mc2) / (2.0 * C * y)
    f2 = -(k2 * y * y + mc2) / (2.0 * C * y)
    p = (m + lam1 + lam2) * pr["g"] * C / (2.0 * y)
    c3 = 2.0 * C ** 3
    n1 = (k1 * a * a + jt) * dy * dy / c3 + p
    n2 = -(k2 * a * a + jt) * dy * dy / c3 - p
    return np.array([[m11, f1], [m21, f2]]), np.array([n1, n2])


def quintic(t, P0, P1, move_time):
    tau = min(max(t / move_time, 0.0), 1.0)
    s = tau ** 3 * (10.0 - 15.0 * tau + 6.0 * tau * tau)
    ds = 30.0 * tau ** 2 * (1.0 - tau) ** 2 / move_time
    dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) / move_time ** 2
    d = P1 - P0
    return P0 + d * s, d * ds, d * dds


def smcbs_force(model, gains, P, dP, Pd, dPd, ddPd):
    """Gamma = M(P) psi + N(P, dP) with the nominal model (no payload, full cart masses)."""
    e, de = P - Pd, dP - dPd
    S = de + gains["k"] * e
    psi = ddPd - gains["k"] * de - e - gains["gamma"] * np.tanh(S / gains["eps"]) - gains["beta"] * S
    M, N = model_terms(model, P[1], dP[1], model["m"], model["m1"], model["m2"])
    return M @ psi + N


def make_rhs(plant, model, gains, traj, dm=0.0):
    """The closed-loop vector field ``rhs(t, z)`` for ``solve_ivp``.

    ``plant`` and ``model`` are dicts of MODEL.md's parameter names (the plant's and the
    controller's nominal ones); ``gains`` a dict of 2-vectors ``k, beta, gamma, eps``;
    ``traj`` is ``(P0, P1, move_time)``.
    """
    P0, P1, tm = np.asarray(traj[0], float), np.asarray(traj[1], float), float(traj[2])
    gains = {k: np.asarray(v, float) for k, v in gains.items()}
    pr = plant
    mL1, mL2, mp = pr["m1"] - pr["m_a"], pr["m2"] - pr["m_a"], pr["m"] + dm

    def rhs(t, z):
        qa, P, dqa, dP = z[0:2], z[2:4], z[4:6], z[6:8]
        Pd, dPd, ddPd = quintic(t, P0, P1, tm)
        F = smcbs_force(model, gains, P, dP, Pd, dPd, ddPd)
        C = np.sqrt(pr["a"] ** 2 - P[1] ** 2)
        r = P[1] / C
        q = np.array([P[0] - C, P[0] + C])
        dq = np.array([dP[0] + r * dP[1], dP[0] - r * dP[1]])
        gt = pr["k_t"] * (qa - q) + pr["b_t"] * (dqa - dq)
        applied = F - pr["b"] * dqa - gt
        gf = (pr["Gfc"] + (pr["Gfs"] - pr["Gfc"]) * np.exp(-(dqa / pr["vs"]) ** 2)) * np.tanh(dqa / pr["v_eps"])
        ddqa = (applied - gf) / pr["m_a"]
        M, N = model_terms(pr, P[1], dP[1], mp, mL1, mL2)
        ddP = np.linalg.solve(M, gt - N)
        return np.concatenate([dqa, dP, ddqa, ddP, np.abs(Pd - P), F * F])

    return rhs


def equilibrium(plant, model, gains, traj, dm=0.0):
    """Closed loop at rest with the reference frozen at P0 (MODEL.md), by ``fsolve``.

    Unknowns ``(q_a, P)``; velocities zero. Returns the 8-number plant state.
    """
    from scipy.optimize import fsolve

    P0 = np.asarray(traj[0], float)
    pr = plant
    mL1, mL2, mp = pr["m1"] - pr["m_a"], pr["m2"] - pr["m_a"], pr["m"] + dm
    gains = {k: np.asarray(v, float) for k, v in gains.items()}
    z0 = np.zeros(2)

    def residual(u):
        qa, P = u[:2], u[2:]
        F = smcbs_force(model, gains, P, z0, P0, z0, z0)
        C = np.sqrt(pr["a"] ** 2 - P[1] ** 2)
        gt = pr["k_t"] * (qa - np.array([P[0] - C, P[0] + C]))
        _, N = model_terms(pr, P[1], 0.0, mp, mL1, mL2)
        return np.concatenate([F - gt, gt - N])  # actuators and linkage at rest

    C0 = np.sqrt(pr["a"] ** 2 - P0[1] ** 2)
    u0 = np.array([P0[0] - C0, P0[0] + C0, P0[0], P0[1]])
    u, info, ier, msg = fsolve(residual, u0, xtol=1e-14, full_output=True)
    if np.max(np.abs(residual(u))) > 1e-9:
        raise RuntimeError(f"equilibrium not found: {msg}")
    return np.concatenate([u, np.zeros(4)])


def rollout(plant, model, gains, traj, horizon=2.0, method="LSODA", rtol=1e-6, atol=None,
            z0=None, dm=0.0):
    """One closed-loop run with ``solve_ivp``; returns ``(iae[2], isv[2], nfev)``.

    Integrated in two pieces split at ``move_time`` (the reference's jerk jumps there),
    as a careful user would.
    """
    from scipy.integrate import solve_ivp

    rhs = make_rhs(plant, model, gains, traj, dm)
    x0 = equilibrium(plant, model, gains, traj, dm) if z0 is None else np.asarray(z0, float)
    z = np.concatenate([x0[:8], np.zeros(4)])
    atol = rtol * 1e-3 if atol is None else atol
    tm = float(traj[2])
    nfev = 0
    for t0, t1 in ((0.0, min(tm, horizon)), (min(tm, horizon), horizon)):
        if t1 <= t0:
            continue
        sol = solve_ivp(rhs, (t0, t1), z, method=method, rtol=rtol, atol=atol)
        if sol.status != 0:
            raise RuntimeError(sol.message)
        z = sol.y[:, -1]
        nfev += sol.nfev
    return z[8:10], z[10:12], nfev
