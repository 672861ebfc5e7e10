"""Plants: the rigid and the elastic Biglide, friction laws, a sensor model, the modes."""

from ._base import AbstractPlant, Limits, Measurement
from ._elastic import MEASUREMENTS, ElasticPlant
from ._friction import FRICTION_LAWS, exact_friction, smooth_friction, stribeck_magnitude
from ._registry import FRICTIONS, PLANTS, check_payload, make_plant, make_plants
from ._rigid import RigidPlant
from ._sensed import SensedPlant

__all__ = [
    "AbstractPlant", "ElasticPlant", "FRICTIONS", "FRICTION_LAWS", "Limits", "MEASUREMENTS",
    "Measurement", "PLANTS", "RigidPlant", "SensedPlant", "check_payload", "exact_friction",
    "make_plant", "make_plants", "smooth_friction", "stribeck_magnitude",
]
