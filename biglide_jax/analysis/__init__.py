"""Linear analysis: state-space models by automatic differentiation of the simulated field,
and their frequency responses, margins and bandwidth (python-control)."""

from ._frequency import (
    antiresonances, axis_loops, bandwidth, closed_loop_stable, frequency_grid, margin_rows, margins,
    peaks, resonances, response,
)
from ._linear import FORCES, MEASUREMENT, POSE, REFERENCE, LinearModels, controller_ss, linearize, plant_ss

__all__ = [
    "FORCES", "LinearModels", "MEASUREMENT", "POSE", "REFERENCE", "antiresonances", "axis_loops",
    "bandwidth", "closed_loop_stable", "controller_ss", "frequency_grid", "linearize", "margin_rows",
    "margins", "peaks", "plant_ss", "resonances", "response",
]
