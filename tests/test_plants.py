"""The two plants on their own (no controller): energy, rest states, friction, sensing, failure.

The reference formulas below are written again from ``shared/spec/MODEL.md``; they use
the library only for the plant objects under test. Integrations call ``diffrax`` directly
on ``plant.vector_field`` (Dopri8, rtol 1e-10, atol 1e-12), not the closed loop.
"""

from __future__ import annotations

import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj
from biglide_jax.plants import exact_friction, smooth_friction
from biglide_jax.plants._friction import V_STICK

PARAMS = bj.paper_params()
POSES = [(0.0, 0.04), (-0.04, 0.025), (0.03, 0.06), (0.01, 0.012), (0.05, 0.035)]
PAYLOADS = [0.0, 0.3, 0.816]


# --------------------------------------------------------------------------------------
# Reference formulas (MODEL.md)
# --------------------------------------------------------------------------------------


def ref_C(a, y):
    return jnp.sqrt(a * a - y * y)


def ref_igm(a, P):
    C = ref_C(a, P[1])
    return jnp.stack([P[0] - C, P[0] + C])


def ref_dgm(a, q):
    half = 0.5 * (q[1] - q[0])
    return jnp.stack([0.5 * (q[0] + q[1]), jnp.sqrt(a * a - half * half)])


def ref_J(a, P):
    r = P[1] / ref_C(a, P[1])
    return jnp.array([[1.0, r], [1.0, -r]])


def ref_M(p, y, m, m1, m2):
    """M(P) of MODEL.md (2x2, not symmetric) with platform mass m and cart masses m1, m2."""
    a = p.a
    lam1, lam2 = p.ms1 / a, p.ms2 / a
    Jt = p.J1 + p.J2
    C = ref_C(a, y)
    f1 = ((2 * m1 - 3 * lam1 - lam2) * y**2 + m * C**2 + Jt) / (2 * C * y)
    f2 = -((2 * m2 - 3 * lam2 - lam1) * y**2 + m * C**2 + Jt) / (2 * C * y)
    return jnp.array([[m1 + (m - lam1 + lam2) / 2, f1], [m2 + (m - lam2 + lam1) / 2, f2]])


def ref_gravity_p(p, y, m):
    """The gravity term p = (m + lam1 + lam2) g C / (2y) of N (N = (c1 + p, c2 - p))."""
    return (m + (p.ms1 + p.ms2) / p.a) * p.g * ref_C(p.a, y) / (2 * y)


def ref_link_energy(p, P, dP, m, m1, m2):
    """Kinetic (dP^T J^T M dP / 2) and potential energy of linkage and platform."""
    Ms = ref_J(p.a, P).T @ ref_M(p, P[1], m, m1, m2)
    kinetic = 0.5 * dP @ Ms @ dP
    potential = (m + (p.ms1 + p.ms2) / p.a) * p.g * P[1]  # platform + struts' ms_i y / a
    return kinetic + potential


def ref_rigid_energy(p, dm, state):
    return ref_link_energy(p, state[:2], state[2:], p.m + dm, p.m1, p.m2)


def ref_elastic_energy(p, dm, state):
    qa, P, dqa, dP = state[0:2], state[2:4], state[4:6], state[6:8]
    spring = 0.5 * p.k_t * jnp.sum((qa - ref_igm(p.a, P)) ** 2)
    carts = 0.5 * p.m_a * jnp.sum(dqa**2)
    return carts + spring + ref_link_energy(p, P, dP, p.m + dm, p.m1 - p.m_a, p.m2 - p.m_a)


def ref_stribeck(p, v):
    return p.Gfc + (p.Gfs - p.Gfc) * jnp.exp(-((v / p.vs) ** 2))


# --------------------------------------------------------------------------------------
# Integration helper
# --------------------------------------------------------------------------------------


@eqx.filter_jit
def integrate(plant, force, y0, T, n_save=41, solver=None):
    """diffrax on plant.vector_field under a constant force; saves n_save points on [0, T]."""
    term = diffrax.ODETerm(lambda t, y, args: plant.vector_field(y, force))
    ts = jnp.linspace(0.0, T, n_save)
    sol = diffrax.diffeqsolve(
        term, diffrax.Dopri8() if solver is None else solver, 0.0, T, 1e-4, y0,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-12),
        max_steps=200_000, throw=False,
    )
    return ts, sol.ys, sol.result == diffrax.RESULTS.successful


