"""Rigid dynamics of the Biglide checked against an independent Lagrangian.

The reference model below is written from the geometry of the mechanism only (it does
not use the library's closed-form M and N, nor its Jacobian):

* generalised coordinates P = (x, y), cart positions q = IGM(P) (written here again);
* cart i: point mass m_i at (q_i, 0), which already carries the strut's own mass as
  moving with the cart (MODEL.md), so it contributes 1/2 m_i dq_i^2;
* strut i: rigid body pivoting at the moving cart, unit vector u_i = (P - cart_i) / a,
  angle theta_i = atan2(u_iy, u_ix). With its translational part already inside m_i it
  contributes the cross term ms_i v_cart_i . du_i/dt and the rotation 1/2 J_i dtheta_i^2,
  and the potential g ms_i u_iy (height of its centre of mass times its mass);
* platform: point mass m at P, potential m g y.

Lagrange's equations d/dt dL/d(dP) - dL/dP = F_P are formed with jax.hessian /
jax.jacfwd, and the actuator forces are Gamma = J^-T F_P with J = dq/dP (jax.jacfwd of
the IGM here), since the actuators do the virtual work Gamma . dq = F_P . dP.
"""

from __future__ import annotations


import jax
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj

RTOL = 1e-10
N_POSES = 64


# --------------------------------------------------------------------------------------
# The independent reference model
# --------------------------------------------------------------------------------------


def ref_igm(a, P):
    x, y = P[0], P[1]
    c = jnp.sqrt(a * a - y * y)
    return jnp.stack([x - c, x + c])


def ref_masses(params, dm=0.0, linkage=False):
    """(m, m1, m2) as MODEL.md defines them: payload on the platform, m_i - m_a for the linkage."""
    off = params.m_a * linkage  # linkage: a bool, or 0.0 / 1.0 (possibly traced)
    return params.m + dm, params.m1 - off, params.m2 - off


def _struts(a, P):
    """Unit vectors u_1, u_2 (rows) from each cart pivot to the end effector."""
    q = ref_igm(a, P)
    carts = jnp.stack([jnp.stack([q[0], 0.0 * q[0]]), jnp.stack([q[1], 0.0 * q[1]])])
    return (P[None, :] - carts) / a


def _angles(a, P):
    u = _struts(a, P)
    return jnp.arctan2(u[:, 1], u[:, 0])


def kinetic(params, masses, P, dP):
    m, m1, m2 = masses
    a = params.a
    q, dq = jax.jvp(lambda p: ref_igm(a, p), (P,), (dP,))
    _, du = jax.jvp(lambda p: _struts(a, p), (P,), (dP,))
    _, dth = jax.jvp(lambda p: _angles(a, p), (P,), (dP,))
    v_cart = jnp.stack([jnp.stack([dq[0], 0.0 * dq[0]]), jnp.stack([dq[1], 0.0 * dq[1]])])
    ms = jnp.stack([params.ms1, params.ms2])
    Js = jnp.stack([params.J1, params.J2])
    t_carts = 0.5 * m1 * dq[0] ** 2 + 0.5 * m2 * dq[1] ** 2
    t_platform = 0.5 * m * jnp.dot(dP, dP)
    t_cross = jnp.sum(ms * jnp.sum(v_cart * du, axis=1))
    t_rot = 0.5 * jnp.sum(Js * dth**2)
    return t_carts + t_platform + t_cross + t_rot


def potential(params, masses, P):
    m, _, _ = masses
    u = _struts(params.a, P)
    ms = jnp.stack([params.ms1, params.ms2])
    return params.g * (m * P[1] + jnp.sum(ms * u[:, 1]))


def ref_terms(params, P, dP, dm=0.0, linkage=False):
    """(M_s, h, J): M_s(P) ddP + h(P, dP) = F_P, and J = dq/dP, from the Lagrangian."""
    masses = ref_masses(params, dm, linkage)
    T = lambda p, v: kinetic(params, masses, p, v)
    Ms = jax.hessian(T, argnums=1)(P, dP)
    mixed = jax.jacfwd(jax.grad(T, argnums=1), argnums=0)(P, dP)  # d2T / d(dP) dP
    dT_dP = jax.grad(T, argnums=0)(P, dP)
    dV_dP = jax.grad(lambda p: potential(params, masses, p))(P)
    h = mixed @ dP - dT_dP + dV_dP
    J = jax.jacfwd(lambda p: ref_igm(params.a, p))(P)
    return Ms, h, J


