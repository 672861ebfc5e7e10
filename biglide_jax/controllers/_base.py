"""The controller interface, per-axis gain pytrees, and the switching functions."""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar, Mapping

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._errors import ConfigError, GainError
from .._rows import computed_once, each, pair, rows, stack_rows, unpair
from ..model._dynamics import inverse_dynamics_rows, linkage
from ..model._kinematics import strut
from ..model._params import Params, as_jnp
from ..plants import Measurement
from ..trajectories import RefSample

SIGN_MODES = ("exact", "tanh", "sat")


def switch(S, inv_eps, mode: str):
    """sgn(S) of eq. 29 (``exact``), ``tanh(S/eps)``, or the saturation ``sat(S/eps)``,
    given ``1/eps`` (computed once per rollout); elementwise."""
    if mode == "exact":
        return jnp.sign(S)
    if mode == "tanh":
        return jnp.tanh(S * inv_eps)
    if mode == "sat":
        return jnp.clip(S * inv_eps, -1.0, 1.0)
    raise ConfigError(f"unknown sign mode {mode!r}; allowed: {', '.join(SIGN_MODES)}")


def switching(S, eps, mode: str):
    """:func:`switch` with the boundary-layer width ``eps`` itself."""
    return switch(S, 1.0 / jnp.asarray(eps), mode)


def computed_force(L, meas, acc):
    """Gamma = M(P^) acc + N(P^, dP^): the nominal model's inverse dynamics at the measured
    pose (computed torque, and both sliding mode laws)."""
    y = meas.P[1]
    # each component of acc is read by both components of the force
    return inverse_dynamics_rows(L, y, meas.dP[1], strut(L.a2, y), computed_once(acc))


class Gains(eqx.Module):
    """Per-axis gains (every field a 2-vector). Subclasses list their fields as ``KEYS``."""

    KEYS: ClassVar[tuple[str, ...]] = ()

    def as_dict(self) -> dict[str, list[float]]:
        return {k: np.asarray(getattr(self, k), dtype=float).tolist() for k in self.KEYS}

    @classmethod
    def from_mapping(cls, data: Mapping, base: "Gains | None" = None, source: str = "gains"):
        """Gains from ``{key: scalar or [x, y]}``; missing keys are taken from ``base``."""
        if not isinstance(data, Mapping):
            raise GainError(f"{source}: expected an object of gain keys, got {type(data).__name__}")
        unknown = sorted(set(data) - set(cls.KEYS))
        if unknown:
            raise GainError(
                f"{source}: unknown gain key(s) {', '.join(unknown)}; allowed: {', '.join(cls.KEYS)}"
            )
        values = {}
        for k in cls.KEYS:
            if k in data:
                values[k] = _per_axis(k, data[k], source, cls.KEYS)
            elif base is not None:
                values[k] = jnp.asarray(getattr(base, k), dtype=float)
            else:
                raise GainError(f"{source}: missing gain key {k!r}; required: {', '.join(cls.KEYS)}")
        return cls(**values)

    def check(self, source: str = "gains"):
        """Refuse negative or non-finite gains (outside jit)."""
        for k in self.KEYS:
            _per_axis(k, np.asarray(getattr(self, k)).tolist(), source, self.KEYS)
        return self

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)


def _per_axis(key, value, source, keys=()):
    where = f"{source}: gain {key}"
    hint = f" (gain keys: {', '.join(keys)})" if keys else ""
    if isinstance(value, (str, bytes, bool)) or (
            isinstance(value, (list, tuple)) and any(isinstance(v, (str, bytes, bool)) for v in value)):
        raise GainError(f"{where} = {value!r} is not a number{hint}")
    arr = np.asarray(value, dtype=object)
    if arr.ndim == 0:
        arr = np.array([value, value], dtype=object)
    if arr.shape != (2,):
        raise GainError(f"{where} = {value!r} must be a number or a list [x, y]{hint}")
    try:
        v = np.array([float(a) for a in arr])
    except (TypeError, ValueError):
        raise GainError(f"{where} = {value!r} is not a number{hint}") from None
    if not np.all(np.isfinite(v)):
        raise GainError(f"{where} = {value!r} must be finite{hint}")
    if np.any(v < 0):
        raise GainError(f"{where} = {value!r} must be >= 0{hint}")
    if key == "eps" and np.any(v <= 0):
        raise GainError(f"{where} = {value!r} must be > 0 (it divides S){hint}")
    return jnp.asarray(v)


