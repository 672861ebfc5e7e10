"""Batched rollouts: one jitted, vmapped, sharded call over plants x gains x trajectories.

Members are stacked into pytrees with a leading batch axis and run in calls of a fixed
number of members per device (the last padded with copies of its first member), so one
compilation serves every batch of a given (plant kind, controller, options) and memory
stays bounded. The batch is split along a 1-D mesh over all ``jax.devices()``: each
device gets its own shard of ``lanes`` members and runs the same single-device program,
dispatched asynchronously so that the devices work together. (An SPMD-partitioned
``jit`` over a ``NamedSharding`` compiles a different program for each device count; its
rounding differs, and lightly damped loops amplify that to 1e-4 in the criteria. With
one program per shard, results are the same on any number of devices, bit for bit.)
"""

from __future__ import annotations

import contextlib
import contextvars
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh

from .._errors import ConfigError
from ._closedloop import Rollout, SolverConfig, failure_reason, rollout
from ._jit import QUICK_COMPILE, filter_jit

METRIC_KEYS = ("iae", "isv", "failure", "t_end")
# Members from which vmapped_rollout carries the state as rows (compiled with XLA's
# region-based copy insertion, sim/_jit.py). In a plain two-thread process, best of
# calls in 2 fresh processes each (BENCHMARKS.md, log row 62): arrays 358-360 against
# rows 392-405 ms at 512 members, 413-414 against 421-446 at 576; rows 456-462 against
# 614-617 at 640, 581-603 against 797-800 at 768, 825-855 against 1,096-1,118 at 1,024:
# the array state's (B, 12) layout falls off a cache cliff between 576 and 640. A
# row-state program also takes about 1.2 s longer to trace and compile.
ROW_LAYOUT_MIN = 640


def vmap_layout(n: int) -> str:
    """The state layout of ``n`` vmapped rollouts (:data:`ROW_LAYOUT_MIN`)."""
    return "rows" if n >= ROW_LAYOUT_MIN else "arrays"
SERIES_KEYS = ("ts", "P", "P_ref", "force")


def stack(trees: Sequence):
    """Stack pytrees of the same structure into one with a leading batch axis."""
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


def batch_size(tree) -> int:
    return int(jax.tree.leaves(tree)[0].shape[0])


def vmapped_rollout(plants, controller, gains, trajectories, *, start="equilibrium",
                    sample_rate=None, solver=SolverConfig(), n_save=0) -> Rollout:
    """``rollout`` vmapped over stacked ``plants``, ``gains`` and ``trajectories``.

    The state layout follows the batch size (:func:`vmap_layout`: rows from
    :data:`ROW_LAYOUT_MIN` members on, arrays below; the figures are beside it); one
    member runs unvmapped (:func:`vmap_members`). The row-state program is compiled with
    XLA's region-based copy insertion, the array-state one without, and for a short
    compilation (:mod:`biglide_jax.sim._jit`, ``QUICK_COMPILE``: its calls of a few
    members run briefly)."""
    layout = vmap_layout(batch_size(plants))
    return _VMAPPED[layout](plants, controller, gains, trajectories, start=start,
                            sample_rate=sample_rate, solver=solver, n_save=n_save, layout=layout)


def _vmapped(plants, controller, gains, trajectories, *, start, sample_rate, solver, n_save,
             layout):
    def one(plant, g, traj):
        return rollout(plant, controller, g, traj, start=start, sample_rate=sample_rate,
                       solver=solver, n_save=n_save, layout=layout)

    return vmap_members(one, batch_size(plants), (0, 0, 0), plants, gains, trajectories)


_VMAPPED = {"rows": filter_jit(_vmapped), "arrays": filter_jit(_vmapped, compiler_options=QUICK_COMPILE)}


def vmap_members(fn, n: int, in_axes, *args):
    """``jax.vmap(fn, in_axes)(*args)`` over ``n`` members; a batch of one runs as the
    member alone, its outputs given the batch axis back. (Under ``jax.vmap`` every
    operation keeps a batch axis of one, which costs 1.5x the member run alone: one core,
    4.4 against 2.9 ms; BENCHMARKS.md, log row 53.)"""
    if n != 1:
        return jax.vmap(fn, in_axes=in_axes)(*args)
    member = [a if ax is None else jax.tree.map(lambda x: x[0], a) for a, ax in zip(args, in_axes)]
    return jax.tree.map(lambda x: x[None], fn(*member))


_DEVICES = contextvars.ContextVar("biglide_batch_devices", default=None)


def batch_devices() -> list:
    """The devices batches are split over: every local device, or those of the innermost
    :func:`on_devices` block of this thread."""
    chosen = _DEVICES.get()
    return list(jax.local_devices()) if chosen is None else list(chosen)


@contextlib.contextmanager
def on_devices(devices):
    """Split the batches run in this block, in this thread, over ``devices`` only (the
    fast engine's passes and the adaptive path's calls), and make the first of them
    JAX's default device: so that two jobs of one process can each keep their own cores
    busy (``biglide tune`` runs its black-box comparison on the devices its gradient
    steps leave idle). A member's numbers do not depend on the devices it runs on."""
    devices = tuple(devices)
    if not devices:
        raise ConfigError("on_devices needs at least one device")
    token = _DEVICES.set(devices)
    try:
        # and the block's small computations (gains, costs) on the first of them: on a
        # device that another thread keeps busy they would wait behind its calls
        with jax.default_device(devices[0]):
            yield devices
    finally:
        _DEVICES.reset(token)


