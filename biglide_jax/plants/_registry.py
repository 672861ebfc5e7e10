"""The plants by name, as the studies and the command line choose them."""

from __future__ import annotations

import math

from .._errors import ConfigError, ParameterError
from ._elastic import MEASUREMENTS, ElasticPlant
from ._friction import FRICTION_LAWS
from ._rigid import RigidPlant

PLANTS = {"elastic": ElasticPlant, "rigid": RigidPlant}
FRICTIONS = tuple(FRICTION_LAWS)


def check_payload(dm) -> float:
    """``dm`` as a float, refused unless finite and >= 0 (kg)."""
    try:
        dm = float(dm)
    except (TypeError, ValueError):
        raise ParameterError(f"payload dm = {dm!r} is not a number") from None
    if not math.isfinite(dm) or dm < 0:
        raise ParameterError(f"payload dm = {dm} kg is invalid: must be finite and >= 0")
    return dm


def make_plant(params, kind: str = "elastic", dm: float = 0.0, *, measurement: str = "link",
               friction: str = "smooth"):
    """The ``elastic`` (default) or ``rigid`` plant carrying payload ``dm``.

    The rigid plant has ideal sensing and no friction: ``measurement`` and ``friction``
    apply to the elastic plant only."""
    dm = check_payload(dm)
    if kind == "elastic":
        return ElasticPlant(params, dm, friction=friction, measurement=measurement)
    if kind == "rigid":
        return RigidPlant(params, dm)
    raise ConfigError(f"unknown plant {kind!r}; allowed: {', '.join(PLANTS)}")
