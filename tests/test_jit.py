"""The library's compilation (``biglide_jax.sim._jit``): options of XLA set per program."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import biglide_jax as bj
from biglide_jax.sim import _batch, _fixedstep, _jit
from biglide_jax.sim._closedloop import ClosedLoop, initial_state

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


def test_a_function_traced_once_is_run_once_per_trace_and_computes_the_same():
    """``traced_once``: under a trace its Python runs once per signature however often the
    program calls it, and through jit, grad and vmap it gives what the plain function
    gives; called eagerly it runs every time, as the plain function does."""
    runs = []

    def plain(a, x):
        runs.append(1)
        return jax.numpy.sin(a["w"] * x) + a["b"] * x ** 2

    once = _jit.traced_once(plain)
    a = dict(w=np.float64(1.7), b=np.float64(-0.3))

    def program(f, x):
        for _ in range(5):
            x = x + 0.1 * f(a, x)
        return x

    x = np.linspace(-1.0, 1.0, 16)
    expected = jax.jit(lambda x: program(plain, x))(x)
    del runs[:]
    got = jax.jit(lambda x: program(once, x))(x)
    assert len(runs) == 1
    np.testing.assert_array_equal(np.asarray(got), np.asarray(expected))
    g_plain = jax.jit(jax.grad(lambda s: program(plain, x * s).sum()))(1.3)
    g_once = jax.jit(jax.grad(lambda s: program(once, x * s).sum()))(1.3)
    np.testing.assert_allclose(float(g_once), float(g_plain), rtol=1e-14)
    v_plain = jax.jit(jax.vmap(lambda v: program(plain, v)))(x.reshape(4, 4))
    v_once = jax.jit(jax.vmap(lambda v: program(once, v)))(x.reshape(4, 4))
    np.testing.assert_array_equal(np.asarray(v_once), np.asarray(v_plain))
    del runs[:]
    program(once, x)
    assert len(runs) == 5  # eager: no nested program


def test_the_closed_loop_term_traced_once_gives_the_same_step_bit_for_bit():
    """A Tsit5 step of one member through diffrax's term, the field traced once (six calls,
    one trace), and through the plain field, in one program each: the same numbers bit for
    bit."""
    plants, ctrl, gains, trajs = _members(1)
    first = lambda t: jax.tree.map(lambda x: x[0], t)
    loop = ClosedLoop(first(plants), ctrl, first(gains), first(trajs))
    x0, c0, _ = initial_state(loop.plant, ctrl, loop.gains, loop.trajectory.start, "rest")
    a, b, c, need = bj.SolverConfig(solver="tsit5", dt=2e-3).tableau()
    n_x, n_c = x0.shape[0], c0.shape[0]

    def step(field):
        def run(k, Z):
            def f(t, Z_):
                parts = (Z_[:n_x], Z_[n_x:n_x + n_c], Z_[n_x + n_c:])
                return jax.numpy.concatenate(field(loop, t, parts, k))
            return _fixedstep._rk_step(f, a, b, c, need, 0.0, 2e-3, Z)
        return jax.jit(run)(loop.prepare(), jax.numpy.concatenate([x0, c0, jax.numpy.zeros(4)]))

    once = step(ClosedLoop.vector_field)
    plain = step(ClosedLoop.vector_field.__wrapped__)
    np.testing.assert_array_equal(np.asarray(once), np.asarray(plain))
    assert np.isfinite(np.asarray(once)).all() and np.any(np.asarray(once) != 0)


def test_one_program_serves_every_tolerance_and_each_is_used():
    """``SolverConfig``'s tolerances are traced leaves (``np.float64``: a float to
    Python, an array to ``filter_jit``): a solve compiled once runs at any rtol/atol,
    the tolerance given is the one the step control uses (the looser, the larger the
    error against a tight solve), and its numbers are those of a program with that
    tolerance as a constant, bit for bit."""
    p = bj.paper_params()
    ctrl = bj.make_controller("smc-bs", p)
    move = bj.Quintic((-0.03, 0.03), (0.02, 0.045), 0.2, 0.3)
    g = ctrl.default_gains(10.0, move.start)
    plant = bj.RigidPlant(p, 0.3)
    traces = []

    def solve(solver):
        traces.append(solver.rtol)
        r = bj.rollout(plant, ctrl, g, move, solver=solver)
        return r.iae, r.isv

    program = _jit.filter_jit(solve)
    loose, tight, tighter = (bj.SolverConfig(rtol=r, atol=r * 1e-3) for r in (1e-4, 1e-8, 1e-11))
    assert isinstance(loose.rtol, float) and loose.rtol == 1e-4
    assert hash(loose) == hash(bj.SolverConfig(rtol=1e-4, atol=1e-4 * 1e-3))
    got = {s.rtol: [np.asarray(v) for v in program(s)] for s in (loose, tight, tighter)}
    assert len(traces) == 1  # one trace, one compilation, for the three tolerances
    # the ISV (the IAE of this run converges more slowly: its error is a few um)
    err = {r: np.max(np.abs(got[r][1] - got[1e-11][1]) / got[1e-11][1]) for r in (1e-4, 1e-8)}
    assert err[1e-4] > 100 * err[1e-8] and err[1e-8] < 1e-7, err
    # the same numbers as a program with the tolerance a constant (closed over)
    alone = jax.jit(lambda: solve(loose))()
    for a, b in zip(alone, got[1e-4]):
        np.testing.assert_array_equal(np.asarray(a), b)


DEVICES_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_compilation_cache_dir", sys.argv[1])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    from jax._src import monitoring
    from biglide_jax.sim import _jit
    events = []
    monitoring.register_event_listener(lambda name, **kw: events.append(name))
    program = _jit.jit(lambda x: jnp.sin(x) * jnp.exp(-x) + jnp.tanh(3.0 * x))
    x = np.linspace(-2.0, 2.0, 64)
    out = {}
    for dev in jax.devices():
        del events[:]
        y = program(jax.device_put(x, dev))
        out[dev.id] = {"hits": events.count("/jax/compilation_cache/cache_hits"),
                       "misses": events.count("/jax/compilation_cache/cache_misses"),
                       "on": [d.id for d in y.devices()], "y": np.asarray(y).tolist()}
    print(json.dumps(out))
""")