def _np(x):
    return np.array(x, dtype=float)  # a writable copy


# --------------------------------------------------------------------------------------
# Energy
# --------------------------------------------------------------------------------------


def test_energy_methods_match_reference():
    """plant.energy (elastic) equals the energy written here from MODEL.md."""
    rng = np.random.default_rng(0)
    for dm in PAYLOADS:
        plant = bj.ElasticPlant(PARAMS, dm)
        for P0 in POSES:
            x = _np(plant.rest_state(jnp.asarray(P0)))
            x = x + np.concatenate([rng.normal(0, 2e-3, 2), np.zeros(2), rng.normal(0, 0.05, 4)])
            x = jnp.asarray(x)
            assert float(plant.energy(x)) == pytest.approx(
                float(ref_elastic_energy(PARAMS, dm, x)), rel=1e-12, abs=1e-15)


def test_passive_elastic_plant_conserves_energy():
    """No force, no damping (b = b_t = 0), no friction, no gravity: E constant over 2 s."""
    params = PARAMS.replace(b=0.0, b_t=0.0)
    plant = bj.ElasticPlant(params, 0.3, friction="none", gravity=False)
    x0 = _np(plant.rest_state(jnp.array([0.0, 0.04])))
    assert np.allclose(x0[0:2], _np(ref_igm(params.a, jnp.array([0.0, 0.04]))))  # g = 0: no sag
    x0[0:2] += [0.002, -0.003]  # displaced springs
    x0[4:8] = [0.02, -0.01, -0.01, 0.0]  # cart and platform velocities
    x0 = jnp.asarray(x0)
    ts, ys, ok = integrate(plant, jnp.zeros(2), x0, 2.0)
    assert bool(ok)
    assert int(jnp.max(jax.vmap(plant.failure_flags)(ys))) == 0
    E = _np(jax.vmap(plant.energy)(ys))
    # the motion is not trivial: energy sloshes between springs and kinetic energy
    spring = _np(jax.vmap(lambda y: 0.5 * params.k_t * jnp.sum((y[0:2] - ref_igm(params.a, y[2:4])) ** 2))(ys))
    assert spring.max() - spring.min() > 0.3 * E[0]
    drift = np.max(np.abs(E / E[0] - 1.0))
    assert drift <= 1e-6, drift
    # and gravity = False really removed the potential (same state, g replaced by 0)
    assert plant.params.g == 0.0


def test_elastic_power_balance_with_damping_friction_gravity():
    """dE/dt = Gamma . dq_a - b |dq_a|^2 - b_t |dq_a - dq|^2 - Gamma_f . dq_a (smooth friction)."""
    rng = np.random.default_rng(1)
    for dm in (0.0, 0.816):
        plant = bj.ElasticPlant(PARAMS, dm, friction="smooth")
        for P0 in POSES:
            x = _np(plant.rest_state(jnp.asarray(P0)))
            x = jnp.asarray(x + np.concatenate([rng.normal(0, 2e-3, 4), rng.normal(0, 0.05, 4)]))
            F = jnp.asarray(rng.normal(0, 3.0, 2))
            f = plant.vector_field(x, F)
            dE = jax.jvp(lambda s: ref_elastic_energy(PARAMS, dm, s), (x,), (f,))[1]
            qa, P, dqa, dP = x[0:2], x[2:4], x[4:6], x[6:8]
            dq = ref_J(PARAMS.a, P) @ dP
            gf = ref_stribeck(PARAMS, dqa) * jnp.tanh(dqa / PARAMS.v_eps)
            power = (F @ dqa - PARAMS.b * dqa @ dqa - PARAMS.b_t * (dqa - dq) @ (dqa - dq)
                     - gf @ dqa)
            scale = float(jnp.abs(F @ dqa) + jnp.abs(gf @ dqa) + 1e-3)
            assert float(dE) == pytest.approx(float(power), abs=1e-10 * scale)


