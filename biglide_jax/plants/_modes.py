r"""Modes of the elastic plant and the calibration of the joint stiffness and damping.

The plant is linearised about its static equilibrium under gravity at a pose, with the
actuator forces held at the constant values that hold it there (free actuators; locking
them would give the anti-resonances instead). In the positions ``z = (q_a, P)`` the
undamped, frictionless linearisation is :math:`\ddot z = -A z` with
:math:`A = -\partial \ddot z / \partial z`, whose eigenvalues are :math:`\omega^2`. It
includes the geometric stiffness of the springs' gravity preload (it enters through
:math:`\partial p / \partial y`). Two eigenvalues are rigid-body ones (near zero: the x
translation exactly, the y one slightly negative because a constant force does not hold
a pose whose mechanical advantage changes); the two largest are the elastic modes.

``k_t`` is calibrated so that the lower elastic mode is ``omega_r`` at the reference
pose with ``dm = 0`` (MODEL.md: the paper's 29 rad/s); ``b_t`` so that this mode's
damping ratio, from the eigenvalues of the damped first-order system, is ``zeta_t``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._errors import ParameterError
from ..model._kinematics import check_pose
from ..model._params import Params, validate
from ._elastic import ElasticPlant


class Modes(eqx.Module):
    """Modal frequencies at one pose and payload."""

    elastic_rad_s: np.ndarray  # the two elastic modes, ascending
    omega_sq: np.ndarray  # all four eigenvalues of A (rad^2/s^2), ascending
    pose: np.ndarray
    dm: float


def _undamped(params: Params) -> Params:
    return params.replace(b=0.0, b_t=0.0)


def _stiffness_matrix(params, pose, dm):
    plant = ElasticPlant(_undamped(params), dm, friction="none")
    x0 = plant.rest_state(pose)
    force = plant.holding_force(pose)

    def accel(z):
        return plant.vector_field(jnp.concatenate([z, jnp.zeros(4)]), force)[4:]

    return -jax.jacfwd(accel)(x0[:4])


@jax.jit
def _omega_sq(params, pose, dm):
    return jnp.sort(jnp.linalg.eigvals(_stiffness_matrix(params, pose, dm)).real)


@jax.jit
def _first_order_eigs(params, pose, dm):
    plant = ElasticPlant(params.replace(b=0.0), dm, friction="none")
    x0 = plant.rest_state(pose)
    force = plant.holding_force(pose)
    A = jax.jacfwd(lambda x: plant.vector_field(x, force))(x0)
    return jnp.linalg.eigvals(A)


def elastic_mode_frequencies(params, pose, dm=0.0):
    """The two elastic modal frequencies (rad/s) at ``pose``; jit- and vmap-friendly."""
    w2 = _omega_sq(params, jnp.asarray(pose, dtype=float), jnp.asarray(dm, dtype=float))
    return jnp.sqrt(jnp.maximum(w2[2:], 0.0))


def modes(params: Params, pose=None, dm: float = 0.0) -> Modes:
    """Modes at ``pose`` (default: the reference pose) with payload ``dm``; checks inputs."""
    pose = np.array([params.x_ref, params.y_ref] if pose is None else pose, dtype=float)
    check_pose(params, pose)
    if not np.isfinite(dm) or dm < 0:
        raise ParameterError(f"payload dm = {dm!r} kg is invalid: must be finite and >= 0")
    w2 = np.asarray(_omega_sq(params, jnp.asarray(pose), jnp.asarray(float(dm))))
    return Modes(np.sqrt(np.maximum(w2[2:], 0.0)), w2, pose, float(dm))


def lower_mode_damping_ratio(params: Params, pose=None, dm: float = 0.0) -> float:
    """Damping ratio -Re(s)/|s| of the lower elastic pair of the damped linearisation."""
    pose = jnp.array([params.x_ref, params.y_ref] if pose is None else pose, dtype=float)
    eig = np.asarray(_first_order_eigs(params, pose, jnp.asarray(float(dm))))
    osc = eig[np.abs(eig.imag) > 1e-6 * np.abs(eig).max()]
    if osc.size == 0:
        raise ParameterError("the joint damping b_t is so large that no elastic mode oscillates")
    s = osc[np.argmin(np.abs(osc))]
    return float(-s.real / abs(s))


def calibrate_stiffness(params: Params, omega_r: float | None = None, tol: float = 1e-12) -> float:
    """The k_t that puts the lower elastic mode at ``omega_r`` at the reference pose, dm = 0.

    Fixed-point iteration ``k <- k (omega_r / omega_1)^2`` (omega_1^2 is nearly
    proportional to k_t; the geometric stiffness is the small part that is not).
    """
    target = float(params.omega_r if omega_r is None else omega_r)
    k = float(params.k_t)
    pose = (float(params.x_ref), float(params.y_ref))
    for _ in range(100):
        w1 = float(modes(params.replace(k_t=k), pose).elastic_rad_s[0])
        if abs(w1 - target) <= tol * target:
            return k
        k *= (target / w1) ** 2
    raise ParameterError(f"stiffness calibration to omega_r = {target} rad/s did not converge")


def calibrate_damping(params: Params, zeta: float | None = None) -> float:
    """The b_t that gives the lower elastic mode the damping ratio ``zeta`` (bisection)."""
    target = float(params.zeta_t if zeta is None else zeta)
    if not 0.0 <= target < 1.0:
        raise ParameterError(f"damping ratio zeta_t = {target} must be in [0, 1)")
    lo, hi = 0.0, 4.0 * target * float(params.k_t) / float(params.omega_r) + 1e-9
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if lower_mode_damping_ratio(params.replace(b_t=mid)) < target:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-13 * max(hi, 1.0):
            break
    return 0.5 * (lo + hi)


def calibrate(params: Params) -> Params:
    """Recompute k_t (to omega_r) and then b_t (to zeta_t) for these parameters."""
    k_t = calibrate_stiffness(params)
    p = params.replace(k_t=k_t)
    return validate(p.replace(b_t=calibrate_damping(p)))


def mode_map(params: Params, xs, ys, dms=(0.0,)):
    """Elastic modes over a grid: array [len(dms), len(ys), len(xs), 2] (rad/s)."""
    X, Y = np.meshgrid(np.asarray(xs, float), np.asarray(ys, float))
    poses = jnp.stack([X.ravel(), Y.ravel()], -1)
    f = jax.vmap(lambda P, d: elastic_mode_frequencies(params, P, d), in_axes=(0, None))
    out = [np.asarray(f(poses, float(d))).reshape(X.shape + (2,)) for d in dms]
    return np.stack(out)
