"""Batched rollouts: one jitted, vmapped call over plants x gains x trajectories.

Members are stacked into pytrees with a leading batch axis and run in fixed-size chunks
(padded with copies of the first member), so one compilation serves every batch of a
given (plant kind, controller, options) and memory stays bounded by the chunk size.
"""

from __future__ import annotations

from typing import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._closedloop import Rollout, SolverConfig, failure_reason, rollout


def stack(trees: Sequence):
    """Stack pytrees of the same structure into one with a leading batch axis."""
    return jax.tree.map(lambda *xs: jnp.stack([jnp.asarray(x) for x in xs]), *trees)


def _take(tree, idx):
    return jax.tree.map(lambda x: x[idx], tree)


@eqx.filter_jit
def vmapped_rollout(plants, controller, gains, trajectories, *, start="equilibrium",
                    sample_rate=None, solver=SolverConfig(), n_save=0) -> Rollout:
    """``rollout`` vmapped over stacked ``plants``, ``gains`` and ``trajectories``."""
    def one(plant, g, traj):
        return rollout(plant, controller, g, traj, start=start, sample_rate=sample_rate,
                       solver=solver, n_save=n_save)

    return jax.vmap(one)(plants, gains, trajectories)


def run_batch(plants: Sequence, controller, gains: Sequence, trajectories: Sequence, *,
              chunk: int = 8, start: str = "equilibrium", sample_rate=None,
              solver: SolverConfig = SolverConfig(), n_save: int = 0, progress=None) -> dict:
    """Run ``len(plants)`` members (plants[i], gains[i], trajectories[i]) in chunks.

    Returns numpy arrays keyed ``iae``, ``isv``, ``failure``, ``t_end`` (and the time
    series when ``n_save`` > 0), each with a leading axis of the members.
    """
    n = len(plants)
    if not (len(gains) == len(trajectories) == n):
        raise ValueError("plants, gains and trajectories must have one entry per member")
    parts = []
    for lo in range(0, n, chunk):
        idx = list(range(lo, min(lo + chunk, n)))
        pad = idx + [idx[0]] * (chunk - len(idx))
        out = vmapped_rollout(stack([plants[i] for i in pad]), controller,
                              stack([gains[i] for i in pad]),
                              stack([trajectories[i] for i in pad]),
                              start=start, sample_rate=sample_rate, solver=solver, n_save=n_save)
        out = jax.tree.map(lambda x: np.asarray(x)[: len(idx)], out)
        parts.append(out)
        if progress is not None:
            progress.update(len(idx))
    keys = ["iae", "isv", "failure", "t_end", "state0", "final_state"]
    if n_save > 0:
        keys += ["ts", "P", "P_ref", "force"]
    return {k: np.concatenate([getattr(p, k) for p in parts]) for k in keys}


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