@pytest.mark.parametrize("dm", [0.0, 0.816])
def test_rigid_power_balance(dm):
    """d/dt (T + V) = Gamma . dq, dq = J dP, at random states and forces (gravity on)."""
    plant = bj.RigidPlant(PARAMS, dm)
    rng = np.random.default_rng(2)
    for P0 in POSES:
        x = jnp.asarray(np.concatenate([P0, rng.normal(0, 0.3, 2)]))
        F = jnp.asarray(rng.normal(0, 5.0, 2))
        f = plant.vector_field(x, F)
        dE = jax.jvp(lambda s: ref_rigid_energy(PARAMS, dm, s), (x,), (f,))[1]
        power = F @ (ref_J(PARAMS.a, x[:2]) @ x[2:])
        assert float(dE) == pytest.approx(float(power), rel=1e-10, abs=1e-13)


def test_rigid_energy_balance_integrated():
    """Under a constant force, E(t) - E(0) = Gamma . (q(t) - q(0)) (work of the actuators)."""
    dm = 0.3
    plant = bj.RigidPlant(PARAMS, dm)
    P0 = jnp.array([0.0, 0.04])
    # (a constant force does not hold y stably, so keep it short: y goes 0.040 -> 0.045)
    F = plant.holding_force(P0) + jnp.array([0.1, 0.05])
    x0 = jnp.concatenate([P0, jnp.array([0.05, 0.01])])
    ts, ys, ok = integrate(plant, F, x0, 0.2)
    assert bool(ok)
    assert int(jnp.max(jax.vmap(plant.failure_flags)(ys))) == 0
    E = _np(jax.vmap(lambda s: ref_rigid_energy(PARAMS, dm, s))(ys))
    q = jax.vmap(lambda s: ref_igm(PARAMS.a, s[:2]))(ys)
    work = _np((q - q[0]) @ F)
    assert np.max(np.abs(work)) > 1e-3  # the force does real work
    np.testing.assert_allclose(E - E[0], work, rtol=0, atol=1e-9 * np.max(np.abs(work)))


# --------------------------------------------------------------------------------------
# Static equilibrium
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("dm", PAYLOADS)
@pytest.mark.parametrize("P0", POSES)
def test_rest_state_is_static_equilibrium(P0, dm):
    P0 = jnp.asarray(P0)
    p_grav = float(ref_gravity_p(PARAMS, P0[1], PARAMS.m + dm))
    rigid = bj.RigidPlant(PARAMS, dm)
    x = rigid.rest_state(P0)
    np.testing.assert_array_equal(_np(x), np.concatenate([_np(P0), np.zeros(2)]))
    F = rigid.holding_force(P0)
    np.testing.assert_allclose(_np(F), [p_grav, -p_grav], rtol=1e-13)
    np.testing.assert_allclose(_np(rigid.vector_field(x, F)), 0.0, atol=1e-12)
    for friction in ("smooth", "exact", "none"):
        plant = bj.ElasticPlant(PARAMS, dm, friction=friction)
        x = plant.rest_state(P0)
        F = plant.holding_force(P0)
        # the springs carry the gravity load: q_a = IGM(P0) + Gamma / k_t
        np.testing.assert_allclose(_np(F), [p_grav, -p_grav], rtol=1e-13)
        sag = np.array([p_grav, -p_grav]) / float(PARAMS.k_t)
        np.testing.assert_allclose(_np(x[0:2]), _np(ref_igm(PARAMS.a, P0)) + sag, rtol=0,
                                   atol=1e-15)
        np.testing.assert_array_equal(_np(x[2:4]), _np(P0))
        np.testing.assert_array_equal(_np(x[4:]), 0.0)
        np.testing.assert_allclose(_np(plant.vector_field(x, F)), 0.0, atol=1e-12)


# The constant-force rest state is statically unstable in y (bj.modes: the "rigid" y
# eigenvalue of the stiffness is negative, because a constant force does not hold a pose
# whose mechanical advantage changes; -75 rad^2/s^2 at (0, 0.04), -350 at (-0.04, 0.025)
# with dm = 0.3). The roundoff residual of the rest state (~1e-15 m/s^2) then grows as
# exp(sqrt(-w2) t): the integration stays put to 1e-5 m where that growth over 2 s is
# moderate (below), but e.g. at (-0.04, 0.025) with dm = 0.816 the frictionless plant
# leaves the pose within 2 s. That is the physics of a constant force, not an error of
# the rest state, which test_rest_state_is_static_equilibrium checks to 1e-12.
STAY_CASES = [((0.0, 0.04), 0.0), ((0.0, 0.04), 0.3), ((0.03, 0.06), 0.0), ((0.03, 0.06), 0.816),
              ((-0.04, 0.025), 0.0)]


