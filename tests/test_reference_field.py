"""The library's closed-loop vector field against the NumPy reference model, at random states.

``ClosedLoop.vector_field`` (plant + measurement + controller + reference + criteria, as
the library composes them) must equal ``reference_model.closed_loop_field`` (the same
equations written again from MODEL.md in NumPy, ``benchmarks/reference_model.py``) to
rounding, for every plant (elastic with smooth, exact and no friction, link and motor
measurement; rigid), every controller, every sign option of the sliding-mode laws and
both reference kinds (a quintic move and a held pose). The states are drawn around a
rest state with velocities of a real motion, a quarter of them inside the exact
friction's stick band, and the times fall on both sides of the end of the move.

Gains are the pole-placement defaults scaled per axis by different factors, so that
swapping two gains, or the two axes of one, changes the field. Payloads are nonzero so
that the plant's mass (``m + dm``) and the controllers' nominal one (``m``) differ.
"""

from __future__ import annotations

import itertools
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj
import reference_model as rm
from biglide_jax.sim._closedloop import ClosedLoop

PARAMS = bj.paper_params()
P06 = PARAMS.replace(zeta_t=0.6, b_t=bj.calibrate_damping(PARAMS, 0.6))
QUINTIC = ((-0.04, 0.025), (0.04, 0.03), 0.3, 0.4)  # P0, P1, move_time, horizon
HELD = ((0.01, 0.035), 0.4)  # P, horizon
N_STATES = 48
RTOL = 1e-9
SIGNED = ("smc", "smc-bs")

PLANTS = {  # name: (library plant, reference plant)
    **{f"elastic-{fr}-{ms}": (bj.ElasticPlant(P06, 0.1, friction=fr, measurement=ms),
                              rm.ElasticPlant(P06.as_dict(), 0.1, friction=fr, measurement=ms))
       for fr, ms in itertools.product(("smooth", "exact", "none"), ("link", "motor"))},
    "rigid": (bj.RigidPlant(PARAMS, 0.2), rm.RigidPlant(PARAMS.as_dict(), 0.2)),
}
CASES = [(pn, cn, s) for pn, cn in itertools.product(PLANTS, bj.PAPER_CONTROLLERS)
         for s in (bj.SIGN_MODES if cn in SIGNED else ("tanh",))]


def _seed(*parts) -> int:
    """A seed fixed by the case's name (``hash()`` of a string changes between runs)."""
    return zlib.crc32("/".join(parts).encode())


def _trajectories(kind):
    if kind == "quintic":
        P0, P1, tm, T = QUINTIC
        return bj.Quintic(P0, P1, tm, T), rm.Quintic(P0, P1, tm), T
    P, T = HELD
    return bj.Hold(P, horizon=T), rm.Hold(P), T


def _perturbed_gains(ctrl, P0, rng):
    """Default gains with each entry scaled by its own factor in [0.6, 1.4] (x != y)."""
    g = ctrl.default_gains(10.0, jnp.asarray(P0))
    scale = {k: rng.uniform(0.6, 1.4, 2) for k in g.KEYS}
    g = g.replace(**{k: jnp.asarray(np.asarray(getattr(g, k)) * scale[k]) for k in g.KEYS})
    return g, {k: np.asarray(getattr(g, k), float) for k in g.KEYS}


def _random_states(plant, n_state, n, rng):
    """States around the rest state at a T1-like pose, velocities of a real motion."""
    x0 = np.asarray(plant.rest_state(jnp.array([-0.01, 0.03])))
    npos = plant.n_pos
    pos = x0[:npos] + rng.normal(0.0, 2e-3, (n, npos))
    vel = rng.normal(0.0, 0.05, (n, npos))
    vel[: n // 4] *= 1e-3  # near (mostly inside) the exact friction's stick band
    c = rng.normal(0.0, 1e-3, (n, n_state))
    cost = np.abs(rng.normal(0.0, 1.0, (n, 4)))  # the field must not depend on these
    return np.concatenate([pos, vel, c, cost], 1)


def test_states_reach_the_stick_band_and_both_reference_phases():
    """What the comparison below relies on to cover the exact friction's two branches."""
    plant = PLANTS["elastic-exact-link"][0]
    rng = np.random.default_rng(_seed("coverage"))
    Z = _random_states(plant, 0, N_STATES, rng)
    dqa = np.abs(Z[:, 4:6])
    assert np.sum(dqa < rm.V_STICK) >= N_STATES // 4
    assert np.sum(dqa > rm.V_STICK) >= N_STATES
    T = rng.uniform(0.0, QUINTIC[3], N_STATES)
    assert np.any(T < QUINTIC[2]) and np.any(T > QUINTIC[2])


@pytest.mark.parametrize("case", CASES, ids=["-".join(c) for c in CASES])
@pytest.mark.parametrize("kind", ["quintic", "hold"])
def test_library_field_equals_reference_field(case, kind):
    pname, cname, sign = case
    lib_plant, ref_plant = PLANTS[pname]
    traj, ref_traj, horizon = _trajectories(kind)
    rng = np.random.default_rng(_seed(pname, cname, sign, kind))
    ctrl = bj.make_controller(cname, PARAMS, sign=sign)
    gains, gains_np = _perturbed_gains(ctrl, traj.start, rng)
    nx, nc = lib_plant.state_size, ctrl.n_state
    Z = _random_states(lib_plant, nc, N_STATES, rng)
    T = rng.uniform(0.0, horizon, N_STATES)
    loop = ClosedLoop(lib_plant, ctrl, gains, traj)

    def library(t, z):
        dx, dc, dcost = loop.vector_field(t, (z[:nx], z[nx:nx + nc], z[nx + nc:]), None)
        return jnp.concatenate([dx, dc, dcost])

    with jax.disable_jit():  # op by op: no program compiled per case (0.8 s each)
        want = np.asarray(jax.vmap(library)(jnp.asarray(T), jnp.asarray(Z)))
    field = rm.closed_loop_field(ref_plant, rm.Controller(cname, PARAMS.as_dict(), sign),
                                 gains_np, ref_traj)
    got = field(T, Z.T).T
    assert got.shape == want.shape == Z.shape
    # one state at a time (as solve_ivp calls it) gives the same numbers as the batch
    np.testing.assert_allclose(field(T[0], Z[0]), got[0], rtol=1e-14, atol=0)
    scale = np.max(np.abs(want), axis=0)
    assert np.all(scale > 0), "a component of the field vanishes at every state"
    worst = np.abs(got - want) / scale
    names = ([f"x[{i}]" for i in range(nx)] + [f"c[{i}]" for i in range(nc)]
             + ["IAE_x", "IAE_y", "ISV_1", "ISV_2"])
    bad = {names[j]: float(worst[:, j].max()) for j in range(worst.shape[1])
           if worst[:, j].max() > RTOL}
    assert not bad, f"library field differs from the NumPy reference (relative): {bad}"
