"""Batched rollouts: one jitted, vmapped, sharded call over plants x gains x trajectories.

Members are stacked into pytrees with a leading batch axis and run in fixed-size chunks
(the last padded with copies of its first member), so one compilation serves every
batch of a given (plant kind, controller, options) and memory stays bounded by the chunk
size. Each chunk is sharded over all ``jax.devices()`` along a 1-D mesh of the batch
axis; every member's computation is elementwise, so the results do not depend on the
number of devices, the chunk size or the other members.
"""

from __future__ import annotations

from typing import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from ._closedloop import Rollout, SolverConfig, failure_reason, rollout

METRIC_KEYS = ("iae", "isv", "failure", "t_end")
SERIES_KEYS = ("ts", "P", "P_ref", "force")


def stack(trees: Sequence):
    """Stack pytrees of the same structure into one with a leading batch axis."""
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


def batch_size(tree) -> int:
    return int(jax.tree.leaves(tree)[0].shape[0])


@eqx.filter_jit
def vmapped_rollout(plants, controller, gains, trajectories, *, start="equilibrium",
                    sample_rate=None, solver=SolverConfig(), n_save=0) -> Rollout:
    """``rollout`` vmapped over stacked ``plants``, ``gains`` and ``trajectories``."""
    def one(plant, g, traj):
        return rollout(plant, controller, g, traj, start=start, sample_rate=sample_rate,
                       solver=solver, n_save=n_save)

    return jax.vmap(one)(plants, gains, trajectories)


def _mesh():
    devices = jax.devices()
    return Mesh(np.array(devices), ("batch",)) if len(devices) > 1 else None


def _shard(tree, mesh):
    if mesh is None:
        return tree
    sharding = NamedSharding(mesh, PartitionSpec("batch"))
    return jax.tree.map(lambda x: jax.device_put(x, sharding), tree)


def _chunk_of(tree, lo, hi, size):
    """Members lo..hi-1, padded to ``size`` with copies of member lo."""
    def take(x):
        part = x[lo:hi]
        if hi - lo < size:
            pad = jnp.broadcast_to(x[lo], (size - (hi - lo),) + x.shape[1:])
            part = jnp.concatenate([part, pad])
        return part

    return jax.tree.map(take, tree)


def run_stacked(plants, controller, gains, trajectories, *, chunk: int = 256,
                start: str = "equilibrium", sample_rate=None, solver: SolverConfig = SolverConfig(),
                n_save: int = 0, progress=None, fixed_chunk: bool = False) -> dict:
    """Run already stacked members (every leaf has the same leading length) in chunks.

    A batch smaller than ``chunk`` runs as one smaller chunk unless ``fixed_chunk``, which
    pads it to ``chunk`` so that batches of any size share one compilation.

    Returns numpy arrays keyed ``iae``, ``isv``, ``failure``, ``t_end`` (and the time
    series ``ts``, ``P``, ``P_ref``, ``force`` when ``n_save`` > 0).
    """
    n = batch_size(plants)
    if batch_size(gains) != n or batch_size(trajectories) != n:
        raise ValueError("plants, gains and trajectories must have one entry per member")
    mesh = _mesh()
    n_dev = 1 if mesh is None else mesh.size
    size = chunk if fixed_chunk else min(chunk, max(n, 1))
    chunk = max(n_dev, -(-size // n_dev) * n_dev)
    keys = METRIC_KEYS + (SERIES_KEYS if n_save > 0 else ())
    parts = {k: [] for k in keys}
    for lo in range(0, n, chunk):
        hi = min(lo + chunk, n)
        args = [_shard(_chunk_of(t, lo, hi, chunk), mesh) for t in (plants, gains, trajectories)]
        out = vmapped_rollout(args[0], controller, args[1], args[2], start=start,
                              sample_rate=sample_rate, solver=solver, n_save=n_save)
        for k in keys:
            parts[k].append(np.asarray(getattr(out, k))[: hi - lo])
        if progress is not None:
            progress.update(hi - lo)
    return {k: np.concatenate(v) for k, v in parts.items()}


def run_batch(plants: Sequence, controller, gains: Sequence, trajectories: Sequence, *,
              chunk: int = 8, **kwargs) -> dict:
    """Run ``len(plants)`` members (plants[i], gains[i], trajectories[i]); see :func:`run_stacked`."""
    if not (len(gains) == len(trajectories) == len(plants)):
        raise ValueError("plants, gains and trajectories must have one entry per member")
    return run_stacked(stack(plants), controller, stack(gains), stack(trajectories),
                       chunk=chunk, **kwargs)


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
