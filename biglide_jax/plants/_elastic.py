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

from .._errors import ConfigError
from .._rows import computed_once, each, rows, unpair
from ..model._dynamics import forward_dynamics_rows, linkage, nonlinear_forces, operational_inertia
from ..model._kinematics import (
    dgm_rows, igm, igm_rows, joint_velocity_rows, operational_velocity_rows, strut,
)
from ..model._params import as_jnp
from ._base import AbstractPlant, Measurement, limits
from ._friction import FRICTION_LAWS, friction_constants

MEASUREMENTS = ("link", "motor", "both")
# link: the linkage side (P, dP and q = IGM(P)); motor: the actuator encoders only
# (P_hat = DGM(q_a)); both: the two read together (the link side as with link, plus the
# motor encoders in Measurement.qa, dqa: the joint deflection and its rate follow).


class ElasticPlant(AbstractPlant):
    """Elastic joints, actuator masses and Stribeck friction; ``link``, ``motor`` or ``both``
    sensing (:data:`MEASUREMENTS`)."""

    n_pos = 4
    friction: str = eqx.field(static=True)
    measurement: str = eqx.field(static=True)
    gravity: bool = eqx.field(static=True)

    def __init__(self, params, dm=0.0, *, friction="smooth", measurement="link", gravity=True):
        if friction not in FRICTION_LAWS:
            raise ConfigError(f"unknown friction {friction!r}; allowed: {', '.join(FRICTION_LAWS)}")
        if measurement not in MEASUREMENTS:
            raise ConfigError(
                f"unknown measurement {measurement!r}; allowed: {', '.join(MEASUREMENTS)}"
            )
        self.params = as_jnp(params if gravity else params.replace(g=0.0))
        self.dm = jnp.asarray(dm, dtype=float)
        self.friction = friction
        self.measurement = measurement
        self.gravity = gravity

    def prepare(self):
        p = self.params
        return dict(L=linkage(p, self.dm, without_actuators=True), k_t=p.k_t, b_t=p.b_t, b=p.b,
                    ima=1.0 / p.m_a, friction=friction_constants(p), limits=limits(p))

    def _link(self, k, x):
        """The strut geometry at the link pose, and the joint side of the springs q, dq."""
        P, dP = x[2:4], x[6:8]
        geo = strut(k["L"].a2, P[1])
        return geo, igm_rows(geo[0], P[0]), joint_velocity_rows(P[1], geo[1], *dP)

    def _spring(self, k, x, q, dq):
        return each(lambda qa, q_, dqa, dq_: k["k_t"] * (qa - q_) + k["b_t"] * (dqa - dq_),
                    x[0:2], q, x[4:6], dq)

    def field(self, k, x, force):
        P, dqa, dP = x[2:4], x[4:6], x[6:8]
        geo, q, dq = self._link(k, x)
        # read by both carts' and both link accelerations
        gt = computed_once(self._spring(k, x, q, dq))
        applied = each(lambda F, v, g: F - k["b"] * v - g, force, dqa, gt)
        law = FRICTION_LAWS[self.friction]
        if law is None:
            ddqa = each(lambda a: a * k["ima"], applied)
        else:
            ddqa = each(lambda a, v: (a - law(k["friction"], v, a)) * k["ima"], applied, dqa)
        ddP = forward_dynamics_rows(k["L"], P[1], dP[1], geo, gt)
        return tuple(dqa) + tuple(dP) + ddqa + ddP

    def sense(self, k, t, x):
        qa, dqa = x[0:2], x[4:6]
        if self.measurement in ("link", "both"):
            _, q, dq = self._link(k, x)
            if self.measurement == "both":
                return Measurement(x[2:4], x[6:8], q, dq, tuple(qa), tuple(dqa))
            return Measurement(x[2:4], x[6:8], q, dq)
        Ph = dgm_rows(k["L"].a2, *qa)
        Ch, _, iyh = strut(k["L"].a2, Ph[1])
        return Measurement(Ph, operational_velocity_rows(Ch, iyh, *dqa), qa, dqa)

    def pose(self, k, x):
        return x[2:4]

    def carts(self, k, x):
        return x[0:2]

    def joint_force(self, state):
        """Gamma_t, the force each elastic joint transmits to the linkage."""
        k, x = self.prepare(), rows(state)
        _, q, dq = self._link(k, x)
        return unpair(*self._spring(k, x, q, dq))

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
        p = self.params
        qa, P, dqa, dP = state[0:2], state[2:4], state[4:6], state[6:8]
        Ms = operational_inertia(p, P, self.dm, linkage=True)
        kinetic = 0.5 * p.m_a * jnp.sum(dqa**2) + 0.5 * dP @ Ms @ dP
        spring = 0.5 * p.k_t * jnp.sum((qa - igm(p, P)) ** 2)
        lam = (p.ms1 + p.ms2) / p.a
        potential = (p.m + self.dm + lam) * p.g * P[1]
        return kinetic + spring + potential
