"""Named, validated entry points: build plants, trajectories and gains, run one simulation.

Everything here runs outside jit and raises the library's typed errors on bad input;
the CLI is a thin layer over it. The plant registry (``PLANTS``, ``make_plant``,
``FRICTIONS``, ``MEASUREMENTS``) lives in ``biglide_jax.plants``; it is re-exported here
for the layers above.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

import numpy as np

from .._errors import ConfigError
from ..controllers import DEFAULT_OMEGA, check_omega, make_controller
from ..model._kinematics import check_pose
from ..model._params import Params, paper_params
from ..plants import FRICTIONS, MEASUREMENTS, PLANTS, check_payload, make_plant
from ..sim._batch import stack
from ..sim._engine import engine_labels, run_members
from ..sim._closedloop import FAILURE_TEXT, STARTS, SolverConfig, failure_reason
from ..trajectories._trajectories import AbstractTrajectory, Quintic, check_reference, paper_trajectory

__all__ = ["FRICTIONS", "MEASUREMENTS", "PLANTS", "SimResult", "check_payload", "make_gains", "make_plant",
           "make_trajectory", "simulate"]

def make_trajectory(params: Params, name: str | None = None, *, start=None, end=None,
                    move_time: float = 1.0, horizon: float = 2.0) -> AbstractTrajectory:
    """T1-T4 by ``name``, or a quintic move ``start`` -> ``end``; refused if it leaves the workspace."""
    if name is not None and (start is not None or end is not None):
        raise ConfigError("give either a trajectory name or --from/--to, not both")
    if name is not None:
        traj = paper_trajectory(name, horizon)
    else:
        if start is None or end is None:
            raise ConfigError("give a trajectory name (T1-T4) or both --from X,Y and --to X,Y")
        check_pose(params, start, "start pose", x_limit=True)
        check_pose(params, end, "end pose", x_limit=True)
        traj = Quintic(start, end, move_time, horizon)
    if not float(move_time) > 0:
        raise ConfigError(f"move time {move_time} s must be > 0")
    if isinstance(traj, Quintic) and float(traj.move_time) > traj.horizon:
        raise ConfigError(f"move time {float(traj.move_time)} s exceeds the horizon {traj.horizon} s")
    return check_reference(params, traj)


def make_gains(controller, P0, *, omega: float = DEFAULT_OMEGA, overrides: Mapping | None = None,
               allow_fast: bool = False, omega_r: float | None = None):
    """Pole-placement gains at ``omega`` with ``overrides`` (scalars or [x, y]) applied."""
    limit = float(controller.model.omega_r if omega_r is None else omega_r)
    check_omega(omega, limit, allow_fast)
    base = controller.default_gains(float(omega), P0)
    if overrides:
        return controller.gains_type.from_mapping(overrides, base=base, source="--gains")
    return base


@dataclasses.dataclass
class SimResult:
    """One simulation's criteria, flags and (optionally) time series, as NumPy values."""

    controller: str
    iae: np.ndarray
    isv: np.ndarray
    stable: bool
    failure: str
    t_end: float
    gains: dict
    poles: np.ndarray
    ts: np.ndarray | None = None
    P: np.ndarray | None = None
    P_ref: np.ndarray | None = None
    force: np.ndarray | None = None
    engine: str = "adaptive"  # what gave the criteria: a verified fixed step, or adaptive

    def criteria(self) -> dict:
        """The criteria; ``None`` where the rollout failed (partial values kept apart)."""
        ok = self.stable
        out = dict(iae_x=float(self.iae[0]) if ok else None, iae_y=float(self.iae[1]) if ok else None,
                   isv_1=float(self.isv[0]) if ok else None, isv_2=float(self.isv[1]) if ok else None,
                   stable=ok, failure=self.failure, t_end=self.t_end, engine=self.engine)
        if not ok:
            out["failure_text"] = "; ".join(FAILURE_TEXT[r] for r in self.failure.split("+"))
            out["until_failure"] = dict(iae_x=float(self.iae[0]), iae_y=float(self.iae[1]),
                                        isv_1=float(self.isv[0]), isv_2=float(self.isv[1]))
        return out


def simulate(controller: str = "smc-bs", trajectory: str | AbstractTrajectory = "T1", *,
             params: Params | None = None, plant: str = "elastic", dm: float = 0.0,
             measurement: str = "link", friction: str = "smooth", omega: float = DEFAULT_OMEGA,
             gains: Mapping | None = None, sign: str = "tanh", sample_rate: float | None = None,
             start: str = "equilibrium", solver: SolverConfig = SolverConfig(), n_save: int = 0,
             allow_fast: bool = False, engine="fast") -> SimResult:
    """Simulate one closed loop by names, with every input validated first.

    The criteria and failure come from ``engine`` (:func:`~biglide_jax.sim.run_members`:
    the fast engine verifies its fixed step against the accuracy contract, or falls back
    to the adaptive path); with time series (``n_save`` > 0) both come from one run on the
    adaptive path.

    >>> r = simulate("ctc", "T2", plant="rigid", dm=0.3)
    >>> r.stable, r.criteria()["iae_y"]  # doctest: +SKIP
    """
    params = paper_params() if params is None else params
    if start not in STARTS:
        raise ConfigError(f"unknown start {start!r}; allowed: {', '.join(STARTS)}")
    if sample_rate is not None and not (np.isfinite(sample_rate) and sample_rate > 0):
        raise ConfigError(f"sample rate {sample_rate} Hz must be finite and > 0")
    traj = trajectory if isinstance(trajectory, AbstractTrajectory) else make_trajectory(params, trajectory)
    pl = make_plant(params, plant, dm, measurement=measurement, friction=friction)
    # The controllers use the nominal model: the same parameters, no payload.
    ctrl = make_controller(controller, params, sign)
    g = make_gains(ctrl, traj.start, omega=omega, overrides=gains, allow_fast=allow_fast)
    # Through the batched engine, so a single run equals the same member of any batch
    # (biglide eval) to the last bit; see run_members.
    # With time series asked for, one run on the adaptive path gives them and the criteria.
    r = run_members(stack([pl]), ctrl, stack([g]), stack([traj]), engine=engine, start=start,
                    sample_rate=sample_rate, solver=solver, n_save=n_save)
    code = int(r["failure"][0])
    series = {}
    if n_save > 0:
        series = {k: r[k][0] for k in ("ts", "P", "P_ref", "force")}
    return SimResult(controller=controller, iae=r["iae"][0], isv=r["isv"][0],
                     stable=code == 0, failure=failure_reason(code), t_end=float(r["t_end"][0]),
                     gains=g.as_dict(), poles=ctrl.poles(g, traj.start),
                     engine=engine_labels(engine, r["engine"], r["float32"])[0], **series)

