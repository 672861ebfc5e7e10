"""Payload capacity: the largest payload a controller tracks stably, by batched trisection."""

from __future__ import annotations

import numpy as np

from ..controllers import DEFAULT_OMEGA, make_controller
from ..sim._batch import stack
from ..sim._engine import run_members
from ..sim._closedloop import SolverConfig
from ..trajectories._trajectories import PAPER_TRAJECTORIES, paper_trajectory
from ..plants._registry import make_plants
from ._runs import saved_samples


def payload_capacity(params, kind, name, *, dm_max, iters=6, measurement="link",
                     omega=DEFAULT_OMEGA, progress=None, gains=None, sign="tanh",
                     solver=SolverConfig(), engine="fast", counter=None):
    """Per trajectory, the largest dm in [0, dm_max] tracked stably (-1: unstable at 0).

    Runs on ``engine`` (:func:`~biglide_jax.sim.run_members`). ``gains`` maps trajectory
    names to gain sets (default: pole placement at ``omega`` for each of T1-T4, at its
    start pose); ``counter[0]``, if given, counts the rollouts. Batched trisection: each
    round evaluates two interior points for all trajectories in one batch, shrinking each
    bracket threefold. Assumes stability is monotone in the payload, which the report's
    per-trajectory curves let one check.
    """
    if gains is None:
        ctrl = make_controller(name, params, sign)
        gains = {t: ctrl.default_gains(omega, paper_trajectory(t).start) for t in PAPER_TRAJECTORIES}
    return payload_capacities(params, kind, name, [(gains, dm_max)], iters=iters,
                              measurement=measurement, progress=progress, sign=sign,
                              solver=solver, engine=engine, counter=counter)[0]


def payload_capacities(params, kind, name, searches, *, iters=6, measurement="link",
                       progress=None, sign="tanh", solver=SolverConfig(), engine="fast",
                       counter=None) -> list[dict]:
    """:func:`payload_capacity` for several searches of one controller at once.

    ``searches`` is a sequence of ``(gains, dm_max)``, ``gains`` mapping trajectory names
    to gain sets; returns one ``{trajectory: capacity}`` per search. Each round runs the
    points of every search in one batch: the engine pads each call to its fixed lanes, so
    four searches of four trajectories cost about what one costs (the tuner's report:
    6 s for each search run alone; log row 58). A member's result does not depend on the
    batch it runs in, so every capacity equals the one its search finds alone.
    """
    ctrl = make_controller(name, params, sign)
    lines = [(t, gains[t], float(dm_max)) for gains, dm_max in searches for t in gains]
    trajs = [paper_trajectory(t) for t, _, _ in lines]
    g = [gl for _, gl, _ in lines]
    dm_max = np.array([d for _, _, d in lines])
    n = len(lines)

    gains_2, trajs_2 = stack(g + g), stack(trajs + trajs)  # every round: two points per line

    def stable(dms):
        plants = make_plants(params, kind, dms, measurement=measurement)
        out = run_members(plants, ctrl, gains_2, trajs_2, engine=engine,
                          progress=progress, solver=solver, n_save=saved_samples(0, engine))
        if counter is not None:
            counter[0] += 2 * n
        return out["failure"] == 0

    ends = stable([0.0] * n + list(dm_max))
    lo, hi = np.zeros(n), dm_max.copy()
    for _ in range(iters):
        a, b = lo + (hi - lo) / 3, lo + 2 * (hi - lo) / 3
        ok = stable(list(a) + list(b))
        ok_a, ok_b = ok[:n], ok[n:]
        lo, hi = np.where(ok_b, b, np.where(ok_a, a, lo)), np.where(ok_b, hi, np.where(ok_a, b, a))
    cap = np.where(ends[n:], dm_max, lo)
    cap = np.where(ends[:n], cap, -1.0)
    found, k = [], 0
    for gains, _ in searches:
        found.append(dict(zip(list(gains), cap[k:k + len(gains)].tolist())))
        k += len(gains)
    return found