def batch_mesh() -> Mesh:
    """The 1-D mesh over the devices along which batches are split (:func:`batch_devices`)."""
    return Mesh(np.array(batch_devices()), ("batch",))


def _chunk_of(tree, lo, hi, size):
    """Members lo..hi-1 of the NumPy pytree ``tree``, padded to ``size`` with copies of
    member lo. (On the host: a padding made with ``jnp`` would run on the default device,
    queued behind that device's running call, and so hold every other device's call back
    until it had finished.)"""
    idx = np.concatenate([np.arange(lo, hi), np.full(size - (hi - lo), lo)])
    return jax.tree.map(lambda x: x[idx], tree)


LANES = 64  # lanes per device per call
# The last lanes of every call, never given a member. XLA's CPU code for the vmapped
# adaptive solve with the array state computes the batch's last SIMD vector with other
# rounding than the rest (4 lanes at 256-bit vectors, 8 at 512-bit; measured on identical
# members, whose criteria then differ by up to 3e-4 once the adaptive steps amplify it:
# BENCHMARKS.md, log row 65), so a member's result would depend on where in its call it
# sat. They hold copies of the call's first member.
TAIL_LANES = 8


def members_per_call(lanes: int) -> int:
    """How many members a call of ``lanes`` lanes carries: all but :data:`TAIL_LANES`
    (at least one; a call of one lane runs its member unvmapped)."""
    return lanes - min(TAIL_LANES, lanes - 1)


def run_stacked(plants, controller, gains, trajectories, *, lanes: int = LANES,
                start: str = "equilibrium", sample_rate=None, solver: SolverConfig = SolverConfig(),
                n_save: int = 0, progress=None) -> dict:
    """Run already stacked members (every leaf has the same leading length).

    Every call is ``lanes`` lanes per device, of which :func:`members_per_call` hold
    members (the last call padded) and the rest copies: XLA's CPU code for a vmapped
    solve rounds differently for different batch shapes and in the batch's last SIMD
    vector, and lightly damped closed loops amplify that to 1e-4 in the criteria, so a
    fixed shape per device with no member in its last vector is what makes a member's
    result independent of the batch it is in, of its place there, of the chunking and of
    the number of devices (64 lanes also measured fastest on this CPU: 700 rollouts/s
    against 480 for 16 and 560 for 256).

    Returns numpy arrays keyed ``iae``, ``isv``, ``failure``, ``t_end`` (and the time
    series ``ts``, ``P``, ``P_ref``, ``force`` when ``n_save`` > 0).
    """
    n = batch_size(plants)
    if batch_size(gains) != n or batch_size(trajectories) != n:
        raise ValueError("plants, gains and trajectories must have one entry per member")
    if not (isinstance(lanes, (int, np.integer)) and lanes >= 1):
        raise ConfigError(f"lanes = {lanes!r} must be a positive integer")
    plants, gains, trajectories = (jax.tree.map(np.asarray, t) for t in (plants, gains, trajectories))
    devices = list(batch_mesh().devices.flat)
    per_call = members_per_call(lanes)
    size = per_call * len(devices)
    keys = METRIC_KEYS + (SERIES_KEYS if n_save > 0 else ())
    parts = {k: [] for k in keys}
    local_ctrl = {d: jax.device_put(controller, d) for d in devices}
    for lo in range(0, n, size):
        pending = []
        for j, dev in enumerate(devices):
            a, b = lo + j * per_call, min(lo + (j + 1) * per_call, n)
            if a >= b:
                break
            # One shard per device, dispatched asynchronously: the devices run together.
            args = [jax.device_put(_chunk_of(t, a, b, lanes), dev)
                    for t in (plants, gains, trajectories)]
            pending.append((b - a, vmapped_rollout(args[0], local_ctrl[dev], args[1], args[2],
                                                   start=start, sample_rate=sample_rate,
                                                   solver=solver, n_save=n_save)))
        for m, out in pending:
            for k in keys:
                parts[k].append(np.asarray(getattr(out, k))[:m])
            if progress is not None:
                progress.update(m)
    return {k: np.concatenate(v) for k, v in parts.items()}


def run_batch(plants: Sequence, controller, gains: Sequence, trajectories: Sequence, *,
              chunk: int | None = None, **kwargs) -> dict:
    """Run ``len(plants)`` members (plants[i], gains[i], trajectories[i]); see :func:`run_stacked`.

    ``chunk`` is the older name of ``lanes``.
    """
    if chunk is not None:
        kwargs.setdefault("lanes", chunk)
    if not (len(gains) == len(trajectories) == len(plants)):
        raise ValueError("plants, gains and trajectories must have one entry per member")
    return run_stacked(stack(plants), controller, stack(gains), stack(trajectories), **kwargs)


def criteria_rows(result: dict) -> list[dict]:
    """One dict per member: criteria (``inf`` when failed), stability and failure reason."""
    rows = []
    for i in range(len(result["failure"])):
        code = int(result["failure"][i])
        ok = code == 0
        iae, isv = result["iae"][i], result["isv"][i]
        val = lambda v: float(v) if ok else float("inf")
        rows.append(dict(iae_x=val(iae[0]), iae_y=val(iae[1]), isv_1=val(isv[0]), isv_2=val(isv[1]),
                         stable=ok, failure=failure_reason(code), t_end=float(result["t_end"][i])))
    return rows