class AbstractController(eqx.Module):
    """A control law, written once on rows (``biglide_jax._rows``).

    :meth:`prepare` turns the gains (and the nominal model) into per-rollout constants;
    :meth:`law` maps ``(constants, measurement, reference, controller state)`` to
    ``(force, d state/dt)``, all as rows of any batch shape; :meth:`force` is the same law
    on the arrays of one member. ``model`` is the nominal model the law uses (MODEL.md:
    the paper's masses, no payload); ``sign`` is how ``sgn`` is evaluated; ``n_state`` is
    the size of the controller's own state (integrators). ``parameterisation`` is the
    class (a ``controllers._constraint.AbstractParameterisation``) that maps the tuner's raw
    parameters to gains within the pole bound; a controller without one cannot be tuned.
    """

    # Array leaves (not Python floats), so jit traces the model instead of baking it in.
    model: Params = eqx.field(converter=as_jnp)
    sign: str = eqx.field(static=True, default="tanh")

    name: ClassVar[str]
    gains_type: ClassVar[type]
    parameterisation: ClassVar[type | None] = None
    n_state: ClassVar[int] = 0
    # whether the law switches (sgn(S)): then ``sign = "exact"`` makes it discontinuous
    uses_sign: ClassVar[bool] = False

    @property
    def discontinuous(self) -> bool:
        """True when the force jumps across a switching surface (the exact sign): no fixed
        step converges there at the order of its method, so the fast engine does not try."""
        return self.uses_sign and self.sign == "exact"

    def __check_init__(self):
        if self.sign not in SIGN_MODES:
            raise ConfigError(f"unknown sign mode {self.sign!r}; allowed: {', '.join(SIGN_MODES)}")

    def prepare(self, gains) -> dict:
        """The nominal model's constants ``L`` and the gains as pairs of rows ``g[key]``
        (with ``g["ieps"] = 1/eps`` for a boundary layer)."""
        g = {key: pair(getattr(gains, key)) for key in gains.KEYS}
        if "eps" in g:
            g["ieps"] = each(lambda e: 1.0 / e, g["eps"])
        return dict(L=linkage(self.model), g=g)

    @abc.abstractmethod
    def law(self, k, meas: Measurement, ref: RefSample, state):
        """The actuator forces and the controller state's rate, as rows."""

    def force(self, gains, meas: Measurement, ref: RefSample, state):
        """:meth:`law` on one member: arrays in, ``(force (2,), d state/dt (n_state,))`` out."""
        F, dc = self.law(self.prepare(gains), meas.as_rows(), ref.as_rows(), rows(state))
        return unpair(*F), (stack_rows(dc) if dc else state)

    @abc.abstractmethod
    def default_gains(self, omega: float, P0) -> Gains:
        """Pole placement at ``omega`` (MODEL.md), effective masses at start pose ``P0``."""

    @abc.abstractmethod
    def poles(self, gains, P0) -> np.ndarray:
        """Nominal closed-loop poles, an array [axis, pole] (complex)."""

    def init_state(self):
        return jnp.zeros(self.n_state)

    def for_root_solve(self) -> "AbstractController":
        """A single-valued version for equilibrium solves (the exact sign is set-valued at 0)."""
        if self.sign == "exact":
            return dataclasses.replace(self, sign="tanh")
        return self
