"""Reference trajectories: quintic moves, the paper's T1-T4, user paths, workspace checks."""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj

P0 = np.array([-0.03, 0.02])
P1 = np.array([0.04, 0.05])
MOVE = 0.8
HORIZON = 2.0

# MODEL.md's table.
TABLE = {
    "T1": ((-0.04, 0.025), (0.04, 0.025), 1.0),
    "T2": ((-0.04, 0.060), (0.04, 0.060), 1.0),
    "T3": ((-0.04, 0.025), (-0.04, 0.060), 1.0),
    "T4": ((0.04, 0.060), (0.04, 0.025), 1.0),
}

# Times strictly inside the move and strictly inside the hold (away from the kinks of the
# clipped time, where a one-sided derivative would be ambiguous).
MOVE_TIMES = [0.013, 0.1, 0.25, 0.4, 0.55, 0.7, 0.79]
HOLD_TIMES = [0.85, 1.0, 1.5, 1.99]


@pytest.fixture(scope="module")
def params():
    return bj.paper_params()


@pytest.fixture(scope="module")
def quintic():
    return bj.Quintic(P0, P1, MOVE, HORIZON)


# --------------------------------------------------------------------------------------
# Quintic
# --------------------------------------------------------------------------------------


def test_quintic_returns_refsample(quintic):
    r = quintic(0.3)
    assert isinstance(r, bj.RefSample)
    for v in (r.P, r.dP, r.ddP):
        assert v.shape == (2,)
        assert v.dtype == jnp.float64
    assert quintic.horizon == HORIZON
    np.testing.assert_array_equal(np.asarray(quintic.start), P0)


def test_quintic_endpoints_exact(quintic):
    r0, r1 = quintic(0.0), quintic(MOVE)
    np.testing.assert_array_equal(np.asarray(r0.P), P0)
    np.testing.assert_allclose(np.asarray(r1.P), P1, rtol=0, atol=1e-16)
    for r in (r0, r1):
        np.testing.assert_array_equal(np.asarray(r.dP), 0.0)
        np.testing.assert_array_equal(np.asarray(r.ddP), 0.0)


@pytest.mark.parametrize("t", HOLD_TIMES + [HORIZON, 3.0])
def test_quintic_holds_after_move(quintic, t):
    r = quintic(t)
    np.testing.assert_allclose(np.asarray(r.P), P1, rtol=0, atol=1e-16)
    np.testing.assert_array_equal(np.asarray(r.dP), 0.0)
    np.testing.assert_array_equal(np.asarray(r.ddP), 0.0)


def test_quintic_before_start_is_p0(quintic):
    r = quintic(-0.5)
    np.testing.assert_array_equal(np.asarray(r.P), P0)
    np.testing.assert_array_equal(np.asarray(r.dP), 0.0)


def test_quintic_midpoint_is_average(quintic):
    r = quintic(MOVE / 2)
    np.testing.assert_allclose(np.asarray(r.P), 0.5 * (P0 + P1), rtol=1e-15, atol=1e-17)
    # Peak velocity 15/8 of the average, zero acceleration (inflection point).
    np.testing.assert_allclose(np.asarray(r.dP), 1.875 * (P1 - P0) / MOVE, rtol=1e-13)
    np.testing.assert_allclose(np.asarray(r.ddP), 0.0, atol=1e-14)


@jax.jit
def _ad_derivatives(traj, t):
    """(dP/dt, d2P/dt2, d(dP)/dt) of a trajectory by forward-mode AD."""
    pos = lambda s: traj(s).P
    dpos = jax.jacfwd(pos)
    return dpos(t), jax.jacfwd(dpos)(t), jax.jacfwd(lambda s: traj(s).dP)(t)


@pytest.mark.parametrize("t", MOVE_TIMES + HOLD_TIMES)
def test_quintic_derivatives_match_autodiff(quintic, t):
    r = quintic(t)
    d1, d2, dv = (np.asarray(v) for v in _ad_derivatives(quintic, jnp.asarray(t)))
    np.testing.assert_allclose(np.asarray(r.dP), d1, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(r.ddP), d2, rtol=1e-12, atol=1e-14)
    # The returned derivatives are themselves consistent (dP' = ddP).
    np.testing.assert_allclose(np.asarray(r.ddP), dv, rtol=1e-12, atol=1e-14)


def test_quintic_closed_form(quintic):
    # P0 + (P1 - P0) s(tau), s = 10 tau^3 - 15 tau^4 + 6 tau^5.
    ts = np.linspace(0.0, MOVE, 17)
    Ps = np.asarray(jax.vmap(lambda t: quintic(t).P)(jnp.asarray(ts)))
    tau = ts / MOVE
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    np.testing.assert_allclose(Ps, P0 + np.outer(s, P1 - P0), rtol=1e-14, atol=1e-16)


