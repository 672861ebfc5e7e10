r"""Gain parameterisations that satisfy the pole constraint by construction: the shared part.

The paper keeps the closed-loop bandwidth below half the resonance: every nominal pole
``p`` of the tuned loop must satisfy ``Re p < 0`` and ``|p| <= R`` with
``R = omega_r / 2`` (14.5 rad/s by default). A parameterisation maps an unconstrained
raw vector ``u`` (shape ``(2, n_raw)``, one row per axis) to gains whose nominal poles
lie in that region for *every* ``u``, so every optimiser step (gradient, CMA-ES or
random sample) is feasible and no projection or penalty is needed.

:class:`AbstractParameterisation` holds what every family shares (the options, the
raw <-> gains plumbing, the poles and the feasibility check); each controller module
defines its family's subclass beside the controller, and the controller class names it
in its ``parameterisation`` class variable, where the tuner finds it. The maths shared
between families lives here too: :func:`unit` (a sigmoid kept off 0), the disk bound of
a quadratic (:func:`quad_sum_max`), the cubic of a real pole and a pole pair in the half
disk (:func:`cubic`, :func:`cubic_inv`), polynomial roots and the bisection along a
segment (:func:`bisect_segment`).
"""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from .._errors import ConfigError

DEFAULT_SWITCHING_MAX = 200.0  # m/s^2: upper bound of gamma / eta (8.5 x the 23.4 payload demand)
DEFAULT_EPS_FLOOR = 0.01  # m/s: the smallest tunable tanh width
DELTA = 1e-3  # keeps every pole strictly inside the left half plane
SHRINK = 1.0 - 1e-4  # |p| <= R(1 - 1e-4): a margin over the round-off of computed (multiple) roots
BISECT = 24
_NO_POSE = (0.0, 0.04)  # where pose-independent poles are evaluated when no start pose is given


def unit(u):
    """(delta, 1): a sigmoid kept away from 0 so that poles stay off the imaginary axis."""
    return DELTA + (1.0 - DELTA) * jax.nn.sigmoid(u)


def unit_inv(v):
    v = np.clip((np.asarray(v, dtype=float) - DELTA) / (1.0 - DELTA), 1e-12, 1 - 1e-12)
    return np.log(v) - np.log1p(-v)


def sig_inv(v):
    v = np.clip(np.asarray(v, dtype=float), 1e-12, 1 - 1e-12)
    return np.log(v) - np.log1p(-v)


def softplus_inv(v):
    v = np.maximum(np.asarray(v, dtype=float), 1e-12)
    return v + np.log(-np.expm1(-v))


def quad_sum_max(r, R):
    """Largest ``a = K + beta`` with ``K = r a`` whose quadratic has both roots in |s| <= R.

    Constraints: ``b = 1 + q a^2 <= R^2`` (q = r(1 - r)) and ``q a^2 - R a + R^2 + 1 >= 0``
    (``a <= R + b/R``); the feasible set in ``a`` is ``(0, min(a_1, a_b)]`` with ``a_1``
    the smaller root of the second and ``a_b = sqrt((R^2 - 1)/q)``.
    """
    q = r * (1.0 - r)
    disc = R * R - 4.0 * q * (R * R + 1.0)
    # the square root of a safe argument: with sqrt(max(disc, 0)) reverse mode sends a zero
    # cotangent through sqrt'(0) = inf on the unselected branch and makes the gradient NaN
    real = disc > 0.0
    a1 = 2.0 * (R * R + 1.0) / (R + jnp.sqrt(jnp.where(real, disc, 1.0)))
    a1 = jnp.where(real, a1, jnp.inf)
    ab = jnp.sqrt((R * R - 1.0) / q)
    return jnp.minimum(a1, ab)


def cubic(u, R):
    """Coefficients (c2, c1, c0) of (s + p)(s^2 + a s + b), every root in the half disk:
    ``p = R unit(u0)``, ``b = (R unit(u1))^2``, ``a = (R + b / R) unit(u2)``, so every
    real or complex pole set in the half disk is reachable."""
    p = R * unit(u[..., 0])
    w = R * unit(u[..., 1])
    b = w * w
    a = (R + b / R) * unit(u[..., 2])
    return p + a, p * a + b, p * b


def cubic_inv(c2, c1, c0, R):
    """Raw parameters of a cubic s^3 + c2 s^2 + c1 s + c0 (its roots must be feasible)."""
    roots = np.roots([1.0, c2, c1, c0])
    # the real pole: the root with the smallest imaginary part (a real cubic has one)
    j = int(np.argmin(np.abs(roots.imag)))
    p = -float(roots[j].real)
    rest = [z for i, z in enumerate(roots) if i != j]
    a = float(-(rest[0] + rest[1]).real)
    b = float((rest[0] * rest[1]).real)
    return np.array([unit_inv(p / R), unit_inv(np.sqrt(b) / R), unit_inv(a / (R + b / R))])


def quadratic_roots(a, b):
    """Roots of s^2 + a s + b (numpy, complex)."""
    return np.roots([1.0, float(a), float(b)])


def companion_roots(c):
    """Roots of m s^3 + c2 s^2 + c1 s + c0 per axis (jnp, traceable); c = (m, c2, c1, c0), each (2,)."""
    m, c2, c1, c0 = c
    z = jnp.zeros_like(m)
    o = jnp.ones_like(m)
    A = jnp.stack([jnp.stack([-c2 / m, -c1 / m, -c0 / m], -1),
                   jnp.stack([o, z, z], -1),
                   jnp.stack([z, o, z], -1)], -2)
    return jnp.linalg.eigvals(A)


