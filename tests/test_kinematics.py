"""Geometry and velocity kinematics of the Biglide (MODEL.md, section Geometry)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj

PARAMS = bj.paper_params()
A = float(PARAMS.a)
N = 64


def _poses(seed, n=N):
    rng = np.random.default_rng(seed)
    return jnp.asarray(np.stack([rng.uniform(-0.05, 0.05, n), rng.uniform(0.005, 0.065, n)], -1))


def _vectors(seed, n=N, scale=1.0):
    return jnp.asarray(np.random.default_rng(seed).normal(0.0, scale, (n, 2)))


def _close(actual, desired, rtol=1e-12, atol=0.0):
    np.testing.assert_allclose(np.asarray(actual), np.asarray(desired), rtol=rtol, atol=atol)


# --------------------------------------------------------------------------------------
# Geometric models
# --------------------------------------------------------------------------------------


def test_igm_closed_form_and_strut_length():
    P = _poses(1)
    q = bj.igm(PARAMS, P)
    assert q.shape == P.shape
    x, y = np.asarray(P[:, 0]), np.asarray(P[:, 1])
    c = np.sqrt(A**2 - y**2)
    _close(q, np.stack([x - c, x + c], -1))
    # working mode q1 < x < q2, and both struts have length a
    assert np.all(np.asarray(q[:, 0]) < x) and np.all(x < np.asarray(q[:, 1]))
    for i in range(2):
        length = np.hypot(x - np.asarray(q[:, i]), y)
        _close(length, np.full_like(length, A), rtol=1e-13)


def test_igm_dgm_round_trip():
    P = _poses(2)
    _close(bj.dgm(PARAMS, bj.igm(PARAMS, P)), P, rtol=1e-11, atol=1e-15)
    # and the other way round, from cart positions of the working mode
    rng = np.random.default_rng(22)
    half = rng.uniform(0.02, 0.069, N)  # (q2 - q1)/2 < a
    mid = rng.uniform(-0.05, 0.05, N)
    q = jnp.asarray(np.stack([mid - half, mid + half], -1))
    P2 = bj.dgm(PARAMS, q)
    _close(P2[:, 0], mid, rtol=1e-13, atol=1e-16)
    _close(P2[:, 1], np.sqrt(A**2 - half**2), rtol=1e-12)
    _close(bj.igm(PARAMS, P2), q, rtol=1e-10, atol=1e-15)


def test_single_pose_and_jit_agree():
    P = jnp.array([0.013, 0.041])
    q = bj.igm(PARAMS, P)
    assert q.shape == (2,)
    _close(jax.jit(bj.igm)(PARAMS, P), q, rtol=1e-15)
    _close(jax.jit(bj.dgm)(PARAMS, q), P, rtol=1e-12)


# --------------------------------------------------------------------------------------
# Jacobian and velocity / force mappings
# --------------------------------------------------------------------------------------


def test_jacobian_is_derivative_of_igm():
    P = _poses(3)
    J = bj.jacobian(PARAMS, P)
    assert J.shape == (N, 2, 2)
    J_ad = jax.vmap(jax.jacfwd(lambda p: bj.igm(PARAMS, p)))(P)
    _close(J, J_ad, rtol=1e-12, atol=1e-15)
    # and the closed form of MODEL.md: [[1, y/C], [1, -y/C]]
    r = np.asarray(P[:, 1] / jnp.sqrt(A**2 - P[:, 1] ** 2))
    _close(J[:, 0, 1], r)
    _close(J[:, 1, 1], -r)
    _close(J[:, :, 0], np.ones((N, 2)))


def test_jacobian_matches_finite_differences_of_igm():
    P = _poses(4, 8)
    h = 1e-7
    for p in P:
        fd = jnp.stack([(bj.igm(PARAMS, p + h * e) - bj.igm(PARAMS, p - h * e)) / (2 * h)
                        for e in jnp.eye(2)], -1)
        _close(bj.jacobian(PARAMS, p), fd, rtol=1e-6, atol=1e-8)


def test_jacobian_inv_is_inverse():
    P = _poses(5)
    J = bj.jacobian(PARAMS, P)
    Ji = bj.jacobian_inv(PARAMS, P)
    eye = np.broadcast_to(np.eye(2), (N, 2, 2))
    _close(Ji @ J, eye, rtol=1e-12, atol=1e-13)
    _close(J @ Ji, eye, rtol=1e-12, atol=1e-13)
    _close(Ji, np.linalg.inv(np.asarray(J)), rtol=1e-11)
    # and it is the Jacobian of the DGM at q = IGM(P)
    J_dgm = jax.vmap(jax.jacfwd(lambda q: bj.dgm(PARAMS, q)))(bj.igm(PARAMS, P))
    _close(Ji, J_dgm, rtol=1e-9, atol=1e-12)


def test_joint_and_operational_velocity():
    P, dP, dq = _poses(6), _vectors(61), _vectors(62)
    J = bj.jacobian(PARAMS, P)
    got_dq = bj.joint_velocity(PARAMS, P, dP)
    _close(got_dq, jnp.einsum("nij,nj->ni", J, dP), rtol=1e-12, atol=1e-15)
    # dq = d/dt IGM(P(t)) along dP
    jvp = jax.vmap(lambda p, v: jax.jvp(lambda z: bj.igm(PARAMS, z), (p,), (v,))[1])(P, dP)
    _close(got_dq, jvp, rtol=1e-12, atol=1e-15)
    got_dP = bj.operational_velocity(PARAMS, P, dq)
    _close(got_dP, jnp.linalg.solve(J, dq[..., None])[..., 0], rtol=1e-10, atol=1e-14)
    # round trips
    _close(bj.operational_velocity(PARAMS, P, got_dq), dP, rtol=1e-10, atol=1e-14)
    _close(bj.joint_velocity(PARAMS, P, got_dP), dq, rtol=1e-10, atol=1e-14)


def test_force_mappings_and_virtual_work():
    P, F, G, dP = _poses(7), _vectors(71), _vectors(72), _vectors(73)
    J = bj.jacobian(PARAMS, P)
    Gam = bj.joint_force(PARAMS, P, F)
    _close(Gam, jnp.linalg.solve(jnp.swapaxes(J, -1, -2), F[..., None])[..., 0], rtol=1e-10, atol=1e-14)
    F2 = bj.operational_force(PARAMS, P, G)
    _close(F2, jnp.einsum("nji,nj->ni", J, G), rtol=1e-12, atol=1e-15)
    _close(bj.operational_force(PARAMS, P, Gam), F, rtol=1e-10, atol=1e-14)
    _close(bj.joint_force(PARAMS, P, F2), G, rtol=1e-10, atol=1e-14)
    # virtual work: Gamma . dq == F . dP for Gamma = J^-T F and dq = J dP
    dq = bj.joint_velocity(PARAMS, P, dP)
    _close(jnp.sum(Gam * dq, -1), jnp.sum(F * dP, -1), rtol=1e-10, atol=1e-14)
    _close(jnp.sum(G * dq, -1), jnp.sum(F2 * dP, -1), rtol=1e-10, atol=1e-14)


def test_joint_force_closed_form():
    """J^-T = [[1/2, C/(2y)], [1/2, -C/(2y)]] (MODEL.md)."""
    p = jnp.array([0.01, 0.03])
    c = math.sqrt(A**2 - 0.03**2)
    _close(bj.joint_force(PARAMS, p, jnp.array([1.0, 0.0])), [0.5, 0.5], rtol=1e-14)
    _close(bj.joint_force(PARAMS, p, jnp.array([0.0, 1.0])), [c / 0.06, -c / 0.06], rtol=1e-13)


# --------------------------------------------------------------------------------------
# Singularities, flags and the workspace check
# --------------------------------------------------------------------------------------


def test_singularity_distances():
    P = _poses(8)
    lo, hi = bj.singularity_distances(PARAMS, P)
    _close(lo, P[:, 1], rtol=1e-15)
    _close(hi, A - P[:, 1], rtol=1e-14)
    lo1, hi1 = bj.singularity_distances(PARAMS, jnp.array([0.0, 0.02]))
    assert float(lo1) == pytest.approx(0.02) and float(hi1) == pytest.approx(0.05)


def test_pose_flags_inside_is_zero():
    P = _poses(9)
    P = P.at[:, 1].set(jnp.clip(P[:, 1], 0.0025, A - 0.0025))
    flags = jax.jit(bj.pose_flags)(PARAMS, P)
    assert flags.shape == (N,)
    assert np.all(np.asarray(flags) == 0)


@pytest.mark.parametrize(
    "pose,expected",
    [
        ((0.0, 0.04), 0),
        ((0.0, 0.0), 1),
        ((0.0, -0.01), 1),
        ((0.0, 0.002), 1),  # y <= y_min
        ((0.0, 0.0021), 0),
        ((0.0, 0.0679), 0),
        ((0.0, 0.068), 2),  # y >= a - y_margin
        ((0.0, 0.07), 2),
        ((0.0, 0.08), 2),
        ((0.19, 0.04), 4),  # q2 = 0.19 + 0.057 > stroke
        ((-0.19, 0.04), 4),
        ((0.19, 0.001), 5),
    ],
)
def test_pose_flags_bits(pose, expected):
    P = jnp.array(pose)
    assert int(jax.jit(bj.pose_flags)(PARAMS, P)) == expected
    assert int(bj.pose_flags(PARAMS, P)) == expected


def test_pose_flags_follow_the_parameters():
    p = jnp.array([0.0, 0.01])
    assert int(bj.pose_flags(PARAMS, p)) == 0
    assert int(bj.pose_flags(PARAMS.replace(y_min=0.011), p)) == 1
    assert int(bj.pose_flags(PARAMS.replace(y_margin=0.061), p)) == 2
    assert int(bj.pose_flags(PARAMS.replace(stroke=0.06), p)) == 4


def test_models_are_finite_under_jit_at_and_beyond_singularities():
    P = jnp.array([[0.0, 0.0], [0.0, A], [0.0, 0.08], [0.01, -0.01]])
    flags = jax.jit(bj.pose_flags)(PARAMS, P)
    np.testing.assert_array_equal(np.asarray(flags), [1, 2, 2, 1])
    F = jnp.ones_like(P)

    @jax.jit
    def everything(P):
        return (bj.igm(PARAMS, P), bj.jacobian(PARAMS, P), bj.jacobian_inv(PARAMS, P),
                bj.joint_velocity(PARAMS, P, F), bj.operational_velocity(PARAMS, P, F),
                bj.joint_force(PARAMS, P, F), bj.operational_force(PARAMS, P, F),
                bj.dgm(PARAMS, jnp.array([[-0.1, 0.1]])))

    for out in everything(P):
        assert np.all(np.isfinite(np.asarray(out)))
    g = jax.jit(jax.grad(lambda p: jnp.sum(bj.igm(PARAMS, p)) + jnp.sum(bj.jacobian(PARAMS, p))))
    for p in P:
        assert np.all(np.isfinite(np.asarray(g(p))))


@pytest.mark.parametrize(
    "pose,needle",
    [((0.0, 0.0), "y = 0 m"), ((0.0, 0.07), "y = 0.07 m"), ((0.0, 0.08), "y = 0.08 m"),
     ((0.0, -0.01), "y = -0.01 m"), ((0.0, float("nan")), "nan"), ((float("nan"), 0.04), "nan"),
     ((0.19, 0.04), "(0.19, 0.04)")],
)
def test_check_pose_refuses(pose, needle):
    with pytest.raises(bj.WorkspaceError) as info:
        bj.check_pose(PARAMS, pose)
    assert needle in str(info.value).lower()
    assert isinstance(info.value, ValueError)  # WorkspaceError is a BiglideError(ValueError)


def test_check_pose_accepts_inside():
    out = bj.check_pose(PARAMS, (0.0, 0.04))
    _close(out, [0.0, 0.04], rtol=0)
    bj.check_pose(PARAMS, jnp.array([0.03, 0.0025]))
    bj.check_pose(PARAMS, np.array([-0.03, 0.0675]))
