"""The rigid plant: the nominal model with ``m + dm``, ideal measurement, no friction."""

from __future__ import annotations

import jax.numpy as jnp

from ..model._dynamics import forward_dynamics_rows, linkage, nonlinear_forces
from ..model._kinematics import igm_rows, joint_velocity_rows, strut
from ..model._params import as_jnp
from ._base import AbstractPlant, Measurement, limits


class RigidPlant(AbstractPlant):
    """State ``[x, y, dx, dy]``; Gamma = M(P) ddP + N(P, dP) with the platform mass m + dm."""

    n_pos = 2

    def __init__(self, params, dm=0.0):
        self.params = as_jnp(params)
        self.dm = jnp.asarray(dm, dtype=float)

    def prepare(self):
        return dict(L=linkage(self.params, self.dm), limits=limits(self.params))

    def field(self, k, x, force):
        P, dP = x[:2], x[2:]
        geo = strut(k["L"].a2, P[1])
        return tuple(dP) + forward_dynamics_rows(k["L"], P[1], dP[1], geo, force)

    def sense(self, k, t, x):
        P, dP = x[:2], x[2:]
        C, iC, _ = strut(k["L"].a2, P[1])
        return Measurement(P, dP, igm_rows(C, P[0]), joint_velocity_rows(P[1], iC, *dP))

    def pose(self, k, x):
        return x[:2]

    def carts(self, k, x):
        return igm_rows(strut(k["L"].a2, x[1])[0], x[0])

    def rest_state(self, P0):
        P0 = jnp.asarray(P0, dtype=float)
        return jnp.concatenate([P0, jnp.zeros(2)])

    def holding_force(self, P0):
        return nonlinear_forces(self.params, jnp.asarray(P0, dtype=float), jnp.zeros(2), self.dm)
