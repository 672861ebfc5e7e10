"""The library's compilation (``biglide_jax.sim._jit``): options of XLA set per program."""

import jax
import numpy as np
import pytest

import biglide_jax as bj
from biglide_jax.sim import _batch, _jit

REGION = "xla_cpu_copy_insertion_use_region_analysis"


def test_options_the_installed_xla_refuses_are_dropped():
    accepted = _jit.accepted_options((("xla_cpu_no_such_option", True),) + _jit.REGION_COPIES)
    # The region-based copy insertion is what the row-state programs' speed rests on
    # (BENCHMARKS.md, log row 62): an XLA without it should be noticed, not ignored.
    assert accepted == {REGION: True}


def _members(n):
    p = bj.paper_params()
    ctrl = bj.make_controller("smc-bs", p)
    traj = bj.Quintic((-0.04, 0.025), (0.04, 0.025), 0.3, 0.4)
    rng = np.random.default_rng(3)
    g = ctrl.default_gains(10.0, traj.start)
    gains = jax.tree.map(lambda x: np.asarray(x) * (1.0 + 0.3 * rng.random((n,) + np.shape(x))), g)
    stacked = lambda t: jax.tree.map(lambda x: np.broadcast_to(np.asarray(x), (n,) + np.shape(x)), t)
    return stacked(bj.ElasticPlant(p, 0.3)), ctrl, gains, stacked(traj)


# the row-state programs are those whose speed rests on the option (log row 62); the array
# layout's in the slow run (18 s)
@pytest.mark.parametrize("layout", ["rows", pytest.param("arrays", marks=pytest.mark.slow)])
def test_region_copies_leave_every_result_bit_for_bit(layout):
    """The option changes which buffers XLA copies, never the arithmetic: a layout's
    program gives the same rollouts with and without it, time series included, for
    members that run the whole horizon and members that fail (the elastic plant at the
    paper's damping ratio 0.3 is unstable under smc-bs for some of these gains)."""
    args = _members(6)
    kw = dict(start="equilibrium", sample_rate=None, solver=bj.SolverConfig(), n_save=20,
              layout=layout)
    _, _, traced = _jit._split(args, kw)
    lowered = _batch._VMAPPED[layout].lower(*args, **kw)
    with_option = lowered.compile({REGION: True})(traced)
    without = lowered.compile({REGION: False})(traced)
    for a, b in zip(jax.tree.leaves(with_option), jax.tree.leaves(without)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    failed = np.asarray(with_option.failure) != 0
    assert failed.any() and not failed.all()
