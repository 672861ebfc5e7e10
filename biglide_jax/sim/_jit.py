"""Compilation of the batch programs: :func:`jit` and :func:`filter_jit`.

The choices, made once here for every program the library compiles:

- **XLA's copy insertion with region analysis**
  (``xla_cpu_copy_insertion_use_region_analysis``, :data:`REGION_COPIES`). A solve is a
  while loop whose carry holds the state, the step, the controller's memory and the
  running criteria; without the region analysis XLA's CPU copy insertion copies
  loop-carried buffers on every step. With it (same results bit for bit; BENCHMARKS.md,
  log row 62, fresh processes alternating): the vmapped adaptive rollout with the state
  as rows, 1,024 members in a plain (two-thread) process, 825-855 ms against
  1,209-1,310 ms, 8,192 members 6.8-7.1 s against 8.8-9.4 s; the tuner's forward-mode
  gradient 165-175 ms against 215-220 ms; the fixed-step passes level or slightly
  faster. With the state as arrays (below 640 members, ``_batch.ROW_LAYOUT_MIN``) it is
  3-8 % slower at 64-256 members, so that program is compiled without it (with
  :data:`QUICK_COMPILE`, below), as is the tuner's objective (11 % slower with it). The
  option is set per program (``jax.jit``'s ``compiler_options``), so the user's process
  and ``XLA_FLAGS`` are left alone; an XLA that does not know it compiles without it.
- **A short compilation for programs that run briefly** (:data:`QUICK_COMPILE`: XLA's
  loop-fusion emitters off, ``xla_cpu_use_fusion_emitters``): the adaptive path's
  small-batch program (the array state, below 640 members; a cold ``biglide reproduce``
  compiles 23 of them, one per controller, plant and measurement, for calls of 8
  members) and the one-shot eigenvalue and equilibrium programs. Measured on the
  adaptive study program of 8 members (``/work/exp25/comp2.py``, a fresh process each, no
  cache): XLA's compilation 5.3, 5.1 and 5.4 s against 2.9, 2.5 and 2.8 s for elastic
  smc-bs, rigid ctc and elastic pid-joint, its runs 97-105, 16-19 and 102-121 ms against
  109-144, 14-15 and 94-137 ms; the criteria equal to rounding amplified by the adaptive
  steps (up to 4e-6 relative, within rtol 1e-7's noise). The throughput programs keep
  the emitters (30 % faster with them, log row 14), and so does the tuner's gradient,
  whose gradient of failure times moved by 7 % without them (its compilation no
  shorter, 6.8-9.7 against 9.4-9.8 s). BENCHMARKS.md, log row 90.
- **One executable for every CPU device.** The engine runs each program on every CPU
  device (one per core), and JAX compiles a program once per device: its persistent
  cache's key holds the device assignment on CPU (on GPU it does not). XLA's CPU code
  does not depend on which device runs it, so :func:`share_executables_across_devices`
  leaves the assignment out of the key on CPU, as JAX does on GPU: a program compiled
  for device 0 is loaded, with device 1's options, from the cache for device 1. An
  elastic smc-bs pass of 64 members compiled in 3.8 s on device 1 without it and loaded
  in 0.29 s with it, its numbers equal bit for bit (BENCHMARKS.md, log row 80).
- **One compilation of a program asked for twice at once.** Two threads that miss the
  persistent cache on one key before either has written it would both compile it:
  ``biglide tune``'s gradient thread and its comparison thread ask for the objective's
  first fixed-step programs at the same moment, on two devices. With
  :func:`compile_each_program_once` one compiles and the other waits for it and loads
  its executable; programs of different keys compile side by side as before
  (``tests/test_jit.py``; BENCHMARKS.md, log row 90).
- **No wait for the result.** ``equinox.filter_jit`` blocks until each call's result is
  ready (so that its runtime errors surface at the call), which serialises the calls the
  drivers dispatch to one device after another: a batch split over the two CPU devices
  kept one core busy (the fast engine's fixed-step pass at 8,192 members took as much CPU
  time as wall time, 3.8 s for 3.8 s; log row 54). The drivers raise no runtime errors
  (diffrax and optimistix run with ``throw=False``; failures are flags), so they need no
  wait.

Their traces are kept between runs too, beside JAX's compilation cache
(:mod:`biglide_jax.sim._traced`).
"""

from __future__ import annotations

