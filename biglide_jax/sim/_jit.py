"""Compilation of the batch programs: :func:`filter_jit` without the wait.

``equinox.filter_jit`` blocks until each call's result is ready (so that its runtime
errors surface at the call), which serialises the calls the drivers dispatch to one
device after another: a batch split over the two CPU devices kept one core busy
(measured: the fast engine's fixed-step pass at 8,192 members took as much CPU time as
wall time, 3.8 s for 3.8 s; BENCHMARKS.md, log row 54). The drivers raise no runtime
errors (diffrax and optimistix run with ``throw=False``; failures are flags), so they
need no wait.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax


def filter_jit(fn):
    """``fn`` compiled as ``equinox.filter_jit`` compiles it (array leaves of the arguments
    traced, every other leaf static: hashable, part of the cache key), returning as soon
    as the call is dispatched, as ``jax.jit`` does. ``.lower(*args, **kwargs)`` lowers it."""

    @functools.partial(jax.jit, static_argnums=(0, 1))
    def run(treedef, static, traced):
        it = iter(traced)
        leaves = [next(it) if v is _TRACED else v for v in static]
        args, kwargs = jax.tree.unflatten(treedef, leaves)
        return fn(*args, **kwargs)

    @functools.wraps(fn)
    def call(*args, **kwargs):
        return run(*_split(args, kwargs))

    call.lower = lambda *args, **kwargs: run.lower(*_split(args, kwargs))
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
