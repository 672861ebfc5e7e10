"""Modes of the elastic plant and the calibration of k_t and b_t.

Besides the library's own numbers, the modes are rebuilt here independently: the
linearised stiffness from central finite differences of the plant's vector field about
an equilibrium found by a Newton solve on that vector field, and the mass matrix from a
kinetic energy written from the mechanism's geometry (not from the library's M).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

import biglide_jax as bj

REF = (0.0, 0.04)
DM = 0.816


@pytest.fixture(scope="module")
def params():
    return bj.paper_params()


@pytest.fixture(scope="module")
def ref_modes(params):
    return bj.modes(params)


# --------------------------------------------------------------------------------------
# Calibration
# --------------------------------------------------------------------------------------


def test_default_lower_mode_is_29(params, ref_modes):
    assert ref_modes.elastic_rad_s.shape == (2,)
    assert ref_modes.elastic_rad_s[0] == pytest.approx(29.0, abs=1e-6)
    assert ref_modes.elastic_rad_s[1] > ref_modes.elastic_rad_s[0]
    np.testing.assert_allclose(ref_modes.pose, REF)
    assert ref_modes.dm == 0.0


def test_default_pose_is_the_reference_pose(params, ref_modes):
    explicit = bj.modes(params, REF, 0.0)
    np.testing.assert_allclose(explicit.omega_sq, ref_modes.omega_sq, rtol=1e-12, atol=1e-9)


def test_elastic_are_sqrt_of_largest_omega_sq(ref_modes):
    w2 = ref_modes.omega_sq
    assert w2.shape == (4,)
    assert np.all(np.diff(w2) >= 0)
    np.testing.assert_allclose(ref_modes.elastic_rad_s, np.sqrt(w2[2:]), rtol=1e-14)


def test_calibrate_stiffness_recovers_default(params):
    k = bj.calibrate_stiffness(params.replace(k_t=100.0))
    assert k == pytest.approx(float(params.k_t), rel=1e-9)
    # From above as well.
    assert bj.calibrate_stiffness(params.replace(k_t=1000.0)) == pytest.approx(float(params.k_t), rel=1e-9)


def test_calibrated_stiffness_order_of_magnitude(params):
    # MODEL.md's prototype: with m_a = 0.4 kg, k_t is about 190 N/m.
    assert 180.0 < float(params.k_t) < 200.0


def test_calibrate_stiffness_other_target(params):
    k = bj.calibrate_stiffness(params, omega_r=25.0)
    assert k < float(params.k_t)
    w = bj.modes(params.replace(k_t=k)).elastic_rad_s[0]
    assert w == pytest.approx(25.0, abs=1e-6)


def test_calibrate_damping_recovers_default(params):
    b = bj.calibrate_damping(params)
    assert b == pytest.approx(float(params.b_t), rel=1e-8)
    assert bj.calibrate_damping(params.replace(b_t=0.0)) == pytest.approx(float(params.b_t), rel=1e-8)


def test_default_damping_ratio_is_zeta_t(params):
    assert bj.lower_mode_damping_ratio(params) == pytest.approx(float(params.zeta_t), abs=1e-9)
    assert float(params.zeta_t) == 0.3


@pytest.mark.parametrize("zeta", [0.1, 0.6])
def test_calibrate_damping_other_ratios(params, zeta):
    b = bj.calibrate_damping(params, zeta)
    assert bj.lower_mode_damping_ratio(params.replace(b_t=b)) == pytest.approx(zeta, abs=1e-9)
    # Through the parameter as well.
    assert bj.calibrate_damping(params.replace(zeta_t=zeta)) == pytest.approx(b, rel=1e-10)
    # More damping ratio needs more damping.
    if zeta < 0.3:
        assert b < float(params.b_t)
    else:
        assert b > float(params.b_t)


def test_calibrate_damping_refuses_bad_ratio(params):
    with pytest.raises(bj.ParameterError):
        bj.calibrate_damping(params, 1.2)
    with pytest.raises(bj.ParameterError):
        bj.calibrate_damping(params, -0.1)


def test_undamped_ratio_is_zero(params):
    assert abs(bj.lower_mode_damping_ratio(params.replace(b_t=0.0))) < 1e-9


def test_changing_actuator_mass_changes_k_t_but_keeps_29(params):
    pa = params.replace(m_a=0.3)
    k = bj.calibrate_stiffness(pa)
    assert abs(k - float(params.k_t)) > 1.0
    assert bj.modes(pa.replace(k_t=k)).elastic_rad_s[0] == pytest.approx(29.0, abs=1e-6)
    # With the stale k_t, the mode is no longer at 29 rad/s.
    assert abs(bj.modes(pa).elastic_rad_s[0] - 29.0) > 0.1


def test_calibrate_both(params):
    pa = params.replace(m_a=0.3, zeta_t=0.6)
    pc = bj.calibrate(pa)
    assert isinstance(pc, bj.Params)
    assert bj.modes(pc).elastic_rad_s[0] == pytest.approx(29.0, abs=1e-6)
    assert bj.lower_mode_damping_ratio(pc) == pytest.approx(0.6, abs=1e-8)
    assert float(pc.m_a) == 0.3
    # Calibrating the defaults changes nothing.
    p0 = bj.calibrate(params)
    assert float(p0.k_t) == pytest.approx(float(params.k_t), rel=1e-9)
    assert float(p0.b_t) == pytest.approx(float(params.b_t), rel=1e-8)


# --------------------------------------------------------------------------------------
# Physics of the modes
# --------------------------------------------------------------------------------------


def test_gravity_preload_lowers_lower_mode_by_about_3_percent(params, ref_modes):
    no_g = bj.modes(params.replace(g=0.0))
    drop = 1.0 - ref_modes.elastic_rad_s[0] / no_g.elastic_rad_s[0]
    assert 0.02 < drop < 0.04, drop
    # Without gravity both rigid modes are exactly zero.
    assert np.max(np.abs(no_g.omega_sq[:2])) < 1e-9 * no_g.omega_sq[2]


def test_two_rigid_modes(ref_modes):
    w2 = ref_modes.omega_sq
    rigid, elastic = w2[:2], w2[2:]
    assert np.all(elastic > 0)
    # The x translation: zero to round-off.
    assert np.min(np.abs(rigid)) < 1e-9 * elastic[0]
    # The y one: small against the elastic ones, negative (constant forces do not hold a
    # pose whose mechanical advantage changes).
    assert np.max(np.abs(rigid)) < 0.1 * elastic[0]
    assert rigid[0] < 0


def test_rigid_y_mode_matches_closed_form_in_stiff_limit(params):
    # For k_t -> infinity the y rigid mode tends to that of the rigid robot under constant
    # holding forces Gamma0 = (p, -p): stiffness -Gamma0 . d2 IGM / dy2 = -2 p a^2 / C^3.
    P = np.array(REF)
    a, y = float(params.a), P[1]
    C2 = a * a - y * y
    mg = (float(params.m) + (float(params.ms1) + float(params.ms2)) / a) * float(params.g)
    k_yy = -mg * a * a / (C2 * y)
    Ms = np.asarray(bj.operational_inertia(params, jnp.asarray(P)))
    expected = k_yy * np.linalg.inv(Ms)[1, 1]
    w2 = bj.modes(params.replace(k_t=1e7), P).omega_sq
    assert w2[0] == pytest.approx(expected, rel=1e-4)
    assert abs(w2[1]) < 1e-6 * w2[2]


def test_payload_lowers_modes(params, ref_modes):
    loaded = bj.modes(params, dm=DM)
    assert np.all(loaded.elastic_rad_s < ref_modes.elastic_rad_s)
    assert loaded.elastic_rad_s[0] < 0.9 * 29.0
    assert loaded.dm == DM


def test_modes_monotone_in_payload(params):
    ws = [bj.modes(params, dm=d).elastic_rad_s[0] for d in (0.0, 0.2, 0.4, 0.816)]
    assert np.all(np.diff(ws) < 0)


def test_lower_mode_falls_near_low_singularity(params):
    # MODEL.md: at y = 0.015 the lower mode falls to about 23 rad/s.
    w = bj.modes(params, (0.0, 0.015)).elastic_rad_s[0]
    assert w == pytest.approx(23.0, abs=0.5)


def test_modes_depend_on_y_only(params):
    left = bj.modes(params, (-0.04, 0.03)).elastic_rad_s
    right = bj.modes(params, (0.04, 0.03)).elastic_rad_s
    mid = bj.modes(params, (0.0, 0.03)).elastic_rad_s
    np.testing.assert_allclose(left, mid, rtol=1e-10)
    np.testing.assert_allclose(right, mid, rtol=1e-10)


def test_mode_map_shape_and_pointwise(params):
    xs = [-0.04, 0.0, 0.03]
    ys = [0.02, 0.045]
    dms = [0.0, 0.4]
    out = bj.mode_map(params, xs, ys, dms)
    assert out.shape == (len(dms), len(ys), len(xs), 2)
    for k, d in enumerate(dms):
        for j, y in enumerate(ys):
            for i, x in enumerate(xs):
                np.testing.assert_allclose(out[k, j, i], bj.modes(params, (x, y), d).elastic_rad_s,
                                           rtol=1e-10)


def test_mode_map_default_payload(params):
    out = bj.mode_map(params, [0.0], [0.04])
    assert out.shape == (1, 1, 1, 2)
    assert out[0, 0, 0, 0] == pytest.approx(29.0, abs=1e-6)


def test_elastic_mode_frequencies_jit_vmap(params):
    poses = jnp.array([[0.0, 0.03], [0.01, 0.05]])
    f = jax.jit(jax.vmap(lambda P: bj.elastic_mode_frequencies(params, P, 0.1)))
    out = np.asarray(f(poses))
    for P, w in zip(np.asarray(poses), out):
        np.testing.assert_allclose(w, bj.modes(params, P, 0.1).elastic_rad_s, rtol=1e-10)


@pytest.mark.parametrize("pose", [(0.0, 0.08), (0.0, 0.0), (0.0, 0.069), (0.0, 0.001),
                                  (0.0, -0.02), (0.25, 0.04), (np.nan, 0.04)])
def test_modes_refuse_poses_outside_workspace(params, pose):
    with pytest.raises(bj.WorkspaceError):
        bj.modes(params, pose)


@pytest.mark.parametrize("dm", [-0.1, float("nan"), float("inf")])
def test_modes_refuse_bad_payload(params, dm):
    with pytest.raises(bj.ParameterError, match="dm"):
        bj.modes(params, dm=dm)


# --------------------------------------------------------------------------------------
# Independent reconstruction of the linearisation
# --------------------------------------------------------------------------------------


def _my_igm(a, P):
    c = jnp.sqrt(a * a - P[1] ** 2)
    return jnp.array([P[0] - c, P[0] + c])


def _vector_field(p, dm, state, force):
    return bj.ElasticPlant(p, dm, friction="none").vector_field(state, force)


_vf = jax.jit(_vector_field)


def _resid(p, dm, P0, u):
    state = jnp.concatenate([u[:2], P0, jnp.zeros(4)])
    return _vector_field(p, dm, state, u[2:])[4:]


_resid_jit = jax.jit(_resid)
_resid_jac = jax.jit(jax.jacfwd(_resid, argnums=3))


def _equilibrium(p, dm, P0):
    """(q_a, holding force) with the plant at rest at P0: Newton on the vector field."""
    P0 = jnp.asarray(P0, dtype=float)
    u = jnp.concatenate([_my_igm(p.a, P0), jnp.zeros(2)])
    for _ in range(20):
        u = u - jnp.linalg.solve(_resid_jac(p, dm, P0, u), _resid_jit(p, dm, P0, u))
    assert float(jnp.max(jnp.abs(_resid_jit(p, dm, P0, u)))) < 1e-10
    return np.asarray(u[:2]), np.asarray(u[2:])


@jax.jit
def _kinetic_mass_matrix(p, P):
    """Mass matrix in z = (q_a1, q_a2, x, y) from the kinetic energy of the mechanism.

    Actuators: m_a dq_a^2 / 2. Linkage: carts (m_i - m_a, carrying the strut's mass) at
    q_i = IGM(P); strut i pivoting at its cart with first moment ms_i and second moment
    J_i; platform m at P.
    """
    a = p.a

    def T(v):
        dP = v[2:]
        q = _my_igm(a, P)
        dq = jax.jvp(lambda s: _my_igm(a, s), (P,), (dP,))[1]
        t = 0.5 * p.m_a * jnp.sum(v[:2] ** 2) + 0.5 * p.m * jnp.sum(dP**2)
        for i, (mi, msi, Ji) in enumerate(((p.m1, p.ms1, p.J1), (p.m2, p.ms2, p.J2))):
            u = (P - jnp.array([q[i], 0.0])) / a
            du = (dP - jnp.array([dq[i], 0.0])) / a
            dth = u[0] * du[1] - u[1] * du[0]
            t += 0.5 * (mi - p.m_a) * dq[i] ** 2 + msi * dq[i] * du[0] + 0.5 * Ji * dth**2
        return t

    return jax.hessian(T)(jnp.zeros(4))


@jax.jit
def _potential_stiffness(p, z0, force):
    """Hessian of V = k_t |q_a - IGM(P)|^2 / 2 + (m + lam1 + lam2) g y - force . q_a."""
    lam = (p.ms1 + p.ms2) / p.a

    def V(z):
        qa, P = z[:2], z[2:]
        return (0.5 * p.k_t * jnp.sum((qa - _my_igm(p.a, P)) ** 2) + (p.m + lam) * p.g * P[1]
                - force @ qa)

    return jax.hessian(V)(z0)


def _fd_jacobian(f, x0, h):
    """Central finite differences, one column per coordinate."""
    cols = []
    for j in range(x0.size):
        e = np.zeros(x0.size)
        e[j] = h
        cols.append((np.asarray(f(jnp.asarray(x0 + e))) - np.asarray(f(jnp.asarray(x0 - e)))) / (2 * h))
    return np.stack(cols, axis=1)


@pytest.mark.parametrize("pose, dm", [(REF, 0.0), ((0.02, 0.025), 0.0), ((-0.03, 0.055), 0.3)])
def test_modes_match_independent_linearisation(params, pose, dm):
    p = params.replace(b=0.0, b_t=0.0)
    plant = bj.ElasticPlant(p, dm, friction="none")
    qa, force = _equilibrium(p, dm, pose)
    # The library's static equilibrium is the one found here.
    np.testing.assert_allclose(np.asarray(plant.rest_state(pose))[:2], np.asarray(qa), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(plant.holding_force(pose)), np.asarray(force), rtol=1e-10)

    z0 = np.concatenate([np.asarray(qa), np.asarray(pose, dtype=float)])
    A = -_fd_jacobian(lambda z: _vf(p, dm, jnp.concatenate([z, jnp.zeros(4)]), force)[4:],
                      z0, 1e-6)  # = M^-1 K
    pm = p.replace(m=p.m + dm)
    M = np.asarray(_kinetic_mass_matrix(pm, jnp.asarray(pose, dtype=float)))
    K_vf = M @ A
    K_pot = np.asarray(_potential_stiffness(pm, jnp.asarray(z0), jnp.asarray(force)))
    scale = np.max(np.abs(K_pot))
    # The vector field is the Lagrangian one: its stiffness is symmetric and the potential's.
    np.testing.assert_allclose(K_vf, K_vf.T, rtol=0, atol=1e-6 * scale)
    np.testing.assert_allclose(K_vf, K_pot, rtol=0, atol=1e-6 * scale)

    w2_mine = np.sort(scipy.linalg.eigh(K_pot, M, eigvals_only=True))
    w2_fd = np.sort(np.linalg.eigvals(A).real)
    w2_lib = bj.modes(params, pose, dm).omega_sq
    atol = 1e-6 * w2_mine[-1]
    np.testing.assert_allclose(w2_lib, w2_mine, rtol=1e-7, atol=atol)
    np.testing.assert_allclose(w2_lib, w2_fd, rtol=1e-5, atol=atol)


def test_damping_ratio_matches_independent_eigenvalues(params):
    # The lower elastic pair of the damped (b = 0), frictionless first-order system.
    p = params.replace(b=0.0)
    qa, force = _equilibrium(p, 0.0, REF)
    x0 = np.concatenate([qa, REF, np.zeros(4)])
    eig = np.linalg.eigvals(_fd_jacobian(lambda x: _vf(p, 0.0, x, force), x0, 1e-7))
    osc = eig[np.abs(eig.imag) > 1.0]
    assert osc.size == 4  # two elastic pairs; the rigid ones are real
    s = osc[np.argmin(np.abs(osc))]
    assert -s.real / abs(s) == pytest.approx(0.3, abs=1e-6)
