r"""Stribeck friction on the actuators (paper eq. 41, the stick branch corrected).

Slip: :math:`\Gamma_f = [\Gamma_{fc} + (\Gamma_{fs} - \Gamma_{fc}) e^{-(\dot q_a / v_s)^2}]\,
\mathrm{sign}(\dot q_a)`; stick (:math:`\dot q_a = 0`): :math:`\Gamma_f =
\mathrm{clamp}(\Gamma - \Gamma_t, -\Gamma_{fs}, \Gamma_{fs})`, which holds the cart.

Two variants:

* :func:`smooth_friction` (the default): ``sign`` replaced by ``tanh(v / v_eps)``; with
  the viscous ``b dq_a`` of eq. 39 this is what gradients and adaptive solvers need.
* :func:`exact_friction`: the stick-slip law as a Karnopp model (Karnopp 1985, "Computer
  simulation of stick-slip friction in mechanical dynamic systems"): inside the band
  :math:`|\dot q_a| < v_{stick}` the friction takes whatever value up to
  :math:`\Gamma_{fs}` holds the cart, plus a term that returns the residual velocity to
  zero with time constant ``tau_stick``; outside it, the Stribeck slip law.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp

# Karnopp band and the time constant with which a stuck cart's residual velocity decays.
V_STICK = 1e-4  # m/s
TAU_STICK = 1e-3  # s


class FrictionConstants(NamedTuple):
    """The friction law's numbers, with the reciprocals computed once per rollout."""

    Gfc: Any
    dG: Any  # Gfs - Gfc
    Gfs: Any
    ivs: Any  # 1 / vs
    ive: Any  # 1 / v_eps
    m_a: Any


def friction_constants(params) -> FrictionConstants:
    return FrictionConstants(Gfc=params.Gfc, dG=params.Gfs - params.Gfc, Gfs=params.Gfs,
                             ivs=1.0 / params.vs, ive=1.0 / params.v_eps, m_a=params.m_a)


def _stribeck(k: FrictionConstants, v):
    w = v * k.ivs
    return k.Gfc + k.dG * jnp.exp(-(w * w))


def smooth_law(k: FrictionConstants, v, applied):
    """tanh-smoothed Stribeck friction; ``applied`` (the net other force) is unused."""
    del applied
    return _stribeck(k, v) * jnp.tanh(v * k.ive)


def exact_law(k: FrictionConstants, v, applied):
    """Karnopp stick-slip: ``applied`` is the net force on the cart without friction."""
    slip = _stribeck(k, v) * jnp.sign(v)
    stick = jnp.clip(applied + k.m_a * v / TAU_STICK, -k.Gfs, k.Gfs)
    return jnp.where(jnp.abs(v) < V_STICK, stick, slip)


def stribeck_magnitude(params, v):
    """Gfc + (Gfs - Gfc) exp(-(v / vs)^2), the slip friction's magnitude (N)."""
    return _stribeck(friction_constants(params), v)


def smooth_friction(params, v, applied):
    """:func:`smooth_law` with the constants of ``params``."""
    return smooth_law(friction_constants(params), v, applied)


def exact_friction(params, v, applied):
    """:func:`exact_law` with the constants of ``params``."""
    return exact_law(friction_constants(params), v, applied)


# The friction options of the elastic plant (``none``: no Stribeck term, viscous b only).
FRICTION_LAWS = {"smooth": smooth_law, "exact": exact_law, "none": None}