def ref_ddq(a, P, dP, ddP):
    """d2q/dt2 = J ddP + (dJ/dt) dP, by nested jvps of the reference IGM."""
    f = lambda p: ref_igm(a, p)
    dq_of = lambda p, v: jax.jvp(f, (p,), (v,))[1]
    _, ddq_pos = jax.jvp(lambda p: dq_of(p, dP), (P,), (dP,))
    return dq_of(P, ddP) + ddq_pos


def ref_power_terms(params, P, dP, ddP, dm=0.0, linkage=False):
    """(dE/dt of the reference mechanism, dq) along the motion (P, dP, ddP)."""
    masses = ref_masses(params, dm, linkage)
    E = lambda p, v: kinetic(params, masses, p, v) + potential(params, masses, p)
    dE = jnp.dot(jax.grad(E, 0)(P, dP), dP) + jnp.dot(jax.grad(E, 1)(P, dP), ddP)
    dq = jax.jvp(lambda p: ref_igm(params.a, p), (P,), (dP,))[1]
    return dE, dq


def ref_all(params, dm, link, P, dP, ddP, Gamma):
    """Every reference quantity at one sample; ``link`` is 0.0 or 1.0 (traced, one compile)."""
    Ms, h, J = ref_terms(params, P, dP, dm, link)
    masses = ref_masses(params, dm, link)
    dE, dq = ref_power_terms(params, P, dP, ddP, dm, link)
    return dict(
        Ms=Ms, h=h, J=J,
        gamma=jnp.linalg.solve(J.T, Ms @ ddP + h),
        ddP=jnp.linalg.solve(Ms, J.T @ Gamma - h),
        T=kinetic(params, masses, P, dP), dE=dE, dq=dq,
    )


_REF_ALL = jax.jit(jax.vmap(ref_all, in_axes=(None, None, None, 0, 0, 0, 0)))


def reference(params, dm, linkage, P, dP, ddP, Gamma=None):
    """The reference quantities over a batch of samples."""
    Gamma = jnp.zeros_like(P) if Gamma is None else Gamma
    return _REF_ALL(params, jnp.asarray(dm, float), jnp.asarray(float(linkage)), P, dP, ddP, Gamma)


# The library's functions, jitted once each (linkage static) and called per sample.
LIB = {name: jax.jit(getattr(bj, name), static_argnames=("linkage",))
       for name in ("inverse_dynamics", "forward_dynamics", "mass_matrix", "nonlinear_forces",
                    "operational_inertia", "joint_inertia")}


# --------------------------------------------------------------------------------------
# Fixtures
# --------------------------------------------------------------------------------------


def _samples(seed, n=N_POSES):
    rng = np.random.default_rng(seed)
    P = np.stack([rng.uniform(-0.05, 0.05, n), rng.uniform(0.01, 0.065, n)], -1)
    dP = rng.normal(0.0, 0.5, (n, 2))
    ddP = rng.normal(0.0, 5.0, (n, 2))
    return jnp.asarray(P), jnp.asarray(dP), jnp.asarray(ddP)


PAPER = bj.paper_params()
# Deliberately lopsided parameters: every coefficient (lam1 vs lam2, J1 vs J2, m1 vs m2)
# matters at the O(1) level, so a swapped index or a wrong factor cannot hide.
LOPSIDED = PAPER.replace(m=0.21, m1=1.3, m2=0.45, ms1=0.011, ms2=0.0021, J1=6.1e-4,
                         J2=0.9e-4, g=7.3, m_a=0.17)

CASES = [
    pytest.param(PAPER, 0.0, False, id="paper"),
    pytest.param(PAPER, float(PAPER.dm_paper), False, id="paper-payload"),
    pytest.param(PAPER, 0.0, True, id="paper-linkage"),
    pytest.param(PAPER, float(PAPER.dm_paper), True, id="paper-linkage-payload"),
    pytest.param(LOPSIDED, 0.0, False, id="lopsided"),
    pytest.param(LOPSIDED, 0.37, True, id="lopsided-linkage-payload"),
]


def _close(actual, desired, rtol=RTOL, atol=0.0):
    np.testing.assert_allclose(np.asarray(actual), np.asarray(desired), rtol=rtol, atol=atol)


# --------------------------------------------------------------------------------------
# The reference model itself (so that a wrong reference cannot agree by accident)
# --------------------------------------------------------------------------------------


def test_reference_massless_struts_and_platform_is_carts_only():
    """With ms = J = m = 0, Gamma_i = m_i d2q_i/dt2 exactly (MODEL.md erratum 1)."""
    params = PAPER.replace(m=0.0, ms1=0.0, ms2=0.0, J1=0.0, J2=0.0)
    P, dP, ddP = _samples(11)
    ddq = jax.jit(jax.vmap(lambda p, v, acc: ref_ddq(params.a, p, v, acc)))(P, dP, ddP)
    expected = ddq * jnp.array([params.m1, params.m2])
    _close(reference(params, 0.0, False, P, dP, ddP)["gamma"], expected, rtol=1e-11, atol=1e-13)
    for k in range(P.shape[0]):
        _close(LIB["inverse_dynamics"](params, P[k], dP[k], ddP[k]), expected[k],
               rtol=1e-11, atol=1e-13)


