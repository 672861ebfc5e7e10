"""The benchmark's baselines compute the same closed loop as the library.

* The NumPy reference model (``benchmarks/reference_model.py``, the SciPy baseline) set
  up as the benchmark sets it up gives the library's closed-loop field at random states,
  and its ``fsolve`` equilibrium start equals the library's.
* The C loop of ``benchmarks/rollout.c`` (built here with gcc -O3) and the library's
  fixed-step RK4 give the same criteria: the same algorithm, so agreement to rounding.
  Without gcc this test fails (the C baseline is part of the benchmark).
* The gain batch is as documented and the markdown writer keeps the text outside its
  markers.
"""

from __future__ import annotations

import shutil

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import baselines
import biglide_jax as bj
import problem
import reference_model as rm
import report
from biglide_jax.sim._closedloop import ClosedLoop

B_T = bj.calibrate_damping(bj.paper_params(), problem.ZETA)


@pytest.fixture(scope="module")
def setup():
    _, _, plant, ctrl, traj, gains = problem.problem(B_T)
    return dict(plant=plant, ctrl=ctrl, traj=traj, gains=gains)


def test_reference_problem_field_equals_library_field(setup):
    s = setup
    rplant, rctrl, rgains, rref = baselines.reference_problem(B_T)
    rhs = rm.closed_loop_field(rplant, rctrl, rgains, rref)
    loop = ClosedLoop(s["plant"], s["ctrl"], s["gains"], s["traj"])
    rng = np.random.default_rng(1)
    x0 = np.asarray(s["plant"].rest_state(jnp.array([-0.02, 0.03])))
    for t in (0.0, 0.37, 1.5):
        z = np.concatenate([x0[:4] + rng.normal(0, 1e-3, 4), rng.normal(0, 0.05, 4), np.zeros(4)])
        dx, _, dcost = loop.vector_field(t, (jnp.asarray(z[:8]), jnp.zeros(0), jnp.zeros(4)), None)
        want = np.concatenate([np.asarray(dx), np.asarray(dcost)])
        np.testing.assert_allclose(rhs(t, z), want, rtol=1e-11, atol=1e-12 * np.max(np.abs(want)))


def test_reference_equilibrium_equals_library(setup):
    s = setup
    x_np = baselines.reference_equilibrium(B_T)
    x_lib, _, flag = bj.equilibrium_state(s["plant"], s["ctrl"], s["gains"], s["traj"].start)
    assert int(flag) == 0
    np.testing.assert_allclose(x_np, np.asarray(x_lib), rtol=0, atol=1e-12)


def test_c_loop_equals_library_rk4(setup, tmp_path):
    if shutil.which("gcc") is None:
        pytest.fail("gcc not found on PATH: the benchmark's C baseline (benchmarks/rollout.c) "
                    "is built with the system gcc; install it to run this check")
    s = setup
    exe, build = baselines.build_c(tmp_path)
    assert "-O3" in build
    x0 = np.asarray(bj.equilibrium_state(s["plant"], s["ctrl"], s["gains"], s["traj"].start)[0])
    dt = 2e-3
    c = baselines.run_c(exe, B_T, x0, dt, 2)
    assert c["failure"] == 0 and c["t_end"] == pytest.approx(2.0) and c["steps"] == 1000
    g1 = jax.tree.map(lambda v: jnp.asarray(v)[None], s["gains"])
    r = eqx.filter_jit(bj.batched_rollout)(s["plant"], s["ctrl"], g1, s["traj"],
                                           solver=bj.SolverConfig(solver="rk4", dt=dt))
    np.testing.assert_allclose(c["iae"], np.asarray(r.iae[0]), rtol=1e-9)
    np.testing.assert_allclose(c["isv"], np.asarray(r.isv[0]), rtol=1e-9)


def test_gain_batch_and_markdown_writer(tmp_path):
    g = bj.make_controller("smc-bs", bj.paper_params()).default_gains(10.0, (-0.04, 0.025))
    gb = problem.gain_batch(g, 5)
    assert np.asarray(gb.k).shape == (5, 2)
    np.testing.assert_array_equal(np.asarray(gb.k)[0], np.asarray(g.k))
    assert np.all(np.abs(np.asarray(gb.k) / np.asarray(g.k) - 1) <= 0.02 + 1e-12)
    path = tmp_path / "B.md"
    path.write_text(f"intro\n{report.BEGIN}\nold\n{report.END}\nlog\n")
    report.write_markdown(path, "new body")
    text = path.read_text()
    assert text.startswith("intro\n") and text.rstrip().endswith("log")
    assert "new body" in text and "old" not in text