import copy
import functools
import inspect
import threading

import equinox as eqx
import jax
import numpy as np
# JAX's persistent-cache key, which share_executables_across_devices wraps (private: JAX
# offers no public setting for it)
from jax._src import cache_key as _cache_key
# and the compiler's cache write, which compile_each_program_once wraps
from jax._src import compiler as _compiler
from jax._src.lib import xla_client as _xla_client

from ._traced import Store, eligible, join

# The default options of XLA's compiler for the library's programs (module docstring).
REGION_COPIES = (("xla_cpu_copy_insertion_use_region_analysis", True),)
# XLA's CPU code for small batches, where compiling costs more than running (module
# docstring): its loop-fusion emitters off.
QUICK_COMPILE = (("xla_cpu_use_fusion_emitters", False),)


@functools.cache
def accepted_options(options: tuple) -> dict:
    """The ``(name, value)`` pairs of ``options`` that the installed XLA accepts, as a
    dict (asked once per option, by compiling a one-operation program with it)."""
    accepted = {}
    for name, value in options:
        try:
            jax.jit(lambda x: x + 1, compiler_options={name: value}).lower(1.0).compile()
        except jax.errors.JaxRuntimeError:
            continue
        accepted[name] = value
    return accepted


def xla_options(compiler_options: tuple | None) -> dict | None:
    """The options ``jax.jit`` is given for ``compiler_options`` (None: XLA's defaults)."""
    return accepted_options(compiler_options) if compiler_options else None


def share_executables_across_devices() -> bool:
    """Key JAX's persistent compilation cache without the device assignment on CPU, so
    that a program compiled for one CPU device is loaded from the cache for the others
    (module docstring). The executable is loaded with the options of the device asked
    for, as JAX does on GPU, where it strips the assignment from the key itself.

    Installed when this module is imported (a second call changes nothing); only the
    key changes, and only while the cache is on. Returns False (and changes nothing)
    where this JAX's cache module has no ``get``."""
    original = getattr(_cache_key, "get", None)
    if original is None or getattr(original, "_biglide_shared", False):
        return original is not None

    @functools.wraps(original)
    def get(module, devices, compile_options, backend, *args, **kwargs):
        assignment = getattr(compile_options, "device_assignment", None)
        if getattr(backend, "platform", None) == "cpu" and assignment is not None:
            compile_options = copy.deepcopy(compile_options)  # the compiler keeps the original
            shape = (assignment.replica_count(), assignment.computation_count())
            compile_options.device_assignment = _xla_client.DeviceAssignment.create(
                np.arange(shape[0] * shape[1]).reshape(shape))
        return original(module, devices, compile_options, backend, *args, **kwargs)

    get._biglide_shared = True
    _cache_key.get = get
    return True


share_executables_across_devices()  # no backend is started: only a function is replaced


def compile_each_program_once() -> bool:
    """Compile a program that two threads ask for at once in one of them only: the
    other waits for it and loads its executable from the persistent cache.

    JAX looks a program up in the persistent cache, misses, compiles it and writes it; two
    threads that miss on the same key before either has written it both compile it
    (``biglide tune`` asks for the objective's first programs in its gradient thread and
    in its comparison thread at once, on two devices, whose keys are one since
    :func:`share_executables_across_devices`). Here the compilation of each key holds a
    lock of that key, and a thread that gets the lock after another has compiled reads
    the cache first. Programs of different keys still compile side by side.

    Installed when this module is imported (a second call changes nothing); only while
    the cache is on (JAX takes this path only then). Returns False (and changes nothing)
    where this JAX's compiler module has not the two functions it wraps, with the
    arguments it reads."""
    original = getattr(_compiler, "_compile_and_write_cache", None)
    read = getattr(_compiler, "_cache_read", None)
    if original is None or read is None or getattr(original, "_biglide_once", False):
        return original is not None and read is not None
    signature = inspect.signature(original)
    wanted = ("backend", "executable_devices", "compile_options", "module_name", "cache_key")
    if not all(name in signature.parameters for name in wanted):
        return False
    locks, guard = {}, threading.Lock()

    @functools.wraps(original)
    def compile_once(*args, **kwargs):
        a = signature.bind(*args, **kwargs).arguments
        with guard:
            lock = locks.setdefault(a["cache_key"], threading.Lock())
        with lock:
            executable, _ = read(a["module_name"], a["cache_key"], a["compile_options"], a["backend"],
                                 a["executable_devices"])
            if executable is not None:
                return executable
            return original(*args, **kwargs)

    compile_once._biglide_once = True
    _compiler._compile_and_write_cache = compile_once
    return True


