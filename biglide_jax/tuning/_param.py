"""The tuner's pole-constrained parameterisation of a controller.

Each tunable controller class names its parameterisation (a subclass of
:class:`~biglide_jax.controllers.AbstractParameterisation`, written beside the
controller) in its ``parameterisation`` class variable; :func:`make_parameterisation`
builds it for a controller object, and :data:`FAMILIES` lists the registered
controllers that have one.
"""

from __future__ import annotations

from .._errors import ConfigError
from ..controllers import (
    CONTROLLERS, DEFAULT_EPS_FLOOR, DEFAULT_SWITCHING_MAX, AbstractController, AbstractParameterisation,
)

FAMILIES = tuple(name for name, cls in CONTROLLERS.items() if cls.parameterisation is not None)


def make_parameterisation(controller: AbstractController, radius: float, *, strict: bool = False,
                          tune_eps: bool = False, eps_floor: float = DEFAULT_EPS_FLOOR,
                          switching_max: float = DEFAULT_SWITCHING_MAX,
                          poses: tuple = ()) -> AbstractParameterisation:
    """The parameterisation of ``controller``'s class with pole bound ``radius`` (rad/s).

    ``strict`` also counts a switching term's linear gain, ``tune_eps`` adds a raw column
    for the tanh width above ``eps_floor``, ``switching_max`` bounds the switching gain in
    the default mode, and ``poses`` are the start poses at which pose-dependent families
    must be feasible. A controller class without a ``parameterisation`` is refused.
    """
    cls = getattr(type(controller), "parameterisation", None)
    if cls is None:
        name = getattr(controller, "name", type(controller).__name__)
        raise ConfigError(f"no tuning parameterisation for controller {name!r} (its class sets no "
                          f"`parameterisation`); tunable: {', '.join(FAMILIES)}")
    if not (isinstance(cls, type) and issubclass(cls, AbstractParameterisation)):
        raise ConfigError(f"controller {controller.name!r}: its parameterisation {cls!r} is not an "
                          "AbstractParameterisation subclass")
    return cls(controller, radius, strict=strict, tune_eps=tune_eps, eps_floor=eps_floor,
               switching_max=switching_max, poses=tuple(poses))


__all__ = ["DEFAULT_EPS_FLOOR", "DEFAULT_SWITCHING_MAX", "FAMILIES", "make_parameterisation"]