def test_quintic_monotone_along_the_line(quintic):
    ts = np.linspace(0.0, HORIZON, 401)
    Ps = np.asarray(jax.vmap(lambda t: quintic(t).P)(jnp.asarray(ts)))
    frac = (Ps - P0) @ (P1 - P0) / np.sum((P1 - P0) ** 2)
    assert np.all(np.diff(frac) >= -1e-15)
    # Stays on the segment.
    perp = (Ps - P0) - np.outer(frac, P1 - P0)
    assert np.max(np.abs(perp)) < 1e-15


def test_quintic_jits_and_vmaps(quintic):
    ts = jnp.linspace(0.0, HORIZON, 11)
    out = jax.jit(jax.vmap(quintic))(ts)
    assert out.P.shape == (11, 2)
    np.testing.assert_allclose(np.asarray(out.P[5]), np.asarray(quintic(ts[5]).P), rtol=1e-15)


def test_quintic_differentiable_in_endpoints():
    # Gradients with respect to the target flow through (used by optimisation).
    g = jax.grad(lambda p1: bj.Quintic(P0, p1, MOVE, HORIZON)(MOVE / 2).P[0])(jnp.asarray(P1))
    np.testing.assert_allclose(np.asarray(g), [0.5, 0.0], atol=1e-15)


# --------------------------------------------------------------------------------------
# Paper trajectories
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(TABLE))
def test_paper_trajectory_matches_table(name):
    (p0, p1, tm) = TABLE[name]
    tr = bj.paper_trajectory(name)
    assert isinstance(tr, bj.Quintic)
    np.testing.assert_array_equal(np.asarray(tr.P0), p0)
    np.testing.assert_array_equal(np.asarray(tr.P1), p1)
    assert float(tr.move_time) == tm
    assert tr.horizon == 2.0
    np.testing.assert_array_equal(np.asarray(tr(0.0).P), p0)
    np.testing.assert_allclose(np.asarray(tr(2.0).P), p1, atol=1e-16)
    assert bj.PAPER_TRAJECTORIES[name] == (p0, p1, tm)


def test_paper_trajectory_names_and_horizon():
    assert set(bj.PAPER_TRAJECTORIES) == set(TABLE)
    assert bj.paper_trajectory("t3", horizon=3.0).horizon == 3.0


@pytest.mark.parametrize("name", ["T5", "T0", "", "circle"])
def test_unknown_trajectory_lists_allowed(name):
    with pytest.raises(bj.ConfigError) as err:
        bj.paper_trajectory(name)
    msg = str(err.value)
    assert repr(name) in msg
    for allowed in TABLE:
        assert allowed in msg


def test_condition_number_note():
    # MODEL.md: y = 0.025 keeps C/y "below 2.6"; exactly it is 2.615 (a rounding there).
    a = 0.07
    worst = 0.0
    for name in TABLE:
        tr = bj.paper_trajectory(name)
        ys = np.asarray(jax.vmap(lambda t: tr(t).P[1])(jnp.linspace(0, 2, 201)))
        worst = max(worst, np.max(np.sqrt(a * a - ys**2) / ys))
    assert worst == pytest.approx(2.6153, abs=1e-4)


# --------------------------------------------------------------------------------------
# Workspace check of a reference
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(TABLE))
def test_check_reference_accepts_paper_trajectories(params, name):
    tr = bj.paper_trajectory(name)
    assert bj.check_reference(params, tr) is tr


def _time_in(msg):
    m = re.search(r"t = ([0-9.eE+-]+) s", msg)
    assert m, msg
    return float(m.group(1))


@pytest.mark.parametrize("target, bad", [((0.0, 0.069), "high"), ((0.0, 0.001), "low"),
                                         ((0.2, 0.04), "x")])
def test_check_reference_refuses_leaving_workspace(params, target, bad):
    tr = bj.Quintic((0.0, 0.04), target, 1.0, 2.0)
    with pytest.raises(bj.WorkspaceError) as err:
        bj.check_reference(params, tr)
    msg = str(err.value)
    assert "t = " in msg
    t = _time_in(msg)
    assert 0.0 < t <= 1.0
    # The pose named is the reference at that time, on the boundary of the workspace.
    m = re.search(r"\(([-0-9.eE+]+), ([-0-9.eE+]+)\)", msg)
    assert m, msg
    pose = np.array([float(m.group(1)), float(m.group(2))])
    np.testing.assert_allclose(pose, np.asarray(tr(t).P), atol=2e-4)
    if bad == "high":
        assert pose[1] >= 0.068 and pose[1] < 0.0685
        assert "high" in msg
    elif bad == "low":
        assert pose[1] <= 0.002 and pose[1] > 0.0015
        assert "low" in msg
    else:
        assert abs(pose[0]) > 0.08 and abs(pose[0]) < 0.081
        assert "x_max" in msg
    # Shortly before that time the reference is still inside.
    bj.check_pose(params, np.asarray(tr(t - 0.01).P), x_limit=True)


