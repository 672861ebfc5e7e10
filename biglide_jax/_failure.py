"""The failure bits of a rollout, in one place: each reason a bit of ``Rollout.failure``."""

from __future__ import annotations

FLAG_LOW = 1  # y <= y_min: at or past the low singularity margin
FLAG_HIGH = 2  # y >= a - y_margin: at or past the high singularity margin
FLAG_STROKE = 4  # an actuator outside |q| <= stroke
FLAG_NONFINITE = 8  # the state stopped being finite
FLAG_SOLVER = 16  # the solver gave up (too many steps)
FLAG_NO_EQUILIBRIUM = 32  # no closed-loop rest state holds the start pose

FAILURE_REASONS = {
    FLAG_LOW: "low_singularity",
    FLAG_HIGH: "high_singularity",
    FLAG_STROKE: "stroke",
    FLAG_NONFINITE: "nonfinite",
    FLAG_SOLVER: "solver",
    FLAG_NO_EQUILIBRIUM: "no_equilibrium",
}
FAILURE_TEXT = {
    "low_singularity": "the end effector reached the low-singularity margin (y <= y_min)",
    "high_singularity": "the end effector reached the high-singularity margin (y >= a - y_margin)",
    "stroke": "an actuator left its stroke (|q_a| > stroke)",
    "nonfinite": "the state stopped being finite",
    "solver": "the solver gave up (too many steps or step size too small)",
    "no_equilibrium": "no closed-loop rest state holding the start pose exists in the workspace",
}


def failure_reason(code) -> str:
    """The failure code as a ``+``-joined list of reasons ("" when stable)."""
    code = int(code)
    return "+".join(name for bit, name in FAILURE_REASONS.items() if code & bit)
