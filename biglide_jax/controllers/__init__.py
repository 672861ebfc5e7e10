"""Controllers: pure laws ``force(gains, measurement, reference, state)`` for any plant."""

from __future__ import annotations

from .._errors import ConfigError, GainError
from ._base import SIGN_MODES, AbstractController, Gains, switching
from ._constraint import DEFAULT_EPS_FLOOR, DEFAULT_SWITCHING_MAX, AbstractParameterisation
from ._cascade import Cascade, CascadeGains, CascadeParameterisation
from ._composite import Composite, CompositeGains, CompositeParameterisation
from ._ctc import CTC, CTCGains, CTCParameterisation
from ._joint import FAST_DAMPING, FAST_RATIO, fast_rule
from ._pid import PIDGains, PIDJoint, PIDOp, PIDParameterisation
from ._smc import (
    DEFAULT_EPS, DEFAULT_SWITCHING_GAIN, SMC, SMCBackstepping, SMCBSGains, SMCBSParameterisation,
    SMCGains, SMCParameterisation, payload_demand,
)

CONTROLLERS: dict[str, type[AbstractController]] = {
    c.name: c for c in (PIDJoint, PIDOp, CTC, SMC, SMCBackstepping)
}
CONTROLLERS[Composite.name] = Composite  # beyond the paper: elastic-aware (issue 13)
CONTROLLERS[Cascade.name] = Cascade  # beyond the paper: elastic-aware (issue 13)

# The paper's five laws (its study and claims) and the elastic-aware ones beside them.
PAPER_CONTROLLERS: tuple[str, ...] = ("pid-joint", "pid-op", "ctc", "smc", "smc-bs")
ELASTIC_CONTROLLERS: tuple[str, ...] = tuple(c for c in CONTROLLERS if c not in PAPER_CONTROLLERS)


def design_measurement(name: str) -> str:
    """The elastic plant's measurement a controller is designed for: ``both`` (motor and
    link encoders) for the elastic-aware laws, ``link`` for the paper's."""
    return "both" if name in ELASTIC_CONTROLLERS else "link"

DEFAULT_OMEGA = 10.0  # rad/s, the paper's "reasonable" bandwidth


def controller_class(name: str) -> type[AbstractController]:
    if name not in CONTROLLERS:
        raise ConfigError(f"unknown controller {name!r}; allowed: {', '.join(CONTROLLERS)}")
    return CONTROLLERS[name]


def make_controller(name: str, model, sign: str = "tanh") -> AbstractController:
    """The controller called ``name`` using the nominal ``model``."""
    if sign not in SIGN_MODES:
        raise ConfigError(f"unknown sign mode {sign!r}; allowed: {', '.join(SIGN_MODES)}")
    return controller_class(name)(model, sign)


def check_omega(omega, omega_r, allow_above: bool = False) -> float:
    """Refuse a design bandwidth above omega_r / 2 (the paper's rule) unless allowed."""
    try:
        omega = float(omega)
    except (TypeError, ValueError):
        raise GainError(f"omega = {omega!r} is not a number") from None
    if not omega > 0 or omega != omega or omega == float("inf"):
        raise GainError(f"omega = {omega} rad/s must be finite and > 0")
    limit = 0.5 * float(omega_r)
    if omega > limit and not allow_above:
        raise GainError(
            f"omega = {omega:g} rad/s exceeds omega_r/2 = {limit:g} rad/s (the resonance limits "
            "the bandwidth); pass allow_above (CLI: --allow-fast) to use it anyway"
        )
    return omega


__all__ = [
    "AbstractController", "AbstractParameterisation", "CONTROLLERS", "CTC", "CTCGains",
    "Cascade", "CascadeGains", "CascadeParameterisation", "Composite", "CompositeGains",
    "CompositeParameterisation", "ELASTIC_CONTROLLERS", "FAST_DAMPING", "FAST_RATIO",
    "PAPER_CONTROLLERS", "design_measurement", "fast_rule",
    "CTCParameterisation", "DEFAULT_EPS", "DEFAULT_EPS_FLOOR", "DEFAULT_OMEGA",
    "DEFAULT_SWITCHING_GAIN", "DEFAULT_SWITCHING_MAX", "Gains", "PIDGains", "PIDJoint", "PIDOp",
    "PIDParameterisation", "SIGN_MODES", "SMC", "SMCBSGains", "SMCBSParameterisation",
    "SMCBackstepping", "SMCGains", "SMCParameterisation", "check_omega", "controller_class",
    "make_controller", "payload_demand", "switching",
]
