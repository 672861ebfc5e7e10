"""The baselines of ``biglide bench`` compute the same closed loop as the library.

* The NumPy vector field of ``benchmarks/numpy_field.py`` (the SciPy baseline) equals
  the library's closed-loop field at random states, and its ``fsolve`` equilibrium start
  equals the library's.
* The C loop of ``benchmarks/rollout.c`` (built here with gcc -O3) and the library's
  fixed-step RK4 give the same criteria: the same algorithm, so agreement to rounding.
* The report renders and the markdown writer keeps the text outside its markers.
"""

from __future__ import annotations

import shutil

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj
from biglide_jax import _bench
from biglide_jax.sim._closedloop import ClosedLoop
from biglide_jax.sim._fastloop import batched_rollout

B_T = bj.calibrate_damping(bj.paper_params(), _bench.ZETA)


@pytest.fixture(scope="module")
def setup():
    p6, p, plant, ctrl, traj, gains = _bench.problem(B_T)
    pl, md, g = _bench._dicts(B_T)
    return dict(plant=plant, ctrl=ctrl, traj=traj, gains=gains, pl=pl, md=md, g=g,
                nf=_bench._numpy_field())


def test_numpy_field_equals_library_field(setup):
    s = setup
    rhs = s["nf"].make_rhs(s["pl"], s["md"], s["g"], _bench.T1)
    loop = ClosedLoop(s["plant"], s["ctrl"], s["gains"], s["traj"])
    rng = np.random.default_rng(1)
    x0 = np.asarray(s["plant"].rest_state(jnp.array([-0.02, 0.03])))
    for t in (0.0, 0.37, 1.5):
        z = np.concatenate([x0[:4] + rng.normal(0, 1e-3, 4), rng.normal(0, 0.05, 4), np.zeros(4)])
        dx, _, dcost = loop.vector_field(t, (jnp.asarray(z[:8]), jnp.zeros(0), jnp.zeros(4)), None)
        want = np.concatenate([np.asarray(dx), np.asarray(dcost)])
        np.testing.assert_allclose(rhs(t, z), want, rtol=1e-11, atol=1e-12 * np.max(np.abs(want)))


def test_numpy_equilibrium_equals_library(setup):
    s = setup
    x_np = s["nf"].equilibrium(s["pl"], s["md"], s["g"], _bench.T1)
    x_lib, _, flag = bj.equilibrium_state(s["plant"], s["ctrl"], s["gains"], s["traj"].start)
    assert int(flag) == 0
    np.testing.assert_allclose(x_np, np.asarray(x_lib), rtol=0, atol=1e-12)


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs the system gcc")
def test_c_loop_equals_library_rk4(setup, tmp_path):
    s = setup
    exe, build = _bench.build_c(tmp_path)
    assert "-O3" in build
    x0 = np.asarray(bj.equilibrium_state(s["plant"], s["ctrl"], s["gains"], s["traj"].start)[0])
    dt = 2e-3
    c = _bench.run_c(exe, B_T, x0, dt, 2)
    assert c["failure"] == 0 and c["t_end"] == pytest.approx(2.0) and c["steps"] == 1000
    g1 = jax.tree.map(lambda v: jnp.asarray(v)[None], s["gains"])
    r = eqx.filter_jit(batched_rollout)(s["plant"], s["ctrl"], g1, s["traj"],
                                        solver=bj.SolverConfig(solver="rk4", dt=dt))
    np.testing.assert_allclose(c["iae"], np.asarray(r.iae[0]), rtol=1e-9)
    np.testing.assert_allclose(c["isv"], np.asarray(r.isv[0]), rtol=1e-9)


def test_gain_batch_and_markdown_writer(tmp_path):
    g = bj.make_controller("smc-bs", bj.paper_params()).default_gains(10.0, (-0.04, 0.025))
    gb = _bench.gain_batch(g, 5)
    assert np.asarray(gb.k).shape == (5, 2)
    np.testing.assert_array_equal(np.asarray(gb.k)[0], np.asarray(g.k))
    assert np.all(np.abs(np.asarray(gb.k) / np.asarray(g.k) - 1) <= 0.02 + 1e-12)
    path = tmp_path / "B.md"
    path.write_text(f"intro\n{_bench.BEGIN}\nold\n{_bench.END}\nlog\n")
    _bench.write_markdown(path, "new body")
    text = path.read_text()
    assert text.startswith("intro\n") and text.rstrip().endswith("log")
    assert "new body" in text and "old" not in text