def test_reference_static_gravity_load():
    """At rest, F_P = (0, (m + ms1/a + ms2/a) g): the weight of platform and struts."""
    P, _, ddP = _samples(12)
    h = reference(PAPER, 0.0, False, P, jnp.zeros_like(P), ddP)["h"]
    w = (PAPER.m + (PAPER.ms1 + PAPER.ms2) / PAPER.a) * PAPER.g
    _close(h[:, 0], jnp.zeros(P.shape[0]), atol=1e-14)
    _close(h[:, 1], jnp.full(P.shape[0], w), rtol=1e-12)


# --------------------------------------------------------------------------------------
# Library against the reference
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("params,dm,linkage", CASES)
def test_inverse_dynamics_matches_lagrangian(params, dm, linkage):
    P, dP, ddP = _samples(1)
    ref = reference(params, dm, linkage, P, dP, ddP)["gamma"]
    assert np.all(np.abs(np.asarray(ref)) > 1e-6)  # no near-zero entry hiding behind rtol
    for k in range(P.shape[0]):
        got = LIB["inverse_dynamics"](params, P[k], dP[k], ddP[k], dm, linkage=linkage)
        assert got.shape == (2,)
        _close(got, ref[k])
    # the un-jitted call gives the same
    _close(bj.inverse_dynamics(params, P[0], dP[0], ddP[0], dm, linkage=linkage), ref[0])


@pytest.mark.parametrize("params,dm,linkage", CASES)
def test_mass_matrix_and_nonlinear_forces_match_lagrangian(params, dm, linkage):
    P, dP, ddP = _samples(2)
    r = reference(params, dm, linkage, P, dP, ddP)
    Ms, h, J = r["Ms"], r["h"], r["J"]
    JinvT = jnp.linalg.inv(jnp.swapaxes(J, -1, -2))
    M_ref = JinvT @ Ms
    N_ref = jnp.einsum("nij,nj->ni", JinvT, h)
    for k in range(P.shape[0]):
        M = LIB["mass_matrix"](params, P[k], dm, linkage=linkage)
        N = LIB["nonlinear_forces"](params, P[k], dP[k], dm, linkage=linkage)
        assert M.shape == (2, 2) and N.shape == (2,)
        _close(M, M_ref[k])
        _close(N, N_ref[k])


