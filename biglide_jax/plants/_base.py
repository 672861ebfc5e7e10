"""The one interface every plant implements, so any controller runs on any plant."""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

from ..model._kinematics import pose_flags
from ..model._params import Params


class Measurement(eqx.Module):
    """What a controller sees: the pose, its velocity, and the joint positions/velocities."""

    P: jnp.ndarray
    dP: jnp.ndarray
    q: jnp.ndarray
    dq: jnp.ndarray


class AbstractPlant(eqx.Module):
    """A plant: a flat state ``[positions, velocities]`` and its vector field given a force.

    ``params`` and ``dm`` are pytree leaves (a batch of perturbed plants vmaps over them);
    every option that changes the equations is a static field.
    """

    params: Params
    dm: jnp.ndarray

    n_pos: ClassVar[int]

    @property
    def state_size(self) -> int:
        return 2 * self.n_pos

    @abc.abstractmethod
    def vector_field(self, state, force):
        """d(state)/dt under the actuator forces ``force``."""

    @abc.abstractmethod
    def measure(self, state) -> Measurement:
        """What the controllers see (MODEL.md's measurement option)."""

    def measure_at(self, t, state) -> Measurement:
        """The measurement at time ``t``; plants with a time-varying sensor model override it."""
        return self.measure(state)

    @abc.abstractmethod
    def end_effector(self, state):
        """The true end-effector pose P (the criteria always use it)."""

    @abc.abstractmethod
    def actuator_positions(self, state):
        """Cart (actuator) positions, for the stroke check."""

    @abc.abstractmethod
    def rest_state(self, P0):
        """The plant's own static equilibrium at pose P0 under gravity (velocities zero)."""

    @abc.abstractmethod
    def holding_force(self, P0):
        """The constant actuator forces that keep :meth:`rest_state` at rest."""

    def for_root_solve(self) -> "AbstractPlant":
        """The same plant with a single-valued force law at rest (used by equilibrium solves)."""
        return self

    def failure_flags(self, state):
        """Integer failure bits of a state (0: fine): workspace, stroke, non-finite."""
        P = self.end_effector(state)
        flags = pose_flags(self.params, P, self.actuator_positions(state))
        nonfinite = ~jnp.all(jnp.isfinite(state))
        return flags | (FLAG_NONFINITE * nonfinite).astype(jnp.int32)


FLAG_NONFINITE = 8

