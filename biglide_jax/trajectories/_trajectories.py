r"""Reference trajectories: quintic point-to-point moves, T1-T4, and user paths.

A quintic move from :math:`P_0` to :math:`P_1` in time :math:`T_m` (zero velocity and
acceleration at both ends) is :math:`P_d(t) = P_0 + (P_1 - P_0)\,s(\tau)`,
:math:`s = 10\tau^3 - 15\tau^4 + 6\tau^5`, :math:`\tau = \min(t / T_m, 1)`; it holds
:math:`P_1` until the horizon.
"""

from __future__ import annotations

import abc
from typing import Any, Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import ConfigError, WorkspaceError
from .._rows import each, pair, rows, unpair
from ..model._kinematics import check_pose, pose_flags


class RefSample(eqx.Module):
    """The reference at one instant: pose, velocity and acceleration.

    Each field is a pair of rows ``(x, y)`` in the core (:meth:`AbstractTrajectory.sample`)
    or a user-layout array of shape ``(..., 2)`` (calling the trajectory)."""

    P: Any
    dP: Any
    ddP: Any

    def as_rows(self) -> "RefSample":
        return RefSample(pair(self.P), pair(self.dP), pair(self.ddP))


class AbstractTrajectory(eqx.Module):
    """A reference over ``[0, horizon]``.

    :meth:`prepare` gives its per-rollout constants, :meth:`sample` the reference at ``t``
    as rows (what the closed loop uses); calling it at ``t`` gives a :class:`RefSample` of
    arrays of shape (2,).
    """

    horizon: float = eqx.field(static=True)

    def prepare(self):
        return {}

    @abc.abstractmethod
    def sample(self, k, t) -> RefSample: ...

    def __call__(self, t) -> RefSample:
        r = self.sample(self.prepare(), t)
        return RefSample(unpair(*r.P), unpair(*r.dP), unpair(*r.ddP))

    @property
    @abc.abstractmethod
    def start(self): ...


def _quintic_profile(t, inv_move_time):
    tau = jnp.clip(t * inv_move_time, 0.0, 1.0)
    s = tau**3 * (10.0 + tau * (-15.0 + 6.0 * tau))
    ds = 30.0 * tau**2 * (1.0 - tau) ** 2 * inv_move_time
    dds = 60.0 * tau * (1.0 - tau) * (1.0 - 2.0 * tau) * inv_move_time**2
    return s, ds, dds


class Quintic(AbstractTrajectory):
    """Fifth-order move from ``P0`` to ``P1`` in ``move_time``, held until ``horizon``."""

    P0: jnp.ndarray
    P1: jnp.ndarray
    move_time: jnp.ndarray

    def __init__(self, P0, P1, move_time=1.0, horizon=2.0):
        self.P0 = jnp.asarray(P0, dtype=float)
        self.P1 = jnp.asarray(P1, dtype=float)
        self.move_time = jnp.asarray(move_time, dtype=float)
        self.horizon = float(horizon)

    def prepare(self):
        P0, P1 = pair(self.P0), pair(self.P1)
        return dict(P0=P0, d=(P1[0] - P0[0], P1[1] - P0[1]), imt=1.0 / self.move_time)

    def sample(self, k, t):
        s, ds, dds = _quintic_profile(t, k["imt"])
        P0, d = k["P0"], k["d"]
        return RefSample(each(lambda p, d_: p + d_ * s, P0, d), each(lambda d_: d_ * ds, d),
                         each(lambda d_: d_ * dds, d))

    @property
    def start(self):
        return self.P0


class Path(AbstractTrajectory):
    """A user's time-parametrised path ``fn(t) -> (x, y)``; derivatives by forward-mode AD."""

    fn: Callable = eqx.field(static=True)

    def __init__(self, fn, horizon=2.0):
        self.fn = fn
        self.horizon = float(horizon)

    def sample(self, k, t):
        t = jnp.asarray(t, dtype=float)
        f = lambda s: jnp.asarray(self.fn(s), dtype=float)
        df = lambda s: jax.jvp(f, (s,), (jnp.ones_like(s),))[1]
        P, dP = jax.jvp(f, (t,), (jnp.ones_like(t),))
        ddP = jax.jvp(df, (t,), (jnp.ones_like(t),))[1]
        return RefSample(tuple(rows(P)), tuple(rows(dP)), tuple(rows(ddP)))

    @property
    def start(self):
        return jnp.asarray(self.fn(jnp.asarray(0.0)), dtype=float)


class Hold(AbstractTrajectory):
    """The reference frozen at ``P``."""

    P: jnp.ndarray

    def __init__(self, P, horizon=2.0):
        self.P = jnp.asarray(P, dtype=float)
        self.horizon = float(horizon)

    def prepare(self):
        return dict(P=pair(self.P))

    def sample(self, k, t):
        zero = each(lambda p: jnp.zeros_like(p), k["P"])
        return RefSample(k["P"], zero, zero)

    @property
    def start(self):
        return self.P


# MODEL.md's T1-T4: (P0, P1, move_time); horizon 2 s.
PAPER_TRAJECTORIES = {
    "T1": ((-0.04, 0.025), (0.04, 0.025), 1.0),
    "T2": ((-0.04, 0.060), (0.04, 0.060), 1.0),
    "T3": ((-0.04, 0.025), (-0.04, 0.060), 1.0),
    "T4": ((0.04, 0.060), (0.04, 0.025), 1.0),
}
TRAJECTORY_MEANING = {
    "T1": "low, near the low singularity",
    "T2": "high, near the high singularity",
    "T3": "left, vertical (up)",
    "T4": "right, vertical (down)",
}


def paper_trajectory(name: str, horizon: float = 2.0) -> Quintic:
    """T1, T2, T3 or T4 of MODEL.md."""
    key = str(name).upper()
    if key not in PAPER_TRAJECTORIES:
        raise ConfigError(
            f"unknown trajectory {name!r}; allowed: {', '.join(PAPER_TRAJECTORIES)} "
            "(or give --from X,Y --to X,Y)"
        )
    P0, P1, tm = PAPER_TRAJECTORIES[key]
    return Quintic(P0, P1, tm, horizon)


def check_reference(params, traj: AbstractTrajectory, samples: int = 2001):
    """Refuse, before any simulation, a reference that leaves the workspace.

    Raises :class:`WorkspaceError` naming the first time and pose where it does.
    """
    if not np.isfinite(traj.horizon) or traj.horizon <= 0:
        raise WorkspaceError(f"horizon = {traj.horizon} s must be finite and > 0")
    if isinstance(traj, Quintic):
        mt = float(traj.move_time)
        if not np.isfinite(mt) or mt <= 0:
            raise WorkspaceError(f"move_time = {mt} s must be finite and > 0")
    ts = np.linspace(0.0, traj.horizon, samples)
    Ps = np.asarray(jax.vmap(lambda t: traj(t).P)(jnp.asarray(ts)))
    flags = np.asarray(pose_flags(params, jnp.asarray(Ps)))
    outside_x = np.abs(Ps[:, 0]) > float(params.x_max)
    bad = np.flatnonzero((flags != 0) | outside_x | ~np.all(np.isfinite(Ps), axis=1))
    # Only the first offending sample needs the full message.
    for t, P in zip(ts[bad[:1]], Ps[bad[:1]]):
        try:
            check_pose(params, P, "reference", x_limit=True)
        except WorkspaceError as err:
            raise WorkspaceError(f"the reference leaves the workspace at t = {t:.4g} s: {err}") from None
    return traj
