"""Failure times are located at the crossing of the limit, by both drivers.

The case: ctc on the elastic plant at joint damping ratio 0.6 with a 0.2 kg payload, the
move (-0.03, 0.035) -> (0.02, 0.05), started from the plant's own rest state (``start =
"rest"``). An independent SciPy integration and a MuJoCo model both put the crossing of
the low-singularity margin at t = 0.34348 s; the end of the
adaptive step that crosses it was 0.344339 s, which made the ISV until failure 8 % too
high. Both drivers must locate it to 1e-5 s, the criteria until failure with it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj

PARAMS = bj.paper_params()
P06 = PARAMS.replace(zeta_t=0.6, b_t=bj.calibrate_damping(PARAMS, 0.6))
MOVE = bj.Quintic((-0.03, 0.035), (0.02, 0.05), 1.0, 2.0)
T_CROSS = 0.34348  # s, SciPy and MuJoCo


@pytest.fixture(scope="module")
def case():
    plant = bj.ElasticPlant(P06, 0.2)
    ctrl = bj.make_controller("ctc", PARAMS)
    return plant, ctrl, ctrl.default_gains(10.0, MOVE.start)


@pytest.fixture(scope="module")
def reference(case):
    plant, ctrl, g = case
    tight = bj.SolverConfig(rtol=1e-10, atol=1e-13, max_steps=100000)
    return jax.tree.map(np.asarray, eqx.filter_jit(bj.rollout)(plant, ctrl, g, MOVE, solver=tight,
                                                                start="rest"))


def test_adaptive_driver_locates_the_crossing(case, reference):
    assert reference.failure == 1  # the low-singularity margin
    assert abs(float(reference.t_end) - T_CROSS) < 1e-5
    # on the limit: y = y_min at the located time
    assert abs(float(reference.final_state[3]) - float(P06.y_min)) < 1e-9
    plant, ctrl, g = case
    default = jax.tree.map(np.asarray, eqx.filter_jit(bj.rollout)(plant, ctrl, g, MOVE, start="rest"))
    assert default.failure == 1
    assert abs(float(default.t_end) - float(reference.t_end)) < 1e-5
    np.testing.assert_allclose(default.isv, reference.isv, rtol=1e-3)
    np.testing.assert_allclose(default.iae, reference.iae, rtol=1e-3)


# Steps at which the integration itself is accurate over this transient (at 2 ms, Tsit5's
# own error moves the crossing by 1.3e-4 s: the location is exact, the trajectory is not).
@pytest.mark.parametrize("solver", [bj.SolverConfig(solver="tsit5", dt=1e-3),
                                    bj.SolverConfig(solver="rk4", dt=5e-4)], ids=["tsit5", "rk4"])
def test_fixed_step_driver_locates_the_crossing(case, reference, solver):
    plant, ctrl, g = case
    # the failing member between two that do not fail: its neighbours are untouched
    gains = bj.stack([g, g, g])
    plants = bj.stack([bj.ElasticPlant(P06, 0.0), plant, bj.ElasticPlant(P06, 0.0)])
    r = jax.tree.map(np.asarray, eqx.filter_jit(bj.batched_rollout)(
        plants, ctrl, gains, MOVE, in_axes=(0, 0, None), solver=solver, start="rest"))
    assert r.failure[1] == 1
    assert abs(float(r.t_end[1]) - float(reference.t_end)) < 1e-5
    assert abs(float(r.final_state[1, 3]) - float(P06.y_min)) < 1e-9  # on the limit
    np.testing.assert_allclose(r.isv[1], reference.isv, rtol=1e-3)
    np.testing.assert_allclose(r.iae[1], reference.iae, rtol=1e-3)
    # the same batch without the failing member (same shape: the same program)
    calm = jax.tree.map(np.asarray, eqx.filter_jit(bj.batched_rollout)(
        bj.stack([bj.ElasticPlant(P06, 0.0)] * 3), ctrl, gains, MOVE, in_axes=(0, 0, None),
        solver=solver, start="rest"))
    assert np.all(calm.failure == 0)
    for i in (0, 2):
        np.testing.assert_array_equal(r.isv[i], calm.isv[i])
        np.testing.assert_array_equal(r.final_state[i], calm.final_state[i])
        assert r.t_end[i] == calm.t_end[i]