@pytest.mark.parametrize("P0,dm", STAY_CASES)
def test_rest_state_stays_put(P0, dm):
    P0 = jnp.asarray(P0)
    # The rigid plant's rest residual is zero in eager arithmetic; in the compiled field it
    # is rounding-level and depends on the CPU: 3e-19 to 3e-16 m/s^2 on an AVX2 machine
    # (the exact-zero version of this test passed on the AVX-512 one of earlier runs;
    # BENCHMARKS.md, log row 77). At (0.03, 0.06) with dm = 0.816 that residual grows to
    # 2e-9 m and 2e-8 m/s over 2 s; the bounds leave a margin of 50 over that.
    for d in (dm, 0.816):
        rigid = bj.RigidPlant(PARAMS, d)
        x = rigid.rest_state(P0)
        _, ys, ok = integrate(rigid, rigid.holding_force(P0), x, 2.0, n_save=5)
        assert bool(ok)
        dev = np.abs(_np(ys) - _np(x))
        assert dev[:, :2].max() < 1e-7, (d, dev[:, :2].max())
        assert dev[:, 2:].max() < 1e-6, (d, dev[:, 2:].max())
    frictions = ("smooth", "exact") if P0[1] < 0.03 else ("smooth", "exact", "none")
    for friction in frictions:
        plant = bj.ElasticPlant(PARAMS, dm, friction=friction)
        x = plant.rest_state(P0)
        _, ys, ok = integrate(plant, plant.holding_force(P0), x, 2.0, n_save=5)
        assert bool(ok)
        dev = np.abs(_np(ys) - _np(x))
        assert dev[:, :4].max() < 1e-5, (friction, dev[:, :4].max())
        assert dev[:, 4:].max() < 1e-4, (friction, dev[:, 4:].max())


# --------------------------------------------------------------------------------------
# Friction
# --------------------------------------------------------------------------------------


def _cart_plant_field(law):
    """One actuator cart alone on its rail: m_a dv/dt = F - b v - Gamma_f(v, F - b v)."""
    p = PARAMS

    def field(t, y, F):
        v = y[1]
        applied = F - p.b * v
        return jnp.stack([v, (applied - law(p, v, applied)) / p.m_a])

    return field


@eqx.filter_jit
def _cart(F, y0, T, law=exact_friction):
    ts = jnp.linspace(0.0, T, 51)
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_cart_plant_field(law)), diffrax.Dopri8(), 0.0, T, 1e-4, y0, args=F,
        saveat=diffrax.SaveAt(ts=ts),
        stepsize_controller=diffrax.PIDController(rtol=1e-10, atol=1e-12),
        max_steps=200_000, throw=False,
    )
    return ts, sol.ys, sol.result == diffrax.RESULTS.successful


def test_exact_friction_single_cart_stick_and_slip():
    Gfs, Gfc = float(PARAMS.Gfs), float(PARAMS.Gfc)
    assert Gfc < Gfs
    # (a) At rest, pushed below the breakaway force: it does not move at all.
    _, ys, ok = _cart(jnp.asarray(0.9 * Gfs), jnp.zeros(2), 0.5)
    assert bool(ok)
    assert np.max(np.abs(_np(ys))) < 1e-12
    # (b) Sliding, pushed below the Coulomb force: it decelerates, sticks and stays stuck.
    ts, ys, ok = _cart(jnp.asarray(0.5 * Gfc), jnp.array([0.0, 0.05]), 1.0)
    assert bool(ok)
    v = _np(ys[:, 1])
    x = _np(ys[:, 0])
    stop = np.argmax(np.abs(v) < V_STICK)
    assert 0 < stop < len(ts) - 10
    assert np.all(np.abs(v[stop:]) < V_STICK)
    assert np.abs(v[-1]) < 1e-9
    # deceleration by Gfc - F: the stopping distance is about v0^2 m_a / (2 (Gfc - F)) (slip law)
    assert x[-1] == pytest.approx(0.05**2 * float(PARAMS.m_a) / (2 * (Gfc - 0.5 * Gfc)), rel=0.1)
    np.testing.assert_allclose(x[stop + 2:], x[-1], atol=1e-8)
    # (c) At rest, pushed above the breakaway force: it breaks loose and keeps sliding.
    ts, ys, ok = _cart(jnp.asarray(1.2 * Gfs), jnp.zeros(2), 0.5)
    assert bool(ok)
    assert _np(ys[-1, 1]) > 0.1 and _np(ys[-1, 0]) > 0.02


