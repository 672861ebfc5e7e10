"""References: quintic point-to-point moves, the paper's T1-T4, holds and user paths."""

from ._trajectories import (
    PAPER_TRAJECTORIES, TRAJECTORY_MEANING, AbstractTrajectory, Hold, Path, Quintic, RefSample,
    check_reference, paper_trajectory,
)

__all__ = [
    "AbstractTrajectory", "Hold", "PAPER_TRAJECTORIES", "Path", "Quintic", "RefSample",
    "TRAJECTORY_MEANING", "check_reference", "paper_trajectory",
]
