"""Controllers: pole placement, gain parsing and checks, switching laws, and the laws
themselves on the rigid and the elastic plant."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj

P0 = np.array([-0.04, 0.025])  # start of T1
OMEGA = 10.0
NAMES = tuple(bj.PAPER_CONTROLLERS)  # the new laws: tests/test_elastic_control.py
DM = 0.816


@pytest.fixture(scope="module")
def params():
    return bj.paper_params()


def _gains(name, params, omega=OMEGA):
    ctrl = bj.make_controller(name, params)
    return ctrl, ctrl.default_gains(omega, P0)


def test_controller_names():
    assert set(NAMES) == {"pid-joint", "pid-op", "ctc", "smc", "smc-bs"}
    assert set(bj.CONTROLLERS) == set(NAMES) | set(bj.ELASTIC_CONTROLLERS)
    assert set(bj.ELASTIC_CONTROLLERS) == {"composite", "cascade"}
    for name, cls in bj.CONTROLLERS.items():
        assert cls.name == name
        assert bj.controller_class(name) is cls
    assert bj.DEFAULT_OMEGA == 10.0


# --------------------------------------------------------------------------------------
# Pole placement
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_default_gains_place_poles_at_minus_omega(params, name):
    ctrl, g = _gains(name, params)
    assert isinstance(g, ctrl.gains_type)
    poles = np.asarray(ctrl.poles(g, P0))
    assert poles.shape[0] == 2
    if name == "smc-bs":
        # The pair of s^2 + (K + beta) s + (K beta + 1), K = beta = sqrt(omega^2 - 1).
        assert poles.shape == (2, 2)
        np.testing.assert_allclose(np.abs(poles), OMEGA, rtol=1e-12)
        np.testing.assert_allclose(poles.real, -math.sqrt(99.0), rtol=1e-12)
        np.testing.assert_allclose(np.abs(poles.imag), 1.0, rtol=1e-9)
    else:
        expected = 2 if name == "smc" else 3  # double / triple real pole
        assert poles.shape == (2, expected)
        # A triple root is found to about eps^(1/3) by np.roots.
        np.testing.assert_allclose(poles, -OMEGA, atol=1e-3)
        np.testing.assert_allclose(np.prod(-poles, axis=1).real, OMEGA**expected, rtol=1e-10)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("omega", [5.0, 14.5])
def test_poles_follow_omega(params, name, omega):
    ctrl, g = _gains(name, params, omega)
    poles = np.asarray(ctrl.poles(g, P0))
    if name == "smc-bs":
        np.testing.assert_allclose(np.abs(poles), omega, rtol=1e-12)
    else:
        np.testing.assert_allclose(poles, -omega, atol=1e-3 * omega)


def test_ctc_and_sliding_mode_gain_formulas(params):
    _, g = _gains("ctc", params)
    np.testing.assert_allclose(np.asarray(g.kp), 300.0)
    np.testing.assert_allclose(np.asarray(g.kd), 30.0)
    np.testing.assert_allclose(np.asarray(g.ki), 1000.0)
    _, g = _gains("smc", params)
    np.testing.assert_allclose(np.asarray(g.lam), 10.0)
    np.testing.assert_allclose(np.asarray(g.k), 10.0)
    assert np.all(np.asarray(g.eta) > 0) and np.all(np.asarray(g.eps) > 0)
    _, g = _gains("smc-bs", params)
    np.testing.assert_allclose(np.asarray(g.k), math.sqrt(99.0), rtol=1e-15)
    np.testing.assert_allclose(np.asarray(g.beta), math.sqrt(99.0), rtol=1e-15)
    assert np.all(np.asarray(g.gamma) > 0) and np.all(np.asarray(g.eps) > 0)


@pytest.mark.parametrize("name, inertia", [("pid-joint", bj.joint_inertia), ("pid-op", bj.operational_inertia)])
def test_pid_gains_use_effective_mass(params, name, inertia):
    _, g = _gains(name, params)
    m_eq = np.diag(np.asarray(inertia(params, jnp.asarray(P0))))
    assert np.all(m_eq > 0)
    np.testing.assert_allclose(np.asarray(g.gd), 3 * OMEGA * m_eq, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g.gp), 3 * OMEGA**2 * m_eq, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(g.gi), OMEGA**3 * m_eq, rtol=1e-12)
    for i in range(2):
        roots = np.roots([m_eq[i], float(g.gd[i]), float(g.gp[i]), float(g.gi[i])])
        np.testing.assert_allclose(roots, -OMEGA, atol=1e-3)


def test_smc_bs_needs_omega_above_one(params):
    ctrl = bj.make_controller("smc-bs", params)
    with pytest.raises(bj.GainError, match="omega"):
        ctrl.default_gains(1.0, P0)


def _closed_loop_jacobian(ctrl, gains, params, P):
    """Jacobian of the rigid plant (model = plant, dm = 0) in closed loop at rest at P."""
    plant = bj.RigidPlant(params, 0.0)
    ref = bj.Hold(P)(0.0)
    n = ctrl.n_state

    def f(x):
        state, z = x[:4], x[4:]
        force, dz = ctrl.force(gains, plant.measure(state), ref, z)
        return jnp.concatenate([plant.vector_field(state, force), jnp.reshape(dz, (n,))])

    x0 = jnp.concatenate([jnp.asarray(P, dtype=float), jnp.zeros(2 + n)])
    assert float(jnp.max(jnp.abs(jax.jit(f)(x0)))) < 1e-9  # at rest on the reference
    return np.asarray(jax.jit(jax.jacfwd(f))(x0))


@pytest.mark.parametrize("name", ["ctc", "smc", "smc-bs"])
def test_model_based_closed_loop_poles(params, name):
    # With the exact sign (zero derivative off the switching surface) the linearised
    # closed loop of a model-based law on its own model has exactly the design poles.
    ctrl = bj.make_controller(name, params, sign="exact")
    g = ctrl.default_gains(OMEGA, P0)
    eig = np.linalg.eigvals(_closed_loop_jacobian(ctrl, g, params, jnp.asarray(P0)))
    design = np.asarray(ctrl.poles(g, P0)).ravel()
    assert eig.size == design.size
    if name == "smc-bs":
        np.testing.assert_allclose(np.abs(eig), OMEGA, rtol=1e-8)
        np.testing.assert_allclose(np.sort(eig.real), -math.sqrt(99.0), rtol=1e-8)
    else:
        np.testing.assert_allclose(eig.real, -OMEGA, atol=1e-2)
        np.testing.assert_allclose(np.abs(eig.imag), 0.0, atol=1e-2)


def test_smc_bs_tanh_boundary_layer_adds_gain(params):
    # With tanh(S/eps) the linear part has beta + gamma/eps in place of beta.
    ctrl = bj.make_controller("smc-bs", params, sign="tanh")
    g = ctrl.default_gains(OMEGA, P0)
    eig = np.linalg.eigvals(_closed_loop_jacobian(ctrl, g, params, jnp.asarray(P0)))
    K = float(g.k[0])
    beta = float(g.beta[0] + g.gamma[0] / g.eps[0])
    expected = np.roots([1.0, K + beta, K * beta + 1.0])
    np.testing.assert_allclose(np.sort(eig.real), np.sort(np.repeat(expected.real, 2)), rtol=1e-8)


# --------------------------------------------------------------------------------------
# Gains from mappings and their errors
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", NAMES)
def test_gains_from_mapping_scalars_and_lists(params, name):
    _, g = _gains(name, params)
    cls = type(g)
    keys = cls.KEYS
    assert tuple(g.as_dict()) == keys
    first, second = keys[0], keys[1]
    new = cls.from_mapping({first: 5.0, second: [1.0, 2.5]}, base=g)
    assert isinstance(new, cls)
    np.testing.assert_array_equal(np.asarray(getattr(new, first)), [5.0, 5.0])
    np.testing.assert_array_equal(np.asarray(getattr(new, second)), [1.0, 2.5])
    for k in keys[2:]:
        np.testing.assert_array_equal(np.asarray(getattr(new, k)), np.asarray(getattr(g, k)))
    # Ints, tuples and numpy arrays are numbers too.
    new = cls.from_mapping({first: 3, second: (1, 2)}, base=g)
    np.testing.assert_array_equal(np.asarray(getattr(new, second)), [1.0, 2.0])
    new = cls.from_mapping({first: np.array([0.5, 0.25])}, base=g)
    np.testing.assert_array_equal(np.asarray(getattr(new, first)), [0.5, 0.25])
    # The round trip through a dict.
    again = cls.from_mapping(g.as_dict())
    for k in keys:
        np.testing.assert_array_equal(np.asarray(getattr(again, k)), np.asarray(getattr(g, k)))
    assert g.check() is g


@pytest.mark.parametrize("name", NAMES)
def test_gains_from_mapping_missing_key_without_base(params, name):
    _, g = _gains(name, params)
    cls = type(g)
    with pytest.raises(bj.GainError) as err:
        cls.from_mapping({cls.KEYS[0]: 1.0})
    msg = str(err.value)
    assert cls.KEYS[1] in msg
    for k in cls.KEYS:
        assert k in msg


BAD = [
    ("negative", -1.0),
    ("negative-axis", [1.0, -0.5]),
    ("nan", float("nan")),
    ("nan-axis", [1.0, float("nan")]),
    ("inf", float("inf")),
    ("string", "fast"),
    ("none", None),
    ("too-long", [1.0, 2.0, 3.0]),
    ("too-short", [1.0]),
    ("nested", [[1.0, 2.0]]),
    ("empty", []),
]


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("label, value", BAD, ids=[b[0] for b in BAD])
def test_bad_gain_values_raise(params, name, label, value):
    _, g = _gains(name, params)
    cls = type(g)
    for key in cls.KEYS:
        with pytest.raises(bj.GainError) as err:
            cls.from_mapping({key: value}, base=g, source="my.toml")
        msg = str(err.value)
        assert f"gain {key} " in msg, msg
        assert "my.toml" in msg


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("key", ["Kp", "foo", "omega"])
def test_unknown_gain_key_raises_and_lists_allowed(params, name, key):
    _, g = _gains(name, params)
    cls = type(g)
    with pytest.raises(bj.GainError) as err:
        cls.from_mapping({key: 1.0, cls.KEYS[0]: 2.0}, base=g)
    msg = str(err.value)
    assert key in msg and "allowed" in msg
    for k in cls.KEYS:
        assert k in msg


def test_gains_from_non_mapping_raises(params):
    _, g = _gains("ctc", params)
    with pytest.raises(bj.GainError):
        bj.CTCGains.from_mapping([1.0, 2.0, 3.0], base=g)  # type: ignore[arg-type]


@pytest.mark.parametrize("cls", [bj.SMCGains, bj.SMCBSGains])
def test_zero_boundary_layer_is_refused(params, cls):
    name = "smc" if cls is bj.SMCGains else "smc-bs"
    _, g = _gains(name, params)
    with pytest.raises(bj.GainError, match="eps"):
        cls.from_mapping({"eps": 0.0}, base=g)
    # Zero switching gain is allowed (the plain linear law).
    key = "eta" if cls is bj.SMCGains else "gamma"
    new = cls.from_mapping({key: 0.0}, base=g)
    np.testing.assert_array_equal(np.asarray(getattr(new, key)), 0.0)


def test_gains_check_refuses_negative(params):
    _, g = _gains("ctc", params)
    bad = g.replace(kp=jnp.array([300.0, -1.0]))
    with pytest.raises(bj.GainError, match="kp"):
        bad.check()


def test_check_omega():
    with pytest.raises(bj.GainError) as err:
        bj.check_omega(15.0, 29.0)
    assert "15" in str(err.value) and "14.5" in str(err.value)
    assert bj.check_omega(15.0, 29.0, allow_above=True) == 15.0
    assert bj.check_omega(14.5, 29.0) == 14.5
    assert bj.check_omega(10, 29.0) == 10.0
    for bad in (0.0, -1.0, float("nan"), float("inf"), "ten", None):
        with pytest.raises(bj.GainError):
            bj.check_omega(bad, 29.0, allow_above=True)


@pytest.mark.parametrize("name", ["PID", "pid", "smc_bs", "", "lqr"])
def test_unknown_controller_raises(params, name):
    with pytest.raises(bj.ConfigError) as err:
        bj.make_controller(name, params)
    msg = str(err.value)
    for allowed in NAMES:
        assert allowed in msg
    with pytest.raises(bj.ConfigError):
        bj.controller_class(name)


def test_unknown_sign_mode_raises(params):
    with pytest.raises(bj.ConfigError, match="sign"):
        bj.make_controller("smc-bs", params, sign="signum")
    with pytest.raises(bj.ConfigError):
        bj.SMCBackstepping(params, "smooth")


def test_for_root_solve_smooths_exact_sign(params):
    ctrl = bj.make_controller("smc", params, sign="exact")
    assert ctrl.for_root_solve().sign == "tanh"
    smooth = bj.make_controller("smc", params, sign="sat")
    assert smooth.for_root_solve() is smooth


@pytest.mark.parametrize("name", NAMES)
def test_init_state(params, name):
    ctrl = bj.make_controller(name, params)
    z = ctrl.init_state()
    assert z.shape == (ctrl.n_state,)
    assert np.all(np.asarray(z) == 0.0)
    assert ctrl.n_state == (2 if name in ("pid-joint", "pid-op", "ctc") else 0)


# --------------------------------------------------------------------------------------
# Switching laws and the payload demand
# --------------------------------------------------------------------------------------

S = jnp.array([-0.3, -0.02, 0.0, 0.01, 0.5])


def test_switching_modes():
    eps = 0.05
    np.testing.assert_array_equal(np.asarray(bj.switching(S, eps, "exact")), [-1, -1, 0, 1, 1])
    np.testing.assert_allclose(np.asarray(bj.switching(S, eps, "tanh")), np.tanh(np.asarray(S) / eps),
                               rtol=1e-15)
    np.testing.assert_allclose(np.asarray(bj.switching(S, eps, "sat")), [-1.0, -0.4, 0.0, 0.2, 1.0],
                               rtol=1e-15)
    assert set(bj.SIGN_MODES) == {"exact", "tanh", "sat"}


def test_switching_per_axis_eps_and_bounds():
    eps = jnp.array([0.1, 1.0])
    s = jnp.array([0.05, 0.5])
    np.testing.assert_allclose(np.asarray(bj.switching(s, eps, "sat")), [0.5, 0.5])
    half = np.linspace(0.01, 5.0, 50)
    grid = jnp.asarray(np.concatenate([-half[::-1], [0.0], half]))
    for mode in bj.SIGN_MODES:
        v = np.asarray(bj.switching(grid, 0.1, mode))
        assert np.all(np.abs(v) <= 1.0)
        np.testing.assert_allclose(v, -v[::-1], atol=1e-15)  # odd


def test_switching_smooth_modes_are_differentiable():
    d = jax.grad(lambda s: bj.switching(s, 0.05, "tanh"))(0.0)
    assert float(d) == pytest.approx(20.0)
    d = jax.grad(lambda s: bj.switching(s, 0.05, "sat"))(0.01)
    assert float(d) == pytest.approx(20.0)


def test_switching_unknown_mode():
    with pytest.raises(bj.ConfigError, match="allowed"):
        bj.switching(S, 0.1, "sigmoid")


@pytest.mark.parametrize("P", [P0, (0.0, 0.04), (0.04, 0.06), (0.01, 0.015)])
def test_payload_demand(params, P):
    P = jnp.asarray(P, dtype=float)
    a = np.asarray(bj.payload_demand(params, P, DM))
    Ms = np.asarray(bj.operational_inertia(params, P))
    expected = np.linalg.solve(Ms, [0.0, DM * float(params.g)])
    np.testing.assert_allclose(a, np.abs(expected), rtol=1e-12, atol=1e-14)
    # Equivalently: the acceleration that the payload's extra gravity force (the change of
    # N at rest) would give the nominal model.
    extra = bj.nonlinear_forces(params, P, jnp.zeros(2), DM) - bj.nonlinear_forces(params, P, jnp.zeros(2))
    alt = bj.forward_dynamics(params, P, jnp.zeros(2), bj.nonlinear_forces(params, P, jnp.zeros(2)) + extra)
    np.testing.assert_allclose(a, np.abs(np.asarray(alt)), rtol=1e-10, atol=1e-12)
    assert np.all(np.asarray(bj.payload_demand(params, P, 0.0)) == 0.0)


def test_payload_demand_peak_on_t1_below_default_switching_gain(params):
    xs = np.linspace(-0.04, 0.04, 9)
    peak = max(float(bj.payload_demand(params, (x, 0.025), DM)[1]) for x in xs)
    assert peak == pytest.approx(23.4, abs=0.1)
    assert peak < float(bj.make_controller("smc-bs", params).default_gains(OMEGA, P0).gamma[1])


# --------------------------------------------------------------------------------------
# The laws on both plants
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def on_reference(params):
    ref = bj.paper_trajectory("T1")(0.3)
    plant = bj.RigidPlant(params, 0.0)
    state = jnp.concatenate([ref.P, ref.dP])
    return ref, plant.measure(state)


def test_ctc_on_reference_is_inverse_dynamics(params, on_reference):
    ref, meas = on_reference
    assert np.any(np.abs(np.asarray(ref.dP)) > 0.01) and np.any(np.abs(np.asarray(ref.ddP)) > 0.01)
    ctrl, g = _gains("ctc", params)
    force, dz = ctrl.force(g, meas, ref, ctrl.init_state())
    expected = bj.inverse_dynamics(params, ref.P, ref.dP, ref.ddP)
    np.testing.assert_allclose(np.asarray(force), np.asarray(expected), rtol=1e-13, atol=1e-14)
    np.testing.assert_array_equal(np.asarray(dz), 0.0)


@pytest.mark.parametrize("sign", bj.SIGN_MODES)
@pytest.mark.parametrize("name", ["smc", "smc-bs"])
def test_sliding_mode_on_reference_is_inverse_dynamics(params, on_reference, name, sign):
    ref, meas = on_reference
    ctrl = bj.make_controller(name, params, sign=sign)
    g = ctrl.default_gains(OMEGA, P0)
    force, _ = ctrl.force(g, meas, ref, ctrl.init_state())
    expected = bj.inverse_dynamics(params, ref.P, ref.dP, ref.ddP)
    np.testing.assert_allclose(np.asarray(force), np.asarray(expected), rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("name", ["pid-joint", "pid-op"])
def test_pid_on_reference_gives_integral_term_only(params, on_reference, name):
    ref, meas = on_reference
    ctrl, g = _gains(name, params)
    force, dz = ctrl.force(g, meas, ref, ctrl.init_state())
    np.testing.assert_allclose(np.asarray(force), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(dz), 0.0, atol=1e-15)
    z = jnp.array([0.01, -0.02])
    force, _ = ctrl.force(g, meas, ref, z)
    F = np.asarray(g.gi) * np.asarray(z)
    if name == "pid-joint":
        np.testing.assert_allclose(np.asarray(force), F, rtol=1e-13)
    else:
        np.testing.assert_allclose(np.asarray(force), np.asarray(bj.joint_force(params, ref.P, jnp.asarray(F))),
                                   rtol=1e-13)


def test_ctc_error_response(params, on_reference):
    ref, meas = on_reference
    ctrl, g = _gains("ctc", params)
    e = jnp.array([1e-3, -2e-3])
    off = bj.Measurement(meas.P - e, meas.dP, meas.q, meas.dq)
    force, dz = ctrl.force(g, off, ref, ctrl.init_state())
    lam = ref.ddP + g.kp * e
    expected = bj.inverse_dynamics(params, off.P, off.dP, lam)
    np.testing.assert_allclose(np.asarray(force), np.asarray(expected), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(dz), np.asarray(e), rtol=1e-12)


def _plants(params):
    return {
        "rigid": bj.RigidPlant(params, 0.0),
        "rigid-payload": bj.RigidPlant(params, DM),
        "elastic-link": bj.ElasticPlant(params, 0.0),
        "elastic-motor": bj.ElasticPlant(params, 0.0, measurement="motor"),
        "elastic-exact": bj.ElasticPlant(params, 0.0, friction="exact"),
    }


@pytest.mark.parametrize("name", NAMES)
def test_controllers_run_on_both_plants(params, name):
    ctrl, g = _gains(name, params)
    ref = bj.paper_trajectory("T1")(0.2)

    def closed_loop(plant, x):
        n = plant.state_size
        state, z = x[:n], x[n:]
        force, dz = ctrl.force(g, plant.measure(state), ref, z)
        return jnp.concatenate([plant.vector_field(state, force), jnp.reshape(dz, (ctrl.n_state,))]), force

    for label, plant in _plants(params).items():
        x0 = jnp.concatenate([plant.rest_state(P0), 0.001 * jnp.ones(ctrl.n_state)])
        dx, force = closed_loop(plant, x0)
        if label == "elastic-link":  # and under jit
            dx_jit, _ = jax.jit(closed_loop)(plant, x0)
            np.testing.assert_allclose(np.asarray(dx_jit), np.asarray(dx), rtol=1e-12, atol=1e-12)
        assert force.shape == (2,), label
        assert dx.shape == (plant.state_size + ctrl.n_state,), label
        assert np.all(np.isfinite(np.asarray(dx))), label
        # The force depends on the measurement: a pose error changes it.
        # (index 0 is x or q_a1, index n_pos - 1 is y: seen by every measurement option)
        moved = x0.at[0].add(1e-3).at[plant.n_pos - 1].add(1e-3)
        _, force2 = closed_loop(plant, moved)
        assert not np.allclose(np.asarray(force2), np.asarray(force)), label


def _rk4_track(ctrl, g, params, traj, dt=2e-3, steps=500):
    plant = bj.RigidPlant(params, 0.0)
    n = ctrl.n_state

    def f(t, x):
        state, z = x[:4], x[4:]
        force, dz = ctrl.force(g, plant.measure(state), traj(t), z)
        return jnp.concatenate([plant.vector_field(state, force), jnp.reshape(dz, (n,))])

    def step(x, k):
        t = k * dt
        k1 = f(t, x)
        k2 = f(t + dt / 2, x + dt / 2 * k1)
        k3 = f(t + dt / 2, x + dt / 2 * k2)
        k4 = f(t + dt, x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x, jnp.max(jnp.abs(x[:2] - traj(t + dt).P))

    r0 = traj(0.0)
    x0 = jnp.concatenate([r0.P, r0.dP, jnp.zeros(n)])
    _, err = jax.jit(lambda x: jax.lax.scan(step, x, jnp.arange(steps)))(x0)
    return float(jnp.max(err))


@pytest.mark.parametrize("name", ["ctc", "smc-bs"])
def test_model_based_laws_track_on_rigid_nominal_plant(params, name):
    # MODEL.md: on the rigid plant with dm = 0, ctc started on the trajectory tracks it
    # with errors at solver tolerance (here: a fixed-step RK4 of 2 ms over the move).
    ctrl, g = _gains(name, params)
    err = _rk4_track(ctrl, g, params, bj.paper_trajectory("T1"))
    assert err < 1e-8, err