@pytest.mark.parametrize("params,dm,linkage", CASES)
def test_inverse_dynamics_is_M_ddP_plus_N(params, dm, linkage):
    P, dP, ddP = _samples(3)
    for k in range(P.shape[0]):
        M = LIB["mass_matrix"](params, P[k], dm, linkage=linkage)
        N = LIB["nonlinear_forces"](params, P[k], dP[k], dm, linkage=linkage)
        _close(LIB["inverse_dynamics"](params, P[k], dP[k], ddP[k], dm, linkage=linkage),
               M @ ddP[k] + N, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("params,dm,linkage", CASES)
def test_forward_dynamics_matches_lagrangian_and_inverts(params, dm, linkage):
    P, dP, ddP0 = _samples(4)
    rng = np.random.default_rng(40)
    Gamma = jnp.asarray(rng.normal(0.0, 3.0, (P.shape[0], 2)))
    ref = reference(params, dm, linkage, P, dP, ddP0, Gamma)["ddP"]
    for k in range(P.shape[0]):
        ddP = LIB["forward_dynamics"](params, P[k], dP[k], Gamma[k], dm, linkage=linkage)
        _close(ddP, ref[k], rtol=1e-9, atol=1e-12 * float(jnp.abs(ref[k]).max()))
        back = LIB["inverse_dynamics"](params, P[k], dP[k], ddP, dm, linkage=linkage)
        _close(back, Gamma[k], rtol=1e-9, atol=1e-12)


def test_forward_dynamics_default_dm_is_nominal():
    P, dP, ddP = _samples(5)
    G = bj.inverse_dynamics(PAPER, P[0], dP[0], ddP[0])
    _close(bj.forward_dynamics(PAPER, P[0], dP[0], G), ddP[0], rtol=1e-9)
    # and the payload really changes the answer
    moved = bj.forward_dynamics(PAPER, P[0], dP[0], G, dm=0.816)
    assert np.max(np.abs(np.asarray(moved - ddP[0]))) > 1e-3


@pytest.mark.parametrize("params,dm,linkage", CASES)
def test_power_balance(params, dm, linkage):
    """dE/dt = Gamma . dq along any motion (E = T + V of the reference mechanism)."""
    P, dP, ddP = _samples(6)
    r = reference(params, dm, linkage, P, dP, ddP)
    dE, dq = r["dE"], r["dq"]
    G = jax.vmap(lambda p, v, a: bj.inverse_dynamics(params, p, v, a, dm, linkage=linkage))(P, dP, ddP)
    _close(jnp.sum(G * dq, -1), dE, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("params,dm,linkage", CASES)
def test_operational_inertia_is_hessian_of_T(params, dm, linkage):
    P, dP, ddP = _samples(7)
    Ms = reference(params, dm, linkage, P, dP, ddP)["Ms"]
    for k in range(P.shape[0]):
        Lam = LIB["operational_inertia"](params, P[k], dm, linkage=linkage)
        _close(Lam, Lam.T, rtol=1e-12)
        _close(Lam, Ms[k])
        assert np.all(np.linalg.eigvalsh(np.asarray(Lam)) > 0)


@pytest.mark.parametrize("params,dm,linkage", CASES)
def test_joint_inertia_symmetric_and_gives_kinetic_energy(params, dm, linkage):
    P, dP, ddP = _samples(8)
    r = reference(params, dm, linkage, P, dP, ddP)
    Ms, J, T = r["Ms"], r["J"], r["T"]
    Jinv = jnp.linalg.inv(J)
    Mq_ref = jnp.swapaxes(Jinv, -1, -2) @ Ms @ Jinv
    dq = jnp.einsum("nij,nj->ni", J, dP)
    for k in range(P.shape[0]):
        Mq = LIB["joint_inertia"](params, P[k], dm, linkage=linkage)
        _close(Mq, Mq.T, rtol=1e-11)
        assert np.all(np.linalg.eigvalsh(np.asarray(Mq)) > 0)
        _close(Mq, Mq_ref[k], rtol=1e-9)
        _close(0.5 * dq[k] @ Mq @ dq[k], T[k], rtol=1e-9)


def test_inverse_dynamics_vmap_equals_loop():
    P, dP, ddP = _samples(9)
    f = lambda p: bj.inverse_dynamics(PAPER, p, dP[0], ddP[0])
    batched = jax.vmap(f)(P)
    assert batched.shape == (P.shape[0], 2)
    loop = jnp.stack([LIB["inverse_dynamics"](PAPER, p, dP[0], ddP[0]) for p in P])
    _close(batched, loop, rtol=1e-12, atol=1e-14)
    # all three arguments batched, under jit, with a payload
    batched3 = jax.jit(jax.vmap(lambda p, v, a: bj.inverse_dynamics(PAPER, p, v, a, 0.3)))(P, dP, ddP)
    loop3 = jnp.stack([LIB["inverse_dynamics"](PAPER, P[k], dP[k], ddP[k], 0.3)
                       for k in range(P.shape[0])])
    _close(batched3, loop3, rtol=1e-12, atol=1e-14)
    # and it is not trivially constant across the batch
    assert float(jnp.std(batched[:, 0])) > 1e-3


def test_grad_wrt_pose_is_finite_and_matches_finite_differences():
    P, dP, ddP = _samples(10)
    w = jnp.array([0.7, -1.3])
    dm = 0.1
    f = lambda p, v, a: jnp.dot(w, bj.inverse_dynamics(PAPER, p, v, a, dm, linkage=True))
    grad = jax.jit(jax.vmap(jax.grad(f)))(P, dP, ddP)
    assert np.all(np.isfinite(np.asarray(grad)))
    fb = jax.jit(jax.vmap(f))
    fr = lambda p: jnp.sum(w * reference(PAPER, dm, True, p, dP, ddP)["gamma"], -1)

    def fd(fun, h, order):
        cols = []
        for e in jnp.eye(2):
            d1 = (fun(P + h * e) - fun(P - h * e)) / (2 * h)
            if order == 4:
                d2 = (fun(P + 2 * h * e) - fun(P - 2 * h * e)) / (4 * h)
                d1 = (4 * d1 - d2) / 3
            cols.append(d1)
        return jnp.stack(cols, -1)

    lib_fd = fd(lambda p: fb(p, dP, ddP), 1e-6, 2)
    scale = float(jnp.abs(lib_fd).max())
    _close(grad, lib_fd, rtol=1e-6, atol=1e-7 * scale)
    # fourth-order differences of the independent Lagrangian: a much tighter check
    ref_fd = fd(fr, 1e-5, 4)
    _close(grad, ref_fd, rtol=1e-8, atol=1e-9 * scale)
