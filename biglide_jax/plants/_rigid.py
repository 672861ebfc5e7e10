"""The rigid plant: the nominal model with ``m + dm``, ideal measurement, no friction."""

from __future__ import annotations

import jax.numpy as jnp

from ..model._dynamics import forward_dynamics, nonlinear_forces
from ..model._params import as_jnp
from ..model._kinematics import igm, joint_velocity
from ._base import AbstractPlant, Measurement


class RigidPlant(AbstractPlant):
    """State ``[x, y, dx, dy]``; Gamma = M(P) ddP + N(P, dP) with the platform mass m + dm."""

    n_pos = 2

    def __init__(self, params, dm=0.0):
        self.params = as_jnp(params)
        self.dm = jnp.asarray(dm, dtype=float)

    def vector_field(self, state, force):
        P, dP = state[:2], state[2:]
        ddP = forward_dynamics(self.params, P, dP, force, self.dm)
        return jnp.concatenate([dP, ddP])

    def measure(self, state):
        P, dP = state[:2], state[2:]
        return Measurement(P, dP, igm(self.params, P), joint_velocity(self.params, P, dP))

    def end_effector(self, state):
        return state[:2]

    def actuator_positions(self, state):
        return igm(self.params, state[:2])

    def rest_state(self, P0):
        P0 = jnp.asarray(P0, dtype=float)
        return jnp.concatenate([P0, jnp.zeros(2)])

    def holding_force(self, P0):
        return nonlinear_forces(self.params, jnp.asarray(P0, dtype=float), jnp.zeros(2), self.dm)