@pytest.mark.parametrize("pose", [(0.0, 0.069), (0.0, 0.001), (0.2, 0.04), (-0.09, 0.03)])
def test_check_reference_names_time_and_pose_of_hold(params, pose):
    with pytest.raises(bj.WorkspaceError) as err:
        bj.check_reference(params, bj.Hold(pose))
    msg = str(err.value)
    assert "t = 0 s" in msg
    assert f"({pose[0]:g}, {pose[1]:g})" in msg


def test_check_reference_refuses_bad_horizon_and_move_time(params):
    with pytest.raises(bj.WorkspaceError, match="horizon"):
        bj.check_reference(params, bj.Quintic((0.0, 0.04), (0.0, 0.05), 1.0, 0.0))
    with pytest.raises(bj.WorkspaceError, match="move_time"):
        bj.check_reference(params, bj.Quintic((0.0, 0.04), (0.0, 0.05), 0.0, 2.0))


def test_check_reference_follows_params(params):
    tr = bj.Quintic((0.0, 0.04), (0.06, 0.04), 1.0, 2.0)
    bj.check_reference(params, tr, samples=201)
    with pytest.raises(bj.WorkspaceError, match="x_max"):
        bj.check_reference(params.replace(x_max=0.05), tr, samples=201)


# --------------------------------------------------------------------------------------
# User paths and holds
# --------------------------------------------------------------------------------------

CENTER = np.array([0.0, 0.04])
R = 0.01
W = 2.0 * np.pi  # rad/s


def _circle(t):
    return jnp.stack([CENTER[0] + R * jnp.cos(W * t), CENTER[1] + R * jnp.sin(W * t)])


@pytest.mark.parametrize("t", [0.0, 0.1, 0.37, 1.0, 1.9])
def test_path_derivatives_match_analytic_circle(t):
    path = bj.Path(_circle, horizon=2.0)
    r = path(t)
    c, s = np.cos(W * t), np.sin(W * t)
    np.testing.assert_allclose(np.asarray(r.P), CENTER + R * np.array([c, s]), rtol=1e-14)
    np.testing.assert_allclose(np.asarray(r.dP), R * W * np.array([-s, c]), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(np.asarray(r.ddP), -R * W**2 * np.array([c, s]), rtol=1e-12, atol=1e-14)


def test_path_start_horizon_and_check(params):
    path = bj.Path(_circle, horizon=2.0)
    np.testing.assert_allclose(np.asarray(path.start), CENTER + [R, 0.0])
    assert path.horizon == 2.0
    assert bj.check_reference(params, path, samples=201) is path
    too_big = bj.Path(lambda t: jnp.stack([0.0 * t, 0.04 + 0.05 * jnp.sin(t)]), horizon=2.0)
    with pytest.raises(bj.WorkspaceError, match="t = "):
        bj.check_reference(params, too_big, samples=201)


def test_path_vmaps_and_jits():
    path = bj.Path(_circle, horizon=2.0)
    ts = jnp.linspace(0.0, 1.0, 5)
    out = jax.jit(jax.vmap(path))(ts)
    assert out.ddP.shape == (5, 2)
    np.testing.assert_allclose(np.asarray(out.P[:, 1]), CENTER[1] + R * np.sin(W * np.asarray(ts)),
                               rtol=1e-14)


def test_path_from_python_tuple():
    path = bj.Path(lambda t: (0.01 * t**2, 0.03 + 0.0 * t), horizon=1.0)
    r = path(0.5)
    np.testing.assert_allclose(np.asarray(r.P), [0.0025, 0.03])
    np.testing.assert_allclose(np.asarray(r.dP), [0.01, 0.0], atol=1e-16)
    np.testing.assert_allclose(np.asarray(r.ddP), [0.02, 0.0], atol=1e-16)


def test_hold():
    h = bj.Hold((0.01, 0.03), horizon=1.5)
    r = h(0.7)
    np.testing.assert_array_equal(np.asarray(r.P), [0.01, 0.03])
    np.testing.assert_array_equal(np.asarray(r.dP), 0.0)
    np.testing.assert_array_equal(np.asarray(r.ddP), 0.0)
    assert h.horizon == 1.5
    np.testing.assert_array_equal(np.asarray(h.start), [0.01, 0.03])
