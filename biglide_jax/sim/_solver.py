"""How a closed loop is integrated: the solver settings, and the Butcher tableaus.

The tableaus are data (diffrax's ``ButcherTableau``), kept apart from the two algorithms
that use them: diffrax's adaptive or fixed-step solve (:mod:`._closedloop`) and the
fixed-step batch driver (:mod:`._fixedstep`), which reads the same tableau.
"""

from __future__ import annotations

from typing import ClassVar

import diffrax
import equinox as eqx
import numpy as np

from .._errors import ConfigError

# Classic fourth-order Runge-Kutta (Kutta 1901).
RK4_TABLEAU = diffrax.ButcherTableau(
    c=np.array([0.5, 0.5, 1.0]),
    b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    b_error=np.zeros(4),
    a_lower=(np.array([0.5]), np.array([0.0, 0.5]), np.array([0.0, 0.0, 1.0])),
)


def _linear_interpolation(*, t0, t1, y0, y1, k=None):
    del k  # the stages of RK4 give no cheap dense output: interpolate linearly
    return diffrax.LocalLinearInterpolation(t0=t0, t1=t1, y0=y0, y1=y1)


class RK4(diffrax.AbstractERK):
    """Classic fourth-order Runge-Kutta (fixed step only)."""

    tableau: ClassVar[diffrax.ButcherTableau] = RK4_TABLEAU
    interpolation_cls: ClassVar = staticmethod(_linear_interpolation)

    def order(self, terms):
        return 4


SOLVERS = {
    "tsit5": diffrax.Tsit5,
    "dopri5": diffrax.Dopri5,
    "dopri8": diffrax.Dopri8,
    "heun": diffrax.Heun,
    "rk4": RK4,
}
DIFFERENTIATIONS = ("reverse", "forward")


def _tolerance(value):
    """A number as ``np.float64``: still a ``float`` to Python, but an array leaf to
    ``equinox.filter_jit``, so a tolerance is an argument of the compiled program rather
    than a constant in it. Anything else is left for the check to refuse."""
    if isinstance(value, (int, float, np.floating)) and not isinstance(value, bool):
        return np.float64(value)
    return value


class SolverConfig(eqx.Module):
    """How the closed loop is integrated. ``dt`` set: fixed steps; otherwise adaptive.

    The defaults (Tsit5, rtol 1e-7, atol 1e-10) keep the criteria converged to well
    under 0.1 % (``tests/test_closedloop.py`` halves them and checks). ``differentiation``
    is how automatic differentiation goes through a diffrax solve: ``"reverse"``
    (recursive checkpointing) or ``"forward"`` (forward mode, cheaper for a few gains).

    The tolerances are traced, the other settings static: one compiled program serves
    every ``rtol`` and ``atol`` of a solve (the tuner's gradient at the reference's
    tolerance and at its looser one, a convergence check's halved tolerances), where a
    constant tolerance made each its own compilation (12 s for an elastic forward-mode
    gradient; BENCHMARKS.md, log row 79).
    """

    solver: str = eqx.field(static=True, default="tsit5")
    rtol: float = eqx.field(converter=_tolerance, default=1e-7)
    atol: float = eqx.field(converter=_tolerance, default=1e-10)
    dt: float | None = eqx.field(static=True, default=None)
    max_steps: int = eqx.field(static=True, default=20000)
    differentiation: str = eqx.field(static=True, default="reverse")

    def __check_init__(self):
        if self.solver not in SOLVERS:
            raise ConfigError(f"unknown solver {self.solver!r}; allowed: {', '.join(SOLVERS)}")
        if self.differentiation not in DIFFERENTIATIONS:
            raise ConfigError(f"unknown differentiation {self.differentiation!r}; allowed: "
                              f"{', '.join(DIFFERENTIATIONS)}")
        for name in ("rtol", "atol"):
            tol = getattr(self, name)
            if not (isinstance(tol, float) and 0.0 < tol < 1.0):
                shown = float(tol) if isinstance(tol, float) else repr(tol)
                raise ConfigError(f"{name} = {shown} must be a number in (0, 1)")
        if self.solver in ("rk4", "heun") and self.dt is None:
            raise ConfigError(f"solver {self.solver!r} needs a fixed step dt")
        if self.dt is not None and not self.dt > 0:
            raise ConfigError(f"fixed step dt = {self.dt} must be > 0")

    def make_solver(self):
        return SOLVERS[self.solver]()

    def step_size_controller(self):
        if self.dt is not None:
            return diffrax.ConstantStepSize()
        return diffrax.PIDController(rtol=self.rtol, atol=self.atol)

    def make_adjoint(self):
        """diffrax's adjoint for :attr:`differentiation`."""
        if self.differentiation == "forward":
            return diffrax.ForwardMode()
        return diffrax.RecursiveCheckpointAdjoint()

    def tableau(self):
        """The solver's Butcher tableau as Python floats (:func:`explicit_tableau`)."""
        return explicit_tableau(self.solver)


def method_order(method: str) -> int:
    """The order of accuracy of the Runge-Kutta ``method`` (a name of :data:`SOLVERS`)."""
    if method not in SOLVERS:
        raise ConfigError(f"unknown solver {method!r}; allowed: {', '.join(SOLVERS)}")
    return int(SOLVERS[method]().order(None))


def explicit_tableau(method: str):
    """The Butcher tableau of the explicit Runge-Kutta ``method`` (a name of
    :data:`SOLVERS`) as Python floats ``(a, b, c, needed stages)``.

    Python floats are weakly typed: they keep a float32 state float32. Only the stages
    the solution (or a needed later stage) uses are marked needed: the 7th (FSAL,
    error-estimate) stage of Tsit5, for example, is not needed with fixed steps.
    """
    if method not in SOLVERS:
        raise ConfigError(f"unknown solver {method!r}; allowed: {', '.join(SOLVERS)}")
    tab = SOLVERS[method]().tableau
    a = [[float(v) for v in np.asarray(row)] for row in tab.a_lower]
    b = [float(v) for v in np.asarray(tab.b_sol)]
    c = [0.0] + [float(v) for v in np.asarray(tab.c)]
    need = [b[i] != 0.0 for i in range(len(b))]
    for i in range(len(b) - 1, 0, -1):
        if need[i]:
            for j in range(i):
                if a[i - 1][j] != 0.0:
                    need[j] = True
    return a, b, c, need