compile_each_program_once()


def jit(fn, *, compiler_options: tuple | None = REGION_COPIES, **jit_kwargs):
    """``jax.jit(fn, **jit_kwargs)`` compiled with the accepted part of
    ``compiler_options`` (``(name, value)`` pairs; ``None``: XLA's defaults). The program
    is made at the first call, not here, so that importing the library starts no backend.
    Called inside another program's trace (a user's ``jax.jit`` around a library
    function) it is a nested ``jax.jit`` without options, since JAX takes compiler
    options at the top level only: the enclosing program's hold."""

    @functools.cache
    def compiled():
        return jax.jit(fn, compiler_options=xla_options(compiler_options), **jit_kwargs)

    @functools.cache
    def nested():
        return jax.jit(fn, **jit_kwargs)

    @functools.wraps(fn)
    def call(*args, **kwargs):
        if compiler_options and any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kwargs))):
            return nested()(*args, **kwargs)
        return compiled()(*args, **kwargs)

    call.lower = lambda *args, **kwargs: compiled().lower(*args, **kwargs)
    return call


def filter_jit(fn, *, compiler_options: tuple | None = REGION_COPIES):
    """``fn`` compiled as ``equinox.filter_jit`` compiles it (array leaves of the arguments
    traced, every other leaf static: hashable, part of the cache key), by :func:`jit`
    with ``compiler_options``, returning as soon as the call is dispatched.
    ``.lower(*args, **kwargs)`` lowers it."""

    def run(treedef, static, traced):
        args, kwargs = join(treedef, static, traced, _TRACED)
        return fn(*args, **kwargs)

    run.__name__ = run.__qualname__ = getattr(fn, "__name__", "run")  # JAX's log names it
    program = jit(run, compiler_options=compiler_options, static_argnums=(0, 1))
    store = Store(fn, functools.partial(xla_options, compiler_options)) if eligible(fn) else None

    @functools.wraps(fn)
    def call(*args, **kwargs):
        split = _split(args, kwargs)
        if store is not None:  # a program traced by an earlier run (sim/_traced.py)
            out = store.run(*split, _TRACED)
            if out is not None:
                return out
        return program(*split)

    call.lower = lambda *args, **kwargs: program.lower(*_split(args, kwargs))
    return call


def traced_once(fn):
    """``fn`` as one nested ``jax.jit`` call when any argument is traced (array leaves
    traced, the rest static, as :func:`equinox.filter_jit` splits them); called directly
    otherwise, so that an eager call stays eager.

    For the functions a program evaluates many times with arguments of the same shapes:
    diffrax's terms of the closed loop (every stage of a step, the first step's guess, the
    crossing's step back), the equilibrium's residual (Newton's iteration, its Jacobian,
    the implicit tangent). Inside a trace JAX then runs ``fn``'s Python once per signature
    and reuses its jaxpr (and the jaxprs of its derivatives and batched forms) at every
    other call; XLA inlines the calls before it optimises, so the compiled program
    computes the same numbers (``tests/test_jit.py``; the tables of ``biglide reproduce``
    byte for byte). The trace of an adaptive vmapped rollout took 2.3-2.9 s instead of
    3.2-3.9 s, a cold ``biglide reproduce`` traced for 92.5 and 104.6 s instead of 124.5
    and 126.0 s (BENCHMARKS.md, log row 77).
    """
    nested = eqx.filter_jit(fn)

    @functools.wraps(fn)
    def call(*args, **kwargs):
        if any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kwargs))):
            return nested(*args, **kwargs)
        return fn(*args, **kwargs)

    return call


def _split(args, kwargs):
    """``(treedef, static leaves with a marker for each traced one, traced leaves)``."""
    leaves, treedef = jax.tree.flatten((args, kwargs))
    traced = [eqx.is_array(v) for v in leaves]
    static = tuple(_TRACED if t else v for v, t in zip(leaves, traced))
    return treedef, static, [v for v, t in zip(leaves, traced) if t]


class _Traced:
    """The place of a traced leaf among the static ones (hashable, equal only to itself)."""

    def __repr__(self):
        return "<traced>"


_TRACED = _Traced()