def test_exact_friction_holds_elastic_cart_below_breakaway():
    """In the elastic plant: an extra push below Gfs on a resting cart is held by friction."""
    P0 = jnp.array([0.0, 0.04])
    plant = bj.ElasticPlant(PARAMS, 0.0, friction="exact")
    x = plant.rest_state(P0)
    H = plant.holding_force(P0)
    Gfs = float(PARAMS.Gfs)
    push = jnp.array([0.7 * Gfs, -0.5 * Gfs])
    # pointwise: at rest the stick branch cancels the push exactly
    np.testing.assert_allclose(_np(plant.vector_field(x, H + push)), 0.0, atol=1e-12)
    # a residual velocity inside the stick band decays to zero and the carts stay
    x1 = x.at[4].set(0.5 * V_STICK)
    _, ys, ok = integrate(plant, H + push, x1, 0.5, n_save=11)
    assert bool(ok)
    assert np.max(np.abs(_np(ys[-1, 4:6]))) < 1e-9
    assert np.max(np.abs(_np(ys[:, 0:2] - x[0:2]))) < 1e-6  # at most v tau_stick = 5e-8 m + spring
    # above the breakaway force the cart slips: (push - Gfs) / m_a at once, then it moves
    big = jnp.array([1.5 * Gfs, 0.0])
    acc = _np(plant.vector_field(x, H + big))
    assert acc[4] == pytest.approx((1.5 * Gfs - Gfs) / float(PARAMS.m_a), rel=1e-9)
    assert abs(acc[5]) < 1e-12
    _, ys, ok = integrate(plant, H + big, x, 0.3, n_save=31)
    assert bool(ok)
    assert np.max(np.abs(_np(ys[:, 4]))) > 10 * V_STICK
    assert np.max(np.abs(_np(ys[:, 0] - x[0]))) > 1e-4


def test_smooth_friction_is_tanh_stribeck_and_tends_to_exact():
    p = PARAMS
    v = jnp.concatenate([-jnp.logspace(-6, -0.5, 40), jnp.zeros(1), jnp.logspace(-6, -0.5, 40)])
    applied = jnp.full_like(v, 0.1)
    smooth = _np(smooth_friction(p, v, applied))
    np.testing.assert_allclose(smooth, _np(ref_stribeck(p, v) * jnp.tanh(v / p.v_eps)),
                               rtol=1e-14, atol=1e-16)
    assert smooth[40] == 0.0  # zero at rest: no static holding force in the smooth law
    np.testing.assert_allclose(smooth[:40], -smooth[41:], rtol=1e-14)  # odd
    assert np.all(np.abs(smooth) <= float(p.Gfs) + 1e-15)
    slip = np.abs(_np(v)) >= V_STICK
    exact = _np(exact_friction(p, v, applied))
    # far from zero (|v| >> v_eps) the tanh is 1: smooth = exact slip law
    far = np.abs(_np(v)) > 20 * float(p.v_eps)
    np.testing.assert_allclose(smooth[far], exact[far], rtol=1e-15)
    # and as v_eps -> 0 the smooth law tends to the exact one on the whole slip branch
    errs = []
    for v_eps in (1e-4, 1e-5, 1e-6, 1e-8):
        s = _np(smooth_friction(p.replace(v_eps=v_eps), v, applied))
        errs.append(np.max(np.abs(s[slip] - exact[slip])))
    assert errs[-1] < 1e-14
    assert all(b <= a for a, b in zip(errs, errs[1:]))
    # the same limit through the plant's vector field, for a slipping cart
    plant_s = bj.ElasticPlant(p.replace(v_eps=1e-9), 0.0, friction="smooth")
    plant_e = bj.ElasticPlant(p, 0.0, friction="exact")
    x = plant_s.rest_state(jnp.array([0.0, 0.04])).at[4:6].set(jnp.array([3e-3, -0.02]))
    F = jnp.array([1.0, -0.5])
    np.testing.assert_allclose(_np(plant_s.vector_field(x, F)), _np(plant_e.vector_field(x, F)),
                               rtol=1e-13, atol=1e-13)


