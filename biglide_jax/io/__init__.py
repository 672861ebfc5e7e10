"""Output helpers: JSON-safe values, figures (drawn without pyplot; png, pdf or svg), the Bode
figure and the animation of a rollout."""

from ._animate import VIDEO_FORMATS, animate, load_series, spring_deflection
from ._bode import bode_figure
from ._json import jsonable
from ._plotting import (
    COLORS, FIGURE_FORMATS, capacity_figure, criteria_bars, figure_path, new_figure, response_figure,
    save_figure, simulation_figure,
)

__all__ = ["COLORS", "FIGURE_FORMATS", "VIDEO_FORMATS", "animate", "bode_figure", "capacity_figure",
           "criteria_bars", "figure_path", "jsonable", "load_series", "new_figure", "response_figure",
           "save_figure", "simulation_figure", "spring_deflection"]
