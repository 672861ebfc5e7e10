"""Traced programs kept between runs (``biglide_jax.sim._traced``): the same numbers bit for
bit, and never a stored program whose key could miss what its trace depends on."""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj
from biglide_jax.sim import _jit, _traced

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    if sys.argv[1] != "off":
        jax.config.update("jax_compilation_cache_dir", sys.argv[1])
    import biglide_jax as bj
    from biglide_jax.sim import _traced
    p = bj.paper_params()
    p6 = p.replace(zeta_t=0.6, b_t=bj.calibrate_damping(p, 0.6))
    ctrl = bj.make_controller("smc-bs", p)
    move = bj.Quintic((-0.04, 0.025), (0.04, 0.03), 0.2, 0.3)
    g = ctrl.default_gains(10.0, move.start)
    plants = bj.stack([bj.ElasticPlant(p6, 0.2 * i) for i in range(3)] + [bj.ElasticPlant(p, 0.8)])
    gains, trajs = bj.stack([g] * 4), bj.stack([move] * 4)
    r = bj.vmapped_rollout(plants, ctrl, gains, trajs)
    out = bj.run_members(plants, ctrl, gains, trajs)
    print(json.dumps({"stats": _traced.stats,
                      "vmapped": [np.asarray(x).tolist() for x in (r.iae, r.isv, r.t_end, r.failure)],
                      "engine": {k: np.asarray(v).tolist() for k, v in out.items()}}))
""")


def _run(cache):
    # the cache is the script's own (off: none), not the test run's (tests/conftest.py)
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR")}
    done = subprocess.run([sys.executable, "-c", SCRIPT, str(cache)], capture_output=True,
                          text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_a_stored_program_gives_the_traced_one_bit_for_bit(tmp_path):
    first, second = _run(tmp_path), _run(tmp_path)
    assert first["stats"]["loaded"] == 0 and first["stats"]["stored"] >= 3
    # the second run traces nothing: the rollout, the start states and the fixed-step pass
    assert second["stats"]["traced"] == 0 and second["stats"]["loaded"] == first["stats"]["stored"]
    assert first["vmapped"] == second["vmapped"]
    assert first["engine"] == second["engine"]
    assert first["vmapped"][3][-1] != 0  # the zeta 0.3 member fails: the flags went through too
    assert len(list((tmp_path / "biglide-traced").glob("*.exported"))) == first["stats"]["stored"]


@pytest.mark.slow  # a third process (22 s); the store's own numbers are checked above
def test_without_a_cache_nothing_is_stored_and_the_numbers_are_the_same(tmp_path):
    stored, off = _run(tmp_path), _run("off")
    assert off["stats"] == {"loaded": 0, "stored": 0, "traced": 0}
    assert stored["vmapped"] == off["vmapped"] and stored["engine"] == off["engine"]


class UserPart:
    """A static leaf of a type from outside the package: its class may change between runs
    under the same name, so no key is made with it."""

    def __repr__(self):
        return "UserPart()"


def _key(*args, **kwargs):
    treedef, static, traced = _jit._split(args, kwargs)
    return _traced.program_key(_traced.store_dir, None, treedef, static, _traced.avals_of(traced),
                               _jit._TRACED)


def test_keys_are_made_only_where_complete():
    x = jnp.ones(3)
    assert _key(x, "tanh", 2.0) == _key(x, "tanh", 2.0)
    assert _key(x, "tanh", 2.0) != _key(x, "exact", 2.0)
    assert _key(x, "tanh", 2.0) != _key(jnp.ones(4), "tanh", 2.0)
    assert _key(x, "tanh", 2.0) != _key(x.astype(jnp.float32), "tanh", 2.0)
    assert _key(bj.paper_trajectory("T1")) is not None  # the package's own pytrees
    assert _key(x, UserPart()) is None
    assert _key(x, lambda v: v) is None  # a function from outside the package
    assert _key(x, object()) is None  # printed with its address


def test_static_values_are_described_whole():
    big = np.zeros(5000)
    other = big.copy()
    other[4321] = 1e-12
    assert _traced._describe((big,)) != _traced._describe((other,))  # repr abbreviates both
    assert _traced._describe({"a": (1, 2.5, "x")}) == _traced._describe({"a": (1, 2.5, "x")})
    assert _traced._describe((1, UserPart())) is None
    # an array in a node's data by its bytes, not by its repr's digits
    assert _traced._describe(jnp.zeros(3)) != _traced._describe(jnp.full(3, 1e-300))


def test_only_closure_free_functions_of_the_package_are_stored():
    from biglide_jax.sim._batch import _vmapped
    from biglide_jax.sim._fixedstep import integrate_uniform

    assert _traced.eligible(_vmapped) and _traced.eligible(integrate_uniform)
    k = 2.0
    assert not _traced.eligible(lambda v: k * v)  # not the package's
    assert not _traced.eligible(jax.vmap(integrate_uniform))


def _double(x, scale):
    return {"y": x * scale}


_double.__module__ = "biglide_jax.tests_helper"  # the store takes only the package's functions


def test_traced_arguments_and_a_corrupt_entry_take_the_usual_path(tmp_path, monkeypatch):
    monkeypatch.setattr(_traced, "store_dir", lambda: tmp_path / "biglide-traced")
    program = _jit.filter_jit(_double, compiler_options=None)
    before = dict(_traced.stats)
    np.testing.assert_array_equal(program(jnp.arange(3.0), 2.0)["y"], [0.0, 2.0, 4.0])
    assert _traced.stats["stored"] == before["stored"] + 1
    # under a trace (a user differentiating through a driver) the usual path runs
    grad = jax.grad(lambda v: program(v, 3.0)["y"].sum())(jnp.arange(3.0))
    np.testing.assert_array_equal(grad, [3.0, 3.0, 3.0])
    assert _traced.stats["stored"] == before["stored"] + 1
    # an unreadable entry is traced again and replaced
    (entry,) = (tmp_path / "biglide-traced").glob("*.exported")
    entry.write_bytes(b"not a program")
    fresh = _jit.filter_jit(_double, compiler_options=None)
    np.testing.assert_array_equal(fresh(jnp.arange(3.0), 2.0)["y"], [0.0, 2.0, 4.0])
    assert _traced.stats["stored"] == before["stored"] + 2
    again = _jit.filter_jit(_double, compiler_options=None)
    np.testing.assert_array_equal(again(jnp.arange(3.0), 2.0)["y"], [0.0, 2.0, 4.0])
    assert _traced.stats["loaded"] == before["loaded"] + 1
