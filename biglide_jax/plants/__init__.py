from ._base import AbstractPlant, Measurement
from ._elastic import ElasticPlant
from ._friction import exact_friction, smooth_friction
from ._rigid import RigidPlant
from ._sensed import SensedPlant

__all__ = ["AbstractPlant", "ElasticPlant", "Measurement", "RigidPlant", "SensedPlant", "exact_friction", "smooth_friction"]
