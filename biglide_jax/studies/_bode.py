"""The frequency responses behind the paper's rule omega <= omega_r / 2, by name.

:func:`bode` linearises the plant at a pose and payload, and a controller's loop and
closed loop there (:func:`biglide_jax.analysis.linearize`), and returns the numbers
``biglide bode --json`` prints: the plant's resonances (its oscillating poles) and
antiresonances (the zeros of the collocated, motor-side channel ``Gamma_i -> q_a,i``),
the magnitude peaks of the measured channel, the loop-at-a-time gain and phase margins
and the closed loop's bandwidth, with the models for the figure.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

import numpy as np

from ..analysis import (
    LinearModels, antiresonances, bandwidth, closed_loop_stable, frequency_grid, linearize, margins,
    peaks, resonances,
)
from ..controllers import DEFAULT_OMEGA, Gains, make_controller
from ..model._kinematics import check_pose
from ..model._params import Params, paper_params
from ..plants import make_plant
from ._simulate import make_gains


@dataclasses.dataclass
class BodeResult:
    """``summary``: the JSON-ready numbers; ``models``: the loop at the chosen measurement;
    ``plants``: ``{label: StateSpace}`` forces to joint positions, link side and (elastic
    plant) motor side; ``omega``: the frequency grid (rad/s)."""

    summary: dict
    models: LinearModels
    plants: dict
    omega: np.ndarray


def bode(controller: str = "smc-bs", *, params: Params | None = None, pose=None, dm: float = 0.0,
         plant: str = "elastic", measurement: str = "link", friction: str = "none",
         omega: float = DEFAULT_OMEGA, gains: Mapping | Gains | None = None, allow_fast: bool = False,
         sign: str = "tanh", grid=None) -> BodeResult:
    """Frequency analysis of ``controller`` on ``plant`` at ``pose`` (default: the reference
    pose) with payload ``dm``.

    ``gains``: overrides of the pole-placement gains at ``omega`` (``{key: value or [x, y]}``,
    e.g. a tuned ``gains.json``) or a gains pytree. Friction is off by default: the smooth
    Stribeck law's slope at rest (Gfs / v_eps) is an artefact of the smoothing that would
    pose as a large viscous damping.
    """
    params = paper_params() if params is None else params
    P0 = np.array([params.x_ref, params.y_ref] if pose is None else pose, dtype=float)
    check_pose(params, P0)
    ctrl = make_controller(controller, params, sign)
    g = gains if isinstance(gains, Gains) else make_gains(ctrl, P0, omega=omega, overrides=gains,
                                                          allow_fast=allow_fast)
    pl = make_plant(params, plant, dm, measurement=measurement, friction=friction)
    models = linearize(pl, P0, ctrl, g)
    grid = frequency_grid() if grid is None else np.asarray(grid, dtype=float)
    plants = {"link side (Gamma_i -> q_i)": linearize(
        make_plant(params, plant, dm, measurement="link", friction=friction), P0, output="joint").plant}
    if plant == "elastic":
        plants["motor side (Gamma_i -> q_a,i)"] = linearize(
            make_plant(params, plant, dm, measurement="motor", friction=friction), P0, output="joint").plant
    stable, worst = closed_loop_stable(models.closed_loop)
    anti = antiresonances(plants["motor side (Gamma_i -> q_a,i)"]) if plant == "elastic" else []
    summary = dict(
        controller=controller, plant=plant, measurement=measurement, friction=friction,
        pose=P0.tolist(), dm=float(dm), gains=g.as_dict(), omega_r=float(params.omega_r),
        resonances=resonances(models.plant), antiresonances=anti,
        peaks=peaks(models.plant, grid), margins=margins(models.loop),
        bandwidth=bandwidth(models.closed_loop), closed_loop_stable=stable, max_real_pole=worst,
        equilibrium=models.equilibrium_flag == 0,
    )
    return BodeResult(summary=summary, models=models, plants=plants, omega=grid)
