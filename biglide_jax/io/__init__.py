"""Output helpers: JSON-safe values and figures (drawn without pyplot)."""

from ._json import jsonable
from ._plotting import COLORS, capacity_figure, criteria_bars, new_figure, response_figure, simulation_figure

__all__ = ["COLORS", "capacity_figure", "criteria_bars", "jsonable", "new_figure", "response_figure",
           "simulation_figure"]