def _in_two_device_process(script, cache_dir):
    """The last stdout line (JSON) of ``script`` run with two CPU devices, in a process of
    its own with the compilation cache ``cache_dir``."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    proc = subprocess.run([sys.executable, "-c", script, str(cache_dir)], env=env,
                          capture_output=True, text=True, timeout=300, check=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_a_program_compiled_for_one_cpu_device_is_loaded_for_the_other(tmp_path):
    # Two CPU devices in a process of their own, with a cache of its own: device 0
    # compiles, device 1 loads that executable (sim/_jit.share_executables_across_devices),
    # runs it on device 1 and gets the same numbers. JAX's own key, which holds the
    # device assignment on CPU, would compile it again (a miss on device 1).
    out = _in_two_device_process(DEVICES_SCRIPT, tmp_path)
    first, second = out["0"], out["1"]
    assert first["hits"] == 0 and first["misses"] >= 1  # with the probe of XLA's options
    assert (second["hits"], second["misses"]) == (1, 0)
    assert first["on"] == [0] and second["on"] == [1]
    assert second["y"] == first["y"]



CONCURRENT_SCRIPT = textwrap.dedent("""
    import json, sys, threading
    import jax, jax.numpy as jnp, numpy as np
    jax.config.update("jax_compilation_cache_dir", sys.argv[1])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    from jax._src import compiler
    from biglide_jax.sim import _jit
    compiled = []
    backend_compile = compiler.backend_compile_and_load
    def counted(*args, **kwargs):
        compiled.append(threading.current_thread().name)
        return backend_compile(*args, **kwargs)
    compiler.backend_compile_and_load = counted
    def f(x):
        for i in range(60):
            x = 0.9 * jnp.sin(x) + 0.1 * jnp.tanh(3.0 * x + i)
        return x
    program = _jit.jit(f)
    program(1.0)  # the probe of XLA's options, and the backend started
    del compiled[:]
    x = np.linspace(-2.0, 2.0, 64)
    barrier, out = threading.Barrier(2), {}
    def run(dev):
        barrier.wait()
        out[dev.id] = np.asarray(program(jax.device_put(x, dev))).tolist()
    threads = [threading.Thread(target=run, args=(d,), name=f"device {d.id}") for d in jax.devices()]
    [t.start() for t in threads]
    [t.join() for t in threads]
    print(json.dumps({"compiled": compiled, "y": [out[0], out[1]]}))
""")


def test_two_threads_asking_for_one_program_at_once_compile_it_once(tmp_path):
    # Two threads ask for one program at once, on two CPU devices (so one cache key,
    # share_executables_across_devices): one compiles it, the other waits and loads it
    # from the cache (sim/_jit.compile_each_program_once); without it both compile.
    out = _in_two_device_process(CONCURRENT_SCRIPT, tmp_path)
    assert len(out["compiled"]) == 1, out["compiled"]
    assert out["y"][0] == out["y"][1]


def test_a_program_with_compiler_options_runs_inside_a_users_jit():
    # JAX takes compiler options at the top level only: inside another trace the
    # library's program is a plain nested jit (the enclosing program's options hold)
    program = _jit.jit(lambda x: jnp.sin(x) * 2.0 + x, compiler_options=_jit.QUICK_COMPILE)
    x = jnp.linspace(0.0, 1.0, 8)
    inside = jax.jit(lambda y: program(y) + 1.0)(x)
    np.testing.assert_allclose(inside, program(x) + 1.0, rtol=1e-15)
    assert _jit.accepted_options(_jit.QUICK_COMPILE)  # this XLA knows the option
