"""The row helpers: ``computed_once`` changes where a value is computed, never the value."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from biglide_jax import _rows
from biglide_jax._rows import batch_last_rows, computed_once


def _in(where, fn):
    """``fn`` (of one array) as each place calls computed_once: unvmapped, under a vmap of
    several members, and in the batch-last driver's field."""
    if where == "vmap":
        return lambda x: jax.vmap(fn)(x.reshape(2, -1)).reshape(-1)

    def in_context(x):
        with batch_last_rows():
            return fn(x)
    return in_context if where == "batch-last" else fn


def _divisions(fn, x):
    return len(re.findall(r"\bdiv\b", str(jax.make_jaxpr(fn)(x))))


@pytest.mark.parametrize("where", ["plain", "vmap", "batch-last"])
def test_computed_once_keeps_finite_values_to_the_bit(where):
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(size=500) * 10.0 ** rng.integers(-290, 290, 500),
                        [0.0, -0.0, 2.2250738585072014e-308, 1.7976931348623157e308]])
    # (no subnormals: XLA's CPU runtime flushes them to zero in any arithmetic)
    got = np.asarray(jax.jit(_in(where, computed_once))(jnp.asarray(x)))
    np.testing.assert_array_equal(got.view(np.int64), x.view(np.int64))


@pytest.mark.parametrize("where", ["plain", "vmap", "batch-last"])
def test_computed_once_non_finite_stays_non_finite(where):
    got = np.asarray(_in(where, computed_once)(jnp.array([np.inf, -np.inf, np.nan, 1.0])))
    assert not np.isfinite(got[:3]).any()
    assert got[3] == 1.0


def test_computed_once_materialises_where_rows_hold_a_batch_only():
    """A division by ``1 + 0 r`` (what XLA does not recompute per kernel) under a vmap of
    several members and in the batch-last context; nothing on one member."""
    x = jnp.linspace(0.5, 1.5, 8)
    assert _divisions(_in("plain", computed_once), x) == 0
    assert _divisions(_in("batch-last", computed_once), x) == 1
    assert _divisions(_in("vmap", computed_once), x) == 1
    assert _divisions(computed_once, x) == 0  # the context is left when its block ends


def test_the_batch_last_driver_materialises_its_shared_values_and_one_rollout_does_not(monkeypatch):
    import biglide_jax as bj

    calls = []
    real = _rows._once_batch_last
    # which values are materialised in the driver's field (the start states, solved under a
    # vmap, materialise theirs by the vmap rule)
    monkeypatch.setattr(_rows, "_once_batch_last", lambda r: calls.append(r.shape) or real(r))
    p = bj.paper_params()
    plant, ctrl, traj = bj.ElasticPlant(p, 0.0), bj.make_controller("smc-bs", p), bj.paper_trajectory("T1")
    g = ctrl.default_gains(10.0, traj.start)
    gains = jax.tree.map(lambda v: jnp.stack([v, 1.01 * v]), g)
    jax.make_jaxpr(lambda g_: bj.batched_rollout(plant, ctrl, g_, traj,
                                                 solver=bj.SolverConfig(dt=0.5)).iae)(gains)
    # per field evaluation, the stage state (12, 2) and 14 rows (2,): the measurement's
    # P, dP, q, dq (8), the force (2), the joints' force gt (2), smc-bs's acc (2); the
    # reference, shared by the batch here, is left alone
    assert calls.count((12, 2)) >= 1
    assert calls.count((2,)) >= 14 * calls.count((12, 2))
    assert set(calls) == {(12, 2), (2,)}
    calls.clear()
    jax.make_jaxpr(lambda g_: bj.rollout(plant, ctrl, g_, traj, solver=bj.SolverConfig(dt=0.5)).iae)(g)
    assert calls == []


def test_computed_once_leaves_structure_and_integers_alone():
    tree = dict(a=(jnp.array([1.5, 2.5]), jnp.array(3)), b=jnp.array([4], dtype=jnp.int32), c=())
    got = computed_once(tree)
    assert jax.tree.structure(got) == jax.tree.structure(tree)
    assert got["b"].dtype == jnp.int32 and got["a"][1].dtype == tree["a"][1].dtype
    np.testing.assert_array_equal(got["a"][0], tree["a"][0])


@pytest.mark.parametrize("where", ["plain", "batch-last"])
@pytest.mark.parametrize("mode", ["jvp", "grad", "vmap-grad"])
def test_computed_once_derivative_is_the_identity(mode, where):
    once = _in(where, computed_once)
    f = lambda x: jnp.sum(jnp.sin(once(x * x)) * 3.0)
    g = lambda x: jnp.sum(jnp.sin(x * x) * 3.0)
    x = jnp.array([0.3, -1.2, 2.0])
    if mode == "jvp":
        t = jnp.array([1.0, 0.5, -2.0])
        np.testing.assert_array_equal(jax.jvp(f, (x,), (t,))[1], jax.jvp(g, (x,), (t,))[1])
    elif mode == "grad":
        np.testing.assert_array_equal(jax.grad(f)(x), jax.grad(g)(x))
    else:
        xs = jnp.stack([x, 2 * x])
        np.testing.assert_allclose(jax.vmap(jax.grad(f))(xs), jax.vmap(jax.grad(g))(xs), rtol=1e-15)