# --------------------------------------------------------------------------------------
# Measurement
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("dm", [0.0, 0.3])
@pytest.mark.parametrize("P0", [(0.0, 0.04), (-0.04, 0.025), (0.02, 0.05)])
def test_motor_measurement_sees_sag_through_dgm(P0, dm):
    a, k_t = PARAMS.a, float(PARAMS.k_t)
    P0 = jnp.asarray(P0)
    motor = bj.ElasticPlant(PARAMS, dm, measurement="motor")
    link = bj.ElasticPlant(PARAMS, dm, measurement="link")
    x = motor.rest_state(P0)
    np.testing.assert_array_equal(_np(link.rest_state(P0)), _np(x))
    # expected: carts displaced by the gravity load over k_t, read through the DGM
    p_grav = float(ref_gravity_p(PARAMS, P0[1], PARAMS.m + dm))
    C = float(ref_C(a, P0[1]))
    C_hat = C - p_grav / k_t
    P_hat = np.array([float(P0[0]), math.sqrt(float(a) ** 2 - C_hat**2)])
    m = motor.measure(x)
    np.testing.assert_allclose(_np(m.P), P_hat, rtol=1e-12)
    np.testing.assert_allclose(_np(m.P), _np(ref_dgm(a, x[0:2])), rtol=1e-12)
    np.testing.assert_allclose(_np(m.q), _np(x[0:2]), rtol=0, atol=0)
    np.testing.assert_allclose(_np(m.dP), 0.0, atol=1e-15)
    # the sag is invisible to the controller: it reads the pose several mm too high
    assert _np(m.P)[1] - float(P0[1]) > 2e-3
    assert _np(m.P)[0] == pytest.approx(float(P0[0]), abs=1e-15)
    # link measurement: the true pose
    ml = link.measure(x)
    np.testing.assert_array_equal(_np(ml.P), _np(P0))
    np.testing.assert_allclose(_np(ml.q), _np(ref_igm(a, P0)), rtol=1e-14)
    np.testing.assert_allclose(_np(ml.dP), 0.0, atol=0)


def test_measurement_velocities():
    a = PARAMS.a
    rng = np.random.default_rng(5)
    motor = bj.ElasticPlant(PARAMS, 0.0, measurement="motor")
    link = bj.ElasticPlant(PARAMS, 0.0, measurement="link")
    x = _np(motor.rest_state(jnp.array([0.01, 0.035])))
    x[0:2] += rng.normal(0, 1e-3, 2)
    x[2:4] += rng.normal(0, 1e-3, 2)
    x[4:8] = rng.normal(0, 0.1, 4)
    x = jnp.asarray(x)
    m = motor.measure(x)
    P_hat = ref_dgm(a, x[0:2])
    np.testing.assert_allclose(_np(m.P), _np(P_hat), rtol=1e-13)
    # dP_hat = J(P_hat)^-1 dq_a
    np.testing.assert_allclose(_np(ref_J(a, P_hat) @ m.dP), _np(x[4:6]), rtol=1e-11)
    np.testing.assert_allclose(_np(m.dq), _np(x[4:6]), rtol=0)
    ml = link.measure(x)
    np.testing.assert_array_equal(_np(ml.P), _np(x[2:4]))
    np.testing.assert_array_equal(_np(ml.dP), _np(x[6:8]))
    np.testing.assert_allclose(_np(ml.dq), _np(ref_J(a, x[2:4]) @ x[6:8]), rtol=1e-13)
    # the rigid plant measures ideally
    r = bj.RigidPlant(PARAMS).measure(x[2:6])
    np.testing.assert_array_equal(_np(r.P), _np(x[2:4]))
    np.testing.assert_allclose(_np(r.q), _np(ref_igm(a, x[2:4])), rtol=1e-14)


# --------------------------------------------------------------------------------------
# Failure flags
# --------------------------------------------------------------------------------------


def _elastic_state(P, qa=None):
    P = jnp.asarray(P, dtype=float)
    qa = ref_igm(PARAMS.a, P) if qa is None else jnp.asarray(qa, dtype=float)
    return jnp.concatenate([qa, P, jnp.zeros(4)])


def _rigid_state(P):
    return jnp.concatenate([jnp.asarray(P, dtype=float), jnp.zeros(2)])


