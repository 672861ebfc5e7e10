r"""The simulation plant: actuators joined to the linkage by spring-dampers (eqs. 39-42).

.. math::

    \Gamma = m_a \ddot q_a + b \dot q_a + \Gamma_t + \Gamma_f, \qquad
    \Gamma_t = k_t (q_a - q) + b_t (\dot q_a - \dot q), \quad q = \mathrm{IGM}(P),

    \Gamma_t = M_L(P) \ddot P + N_L(P, \dot P),

where :math:`M_L, N_L` are the rigid model's with :math:`m_i - m_a` and :math:`m + \Delta m`.
State ``[q_a1, q_a2, x, y, dq_a1, dq_a2, dx, dy]``.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from ..model._dynamics import forward_dynamics, nonlinear_forces
from .._errors import ConfigError
from ..model._params import as_jnp
from ..model._kinematics import dgm, igm, joint_velocity, operational_velocity
from ._base import AbstractPlant, Measurement
from ._friction import exact_friction, smooth_friction

FRICTIONS = {"smooth": smooth_friction, "exact": exact_friction, "none": None}
MEASUREMENTS = ("link", "motor")


class ElasticPlant(AbstractPlant):
    """Elastic joints, actuator masses and Stribeck friction; ``link`` or ``motor`` sensing."""

    n_pos = 4
    friction: str = eqx.field(static=True)
    measurement: str = eqx.field(static=True)
    gravity: bool = eqx.field(static=True)

    def __init__(self, params, dm=0.0, *, friction="smooth", measurement="link", gravity=True):
        if friction not in FRICTIONS:
            raise ConfigError(f"unknown friction {friction!r}; allowed: {', '.join(FRICTIONS)}")
        if measurement not in MEASUREMENTS:
            raise ConfigError(
                f"unknown measurement {measurement!r}; allowed: {', '.join(MEASUREMENTS)}"
            )
        self.params = as_jnp(params if gravity else params.replace(g=0.0))
        self.dm = jnp.asarray(dm, dtype=float)
        self.friction = friction
        self.measurement = measurement
        self.gravity = gravity

    def joint_force(self, state):
        """Gamma_t, the force each elastic joint transmits to the linkage."""
        qa, P, dqa, dP = state[0:2], state[2:4], state[4:6], state[6:8]
        p = self.params
        return p.k_t * (qa - igm(p, P)) + p.b_t * (dqa - joint_velocity(p, P, dP))

    def vector_field(self, state, force):
        p = self.params
        P, dqa, dP = state[2:4], state[4:6], state[6:8]
        gt = self.joint_force(state)
        applied = force - p.b * dqa - gt
        law = FRICTIONS[self.friction]
        gf = 0.0 if law is None else law(p, dqa, applied)
        ddqa = (applied - gf) / p.m_a
        ddP = forward_dynamics(p, P, dP, gt, self.dm, linkage=True)
        return jnp.concatenate([dqa, dP, ddqa, ddP])

    def measure(self, state):
        p = self.params
        qa, P, dqa, dP = state[0:2], state[2:4], state[4:6], state[6:8]
        if self.measurement == "link":
            return Measurement(P, dP, igm(p, P), joint_velocity(p, P, dP))
        P_hat = dgm(p, qa)
        return Measurement(P_hat, operational_velocity(p, P_hat, dqa), qa, dqa)

    def end_effector(self, state):
        return state[2:4]

    def actuator_positions(self, state):
        return state[0:2]

    def holding_force(self, P0):
        P0 = jnp.asarray(P0, dtype=float)
        return nonlinear_forces(self.params, P0, jnp.zeros(2), self.dm, linkage=True)

    def rest_state(self, P0):
        """Springs carrying the static load: q_a = IGM(P0) + Gamma_t / k_t."""
        P0 = jnp.asarray(P0, dtype=float)
        qa = igm(self.params, P0) + self.holding_force(P0) / self.params.k_t
        return jnp.concatenate([qa, P0, jnp.zeros(4)])

    def for_root_solve(self):
        # Stick friction makes the rest force set-valued; at rest the smooth law gives zero.
        if self.friction == "exact":
            return ElasticPlant(self.params, self.dm, friction="smooth",
                                measurement=self.measurement, gravity=self.gravity)
        return self

    def energy(self, state):
        """Kinetic + spring + gravity energy (J); conserved when undamped and unforced."""
        from ..model._dynamics import operational_inertia

        p = self.params
        qa, P, dqa, dP = state[0:2], state[2:4], state[4:6], state[6:8]
        Ms = operational_inertia(p, P, self.dm, linkage=True)
        kinetic = 0.5 * p.m_a * jnp.sum(dqa**2) + 0.5 * dP @ Ms @ dP
        spring = 0.5 * p.k_t * jnp.sum((qa - igm(p, P)) ** 2)
        lam = (p.ms1 + p.ms2) / p.a
        potential = (p.m + self.dm + lam) * p.g * P[1]
        return kinetic + spring + potential