def bisect_segment(ok, n: int = BISECT):
    """Per axis, the largest ``t`` in [0, 1] found by ``n`` halvings with ``ok(t)`` true
    (``ok`` maps a (2,) array of ``t`` to a (2,) bool array; ``t = 0`` must be ok); 1 when
    ``ok(1)``. Only points that were checked are returned."""

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        good = ok(mid)
        return jnp.where(good, mid, lo), jnp.where(good, hi, mid)

    full = ok(jnp.ones(2))
    lo, hi = jax.lax.fori_loop(0, n, body, (jnp.zeros(2), jnp.ones(2)))
    return jnp.where(full, 1.0, lo)


@dataclasses.dataclass(frozen=True)
class AbstractParameterisation(abc.ABC):
    """Raw ``u`` (2, n_raw) -> gains with every nominal pole in {Re p < 0, |p| <= radius}.

    ``controller`` is the controller object (for its model, its poles and effective
    masses), ``radius`` the pole bound R (rad/s), ``strict`` also counts a switching
    term's linear gain, ``tune_eps`` adds a raw column for the tanh width above
    ``eps_floor``, ``switching_max`` bounds the switching gain in the default
    (non-strict) mode, and ``poses`` are the start poses at which pose-dependent
    families must be feasible. Options a family has no use for (``strict`` without a
    switching term) are ignored.

    A subclass sets ``base_columns`` (its raw columns per axis) and writes
    :meth:`_gains` and :meth:`_raw_row`; a family with a switching term sets
    ``has_switching``, one whose pole-placement gains and nominal poles depend on the
    start pose sets ``pose_dependent``.
    """

    controller: object
    radius: float
    strict: bool = False
    tune_eps: bool = False
    eps_floor: float = DEFAULT_EPS_FLOOR
    switching_max: float = DEFAULT_SWITCHING_MAX
    poses: tuple = ()

    base_columns: ClassVar[tuple[str, ...]] = ()
    has_switching: ClassVar[bool] = False
    pose_dependent: ClassVar[bool] = False

    def __post_init__(self):
        if not (np.isfinite(self.radius) and self.radius > 1.0):
            raise ConfigError(f"pole bound {self.radius} rad/s must be finite and > 1 "
                              "(smc-bs needs K beta + 1 <= R^2)")
        if not self.eps_floor > 0:
            raise ConfigError(f"eps floor {self.eps_floor} m/s must be > 0")

    # ------------------------------------------------------------------ shape
    @property
    def name(self) -> str:
        return self.controller.name

    @property
    def columns(self) -> tuple[str, ...]:
        """The raw columns per axis, in order."""
        return self.base_columns

    @property
    def n_raw(self) -> int:
        return len(self.columns)

    @property
    def size(self) -> int:
        return 2 * self.n_raw

    # ------------------------------------------------------------------ start point
    def start_gains(self, omega: float):
        """Pole placement at ``omega``, the gains the parameterisation is referenced to
        (the controller's own at the first start pose)."""
        return self.controller.default_gains(omega, jnp.asarray(self.poses[0] if self.poses else _NO_POSE))

    def initial_gains(self, omega: float):
        """The tuner's start point: :meth:`start_gains` (a pose-dependent family makes it
        feasible at every start pose first)."""
        return self.start_gains(omega)

    def baseline_poles(self, omega: float) -> dict:
        """The nominal poles of the controller's pole placement at ``omega``, labelled as
        :meth:`poles` labels them (linear definition)."""
        return self.poles(self.start_gains(omega), strict=False)

    # ------------------------------------------------------------------ forward map
    def gains(self, u, eps=None):
        """Gains for raw ``u`` (jit-able, differentiable). ``eps``: the fixed tanh width."""
        u = jnp.asarray(u, dtype=float).reshape(2, self.n_raw)
        return self._gains(u, self.radius * SHRINK, eps)

    @abc.abstractmethod
    def _gains(self, u, R, eps):
        """The gains for raw ``u`` of shape (2, n_raw) in the disk of radius ``R`` (already
        shrunk by the round-off margin)."""

    # ------------------------------------------------------------------ inverse map
    def raw_from_gains(self, gains) -> np.ndarray:
        """Raw parameters reproducing ``gains`` (they must be feasible; a strict family
        first makes a switching gain that breaks the bound feasible)."""
        R = self.radius * SHRINK
        d = {k: np.asarray(v, dtype=float) for k, v in gains.as_dict().items()}
        return np.asarray([self._raw_row(d, i, R) for i in range(2)], dtype=float)

    @abc.abstractmethod
    def _raw_row(self, d: dict, i: int, R: float) -> list:
        """The raw row of axis ``i`` for the gains ``d`` (``{key: array (2,)}``)."""

    # ------------------------------------------------------------------ poles
    def poles(self, gains, strict: bool | None = None) -> dict:
        """Nominal poles ``{label: array [axis, pole]}`` as the controller computes them,
        at the first start pose; ``strict`` is for families with a switching term."""
        P = self.poses[0] if self.poses else _NO_POSE
        return {"nominal": np.asarray(self.controller.poles(gains, jnp.asarray(P)))}

    def feasible(self, gains, strict: bool | None = None, tol: float = 1e-7) -> bool:
        """Every nominal pole has Re p < 0 and |p| <= radius (1 + tol)."""
        for P in self.poles(gains, strict).values():
            P = np.asarray(P)
            if not (np.all(P.real < 0) and np.all(np.abs(P) <= self.radius * (1 + tol))):
                return False
        return True