def test_failure_flags_inside_are_zero():
    elastic = bj.ElasticPlant(PARAMS, 0.3)
    rigid = bj.RigidPlant(PARAMS, 0.3)
    eps = 1e-6
    inside = POSES + [(0.0, float(PARAMS.y_min) + eps), (0.0, float(PARAMS.a - PARAMS.y_margin) - eps)]
    for P in inside:
        assert int(rigid.failure_flags(_rigid_state(P))) == 0, P
        assert int(elastic.failure_flags(_elastic_state(P))) == 0, P
    for P in POSES:  # (near y_min the rest state's sag would put the carts off the stroke)
        assert int(elastic.failure_flags(elastic.rest_state(jnp.asarray(P)))) == 0, P
    # carts just inside the stroke
    s = float(PARAMS.stroke)
    assert int(elastic.failure_flags(_elastic_state((0.0, 0.04), (-s + eps, s - eps)))) == 0


def test_failure_flags_outside():
    elastic = bj.ElasticPlant(PARAMS)
    rigid = bj.RigidPlant(PARAMS)
    eps = 1e-6
    y_min, y_top, s = float(PARAMS.y_min), float(PARAMS.a - PARAMS.y_margin), float(PARAMS.stroke)
    for plant, state in ((rigid, _rigid_state), (elastic, _elastic_state)):
        assert bj.failure_reason(plant.failure_flags(state((0.0, y_min - eps)))) == "low_singularity"
        assert bj.failure_reason(plant.failure_flags(state((0.01, y_min)))) == "low_singularity"
        assert bj.failure_reason(plant.failure_flags(state((0.0, y_top + eps)))) == "high_singularity"
    # stroke: the rigid plant's carts follow the IGM; the elastic plant's are free
    assert bj.failure_reason(rigid.failure_flags(_rigid_state((0.19, 0.03)))) == "stroke"
    assert bj.failure_reason(elastic.failure_flags(_elastic_state((0.0, 0.04), (-s - eps, 0.05)))) == "stroke"
    assert bj.failure_reason(elastic.failure_flags(_elastic_state((0.0, 0.04), (-0.05, s + eps)))) == "stroke"
    # non-finite states (a NaN or inf anywhere, positions or velocities)
    for plant, n in ((rigid, 4), (elastic, 8)):
        good = _rigid_state((0.0, 0.04)) if n == 4 else _elastic_state((0.0, 0.04))
        for k in range(n):
            for bad in (jnp.nan, jnp.inf):
                code = int(plant.failure_flags(good.at[k].set(bad)))
                assert code != 0 and "nonfinite" in bj.failure_reason(code), (k, bad, code)
    # jit- and vmap-friendly
    batch = jnp.stack([_elastic_state((0.0, 0.04)), _elastic_state((0.0, y_min - eps)),
                       _elastic_state((0.0, 0.04)).at[3].set(jnp.nan)])
    codes = _np(jax.jit(jax.vmap(elastic.failure_flags))(batch))
    assert codes[0] == 0 and codes[1] != 0 and codes[2] != 0


@pytest.mark.parametrize("kind, measurement, friction", [("elastic", "link", "smooth"),
                                                         ("elastic", "motor", "none"),
                                                         ("rigid", "link", "smooth")])
def test_plants_at_payloads_are_the_stacked_plants(kind, measurement, friction):
    # make_plants builds a batch on the host by putting the payloads into one plant: it
    # must be, leaf for leaf and bit for bit, the plants make_plant gives stacked
    dms = [0.0, 0.3, 0.816, 0.3, 2.0]
    batch = bj.plants.make_plants(PARAMS, kind, dms, measurement=measurement, friction=friction)
    one_by_one = bj.stack([bj.plants.make_plant(PARAMS, kind, d, measurement=measurement, friction=friction)
                           for d in dms])
    got, want = jax.tree.leaves(batch), jax.tree.leaves(one_by_one)
    assert jax.tree.structure(batch) == jax.tree.structure(one_by_one)
    assert all(np.array_equal(np.asarray(a), np.asarray(b)) and np.shape(a) == np.shape(b)
               and np.asarray(a).dtype == np.asarray(b).dtype
               for a, b in zip(got, want))
    with pytest.raises(bj.ParameterError, match="-0.1"):
        bj.plants.make_plants(PARAMS, kind, [0.0, -0.1])
