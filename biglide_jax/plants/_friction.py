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

import jax.numpy as jnp

# Karnopp band and the time constant with which a stuck cart's residual velocity decays.
V_STICK = 1e-4  # m/s
TAU_STICK = 1e-3  # s


def stribeck_magnitude(params, v):
    return params.Gfc + (params.Gfs - params.Gfc) * jnp.exp(-((v / params.vs) ** 2))


def smooth_friction(params, v, applied):
    """tanh-smoothed Stribeck friction; ``applied`` (the net other force) is unused."""
    del applied
    return stribeck_magnitude(params, v) * jnp.tanh(v / params.v_eps)


def exact_friction(params, v, applied):
    """Karnopp stick-slip: ``applied`` is the net force on the cart without friction."""
    slip = stribeck_magnitude(params, v) * jnp.sign(v)
    stick = jnp.clip(applied + params.m_a * v / TAU_STICK, -params.Gfs, params.Gfs)
    return jnp.where(jnp.abs(v) < V_STICK, stick, slip)
