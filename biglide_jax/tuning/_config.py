"""The options of a tune and the problem they define: objective, parameterisation, start point.

:class:`TuneConfig` holds every option of ``biglide tune`` (the flags map one to one);
:func:`build_problem` turns it into a :class:`Problem`: the objective of
:mod:`._objective` over the scenario set, the controller's pole-constrained
parameterisation (:func:`._param.make_parameterisation`), and the pole-placement start
point; :func:`make_optimizer` the optax optimiser and learning-rate schedule.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math

import jax.numpy as jnp
import numpy as np
import optax

from .._errors import ConfigError
from ..controllers import (
    CONTROLLERS, DEFAULT_EPS, DEFAULT_EPS_FLOOR, DEFAULT_OMEGA, DEFAULT_SWITCHING_MAX, AbstractParameterisation,
    make_controller,
)
from ..model._params import paper_params
from ..studies._simulate import FRICTIONS, MEASUREMENTS, PLANTS
from ..trajectories._trajectories import paper_trajectory
from ..sim._engine import ENGINES, Engine
from ._objective import (
    AGGREGATIONS, DEFAULT_CVAR_ALPHA, DEFAULT_FAIL_PENALTY, DEFAULT_IAE_WEIGHT,
    DEFAULT_SURVIVAL_WEIGHT, DEFAULT_TEMPERATURE, NORMALISATIONS, TUNE_ENGINE, Objective, Scenario,
    parse_scenarios,
)
from ._param import FAMILIES, make_parameterisation

DEFAULT_STEPS = 200
DEFAULT_LR = 0.3
DEFAULT_CHECKPOINT_EVERY = 10
# Adam's second-moment decay. Near a bound of the sigmoid parameterisation the gradient
# decays exponentially; with the usual 0.999 Adam remembers the larger past gradients for
# ~1000 steps and its steps shrink with them, so a bound (the rigid plant's optimum has
# gamma -> gamma_max) is approached slowly. 0.9 keeps the steps near the learning rate:
# on the rigid plant 0.3770 after 200 steps against 0.3847 with 0.99 (see tuning/README.md).
DEFAULT_B2 = 0.9
OPTIMIZERS = ("adam", "adamw", "adabelief", "sgd")
SCHEDULES = ("cosine", "constant", "exponential")
GRAD_MODES = ("auto", "forward", "reverse")
GRADIENTS = ("adaptive", "fast")
# The adaptive gradient's relative tolerance once some scenario is stable (its absolute
# one in the ratio of ``SolverConfig``'s defaults), per plant; before that, the reference
# path's 1e-7. A step needs a direction, and every value the tuner reports comes from the
# engine. On the elastic plant 1e-5 halves a step's cost (78-87 against 143 ms, medians
# of warm default tunes), the mean gradient 0.3-9 % off a converged one (rtol 1e-10) at
# tuned points (1e-7: 0.3-2 %), and the tunes are as good within the spread of the
# optimiser's paths (five learning rates: 50.6558-50.6653 against 50.6506-50.6688). On
# the rigid plant the steps are held by the stability of the stiff switching layer, not
# by the tolerance (median steps 683 and 657 ms, in runs under load), and the looser
# gradient's tunes were worse (0.3789 against 0.3770 for smc-bs, 0.3835 against 0.3825
# for smc): the reference's tolerance there. While every scenario fails the only signal
# is the gradient of the failure times of unstable loops, 39 % off at 1e-5 (9 % at
# 1e-7), and a tune that took it stayed on the all-failing plateau for 110 steps instead
# of 25 (BENCHMARKS.md, log row 73).
DEFAULT_GRADIENT_RTOL = {"elastic": 1e-5, "rigid": 1e-7}
EXACT_DT = 1e-4  # s: fixed RK4 step of the exact-sign evaluation (adaptive steps stall on sign(S))


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """Every option of a tune (the CLI flags map one to one). See ``biglide tune --help``."""

    controller: str = "smc-bs"
    plant: str = "elastic"
    measurement: str = "link"
    friction: str = "smooth"
    scenarios: tuple = ()  # () -> T1-T4 x {0, dm_paper}
    objective: str = "mean"
    iae_weight: float = DEFAULT_IAE_WEIGHT
    cvar_alpha: float = DEFAULT_CVAR_ALPHA
    temperature: float = DEFAULT_TEMPERATURE
    fail_penalty: float = DEFAULT_FAIL_PENALTY
    survival_weight: float = DEFAULT_SURVIVAL_WEIGHT
    normalise: str = "total"
    omega: float = DEFAULT_OMEGA  # the pole-placement baseline's bandwidth
    omega_max: float | None = None  # pole bound R; None -> omega_r / 2
    strict: bool = False
    tune_eps: bool = False
    eps: float = DEFAULT_EPS
    eps_floor: float = DEFAULT_EPS_FLOOR
    eps_final: float | None = None  # annealing of the fixed eps, geometric
    switching_max: float = DEFAULT_SWITCHING_MAX
    steps: int = DEFAULT_STEPS
    lr: float = DEFAULT_LR
    optimizer: str = "adam"
    b2: float = DEFAULT_B2  # second-moment decay of adam / adamw / adabelief
    schedule: str = "cosine"
    # Reverse mode's cost does not grow with the number of gains: 1.4-1.7x faster than
    # forward mode per step for smc-bs and cascade, 1.2x slower for ctc
    # (tuning/bench_grad.py), while "auto" spends 12-30 s tracing and compiling the mode it
    # then drops (BENCHMARKS.md, log row 58).
    grad_mode: str = "reverse"
    engine: str = "fast"  # every value: the steps', the evaluations', the baselines'
    engine_dt: float = TUNE_ENGINE.dt
    engine_dtype: str = "float64"  # the engine's values (sim/_engine.py, 4.); gradients float64
    # The steps' gradients: "adaptive" (diffrax, grad_mode) or "fast" (fixed steps, the
    # continuous adjoint; tuning/_optimise.py). Adaptive by default: at the default
    # problem the fast gradient (1 ms steps, which the contract needs) costs 110 ms
    # against 135-180 ms and gains no wall time over a tune (BENCHMARKS.md, log row 67).
    gradient: str = "adaptive"
    gradient_rtol: float | None = None  # the adaptive gradient's; None: the plant's default
    checkpoint_every: int = DEFAULT_CHECKPOINT_EVERY
    capacity_iters: int = 6
    exact_eval: bool = True
    compare: bool = True  # CMA-ES and random search (one seed each) at the tuner's budget

    def engine_settings(self) -> Engine:
        """The engine of every value the tuner reports: the tuner's contract
        (``TUNE_ENGINE``) with this configuration's kind, base step and precision."""
        return dataclasses.replace(TUNE_ENGINE, kind=self.engine, dt=self.engine_dt,
                                   dtype=self.engine_dtype)

    def gradient_tolerance(self) -> float:
        """The adaptive gradient's relative tolerance once a scenario is stable:
        ``gradient_rtol``, or the plant's :data:`DEFAULT_GRADIENT_RTOL`."""
        return DEFAULT_GRADIENT_RTOL[self.plant] if self.gradient_rtol is None else float(self.gradient_rtol)

    def check(self):
        for value, what, allowed in (
                (self.controller, "controller", CONTROLLERS), (self.plant, "plant", PLANTS),
                (self.measurement, "measurement", MEASUREMENTS), (self.friction, "friction", FRICTIONS),
                (self.objective, "objective", AGGREGATIONS), (self.normalise, "normalisation", NORMALISATIONS),
                (self.optimizer, "optimizer", OPTIMIZERS), (self.schedule, "schedule", SCHEDULES),
                (self.grad_mode, "gradient mode", GRAD_MODES), (self.engine, "engine", ENGINES),
                (self.gradient, "gradient", GRADIENTS)):
            if value not in allowed:
                raise ConfigError(f"unknown {what} {value!r}; allowed: {', '.join(allowed)}")
        if self.controller not in FAMILIES:
            raise ConfigError(f"controller {self.controller!r} has no tuning parameterisation")
        if not (isinstance(self.steps, int) and self.steps >= 0):
            raise ConfigError(f"steps = {self.steps!r} must be an integer >= 0")
        if not (isinstance(self.checkpoint_every, int) and self.checkpoint_every >= 1):
            raise ConfigError(f"checkpoint interval {self.checkpoint_every!r} must be an integer >= 1")
        if self.gradient == "fast" and self.engine != "fast":
            raise ConfigError("the fast gradient needs the fast engine: drop --engine adaptive or "
                              "--gradient fast")
        if not (isinstance(self.engine_dt, (int, float)) and math.isfinite(self.engine_dt)
                and 0 < self.engine_dt <= 0.01):
            raise ConfigError(f"engine step {self.engine_dt!r} s must be a number in (0, 0.01]")
        self.engine_settings()  # the engine checks its own dtype and kind together
        if self.gradient_rtol is not None and not (
                isinstance(self.gradient_rtol, (int, float)) and 0.0 < self.gradient_rtol <= 1e-2):
            raise ConfigError(f"gradient tolerance {self.gradient_rtol!r} must be a number in (0, 0.01]")
        if not (0.0 < self.b2 < 1.0):
            raise ConfigError(f"b2 = {self.b2} must be in (0, 1)")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"learning rate {self.lr} must be finite and > 0")
        if not (math.isfinite(self.eps) and self.eps > 0):
            raise ConfigError(f"eps = {self.eps} m/s must be finite and > 0")
        if self.eps_final is not None:
            if self.tune_eps:
                raise ConfigError("eps annealing applies to a fixed eps: drop --tune-eps or --eps-anneal")
            if not (math.isfinite(self.eps_final) and self.eps_final >= self.eps_floor):
                raise ConfigError(f"annealed eps {self.eps_final} m/s must be >= the floor "
                                  f"{self.eps_floor} m/s")
        if self.tune_eps and self.eps < self.eps_floor:
            raise ConfigError(f"starting eps {self.eps} m/s is below the floor {self.eps_floor} m/s")
        if not (math.isfinite(self.switching_max) and self.switching_max > 0):
            raise ConfigError(f"switching-gain bound {self.switching_max} must be finite and > 0")
        if self.omega_max is not None and not (math.isfinite(self.omega_max) and self.omega_max > 1):
            raise ConfigError(f"pole bound {self.omega_max} rad/s must be finite and > 1")
        if self.capacity_iters < 0:
            raise ConfigError("capacity iterations must be >= 0")
        return self

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["scenarios"] = [list(s) if not isinstance(s, Scenario) else [s.trajectory, s.dm]
                          for s in self.scenarios]
        return d

    def key(self) -> str:
        """A hash of the options that change the optimisation path (checkpoint identity)."""
        d = self.as_dict()
        for k in ("capacity_iters", "exact_eval", "checkpoint_every", "compare"):
            d.pop(k)
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


def _eps_at(c: TuneConfig, param, step: int):
    """The fixed tanh width at ``step`` (annealed geometrically when asked); None where eps
    is tuned or the law has no switching."""
    if c.tune_eps or not param.has_switching:
        return None
    if c.eps_final is None:
        return float(c.eps)
    if c.steps <= 1:
        return float(c.eps_final)
    frac = min(step, c.steps - 1) / (c.steps - 1)
    return float(c.eps * (c.eps_final / c.eps) ** frac)


@dataclasses.dataclass
class Problem:
    """What a tuner needs: the objective, the parameterisation, the start point."""

    config: TuneConfig
    params: object
    scenarios: tuple
    param: AbstractParameterisation
    objective: Objective
    raw0: np.ndarray
    radius: float

    def eps_at(self, step: int):
        """The fixed tanh width at ``step`` (annealed geometrically when asked)."""
        return _eps_at(self.config, self.param, step)

    @property
    def final_eps(self):
        return self.eps_at(max(self.config.steps - 1, 0))

    def gains(self, raw, step=None):
        eps = self.final_eps if step is None else self.eps_at(step)
        return self.param.gains(jnp.asarray(raw), eps)


def build_problem(config: TuneConfig, params=None, *, references=None, warm: bool = False) -> Problem:
    """Parameterisation, objective (with its baseline references) and start point.

    ``warm``: compile the first gradient step's program in a thread of its own while the
    references are computed (``biglide tune``; the objective's ``warm_gradient``)."""
    config.check()
    params = paper_params() if params is None else params
    scen = parse_scenarios(None, params) if not config.scenarios else tuple(
        s if isinstance(s, Scenario) else Scenario(str(s[0]), float(s[1])) for s in config.scenarios)
    radius = 0.5 * float(params.omega_r) if config.omega_max is None else float(config.omega_max)
    ctrl = make_controller(config.controller, params, "tanh")
    poses = tuple(sorted({tuple(np.asarray(paper_trajectory(s.trajectory).start).tolist()) for s in scen}))
    param = make_parameterisation(ctrl, radius, strict=config.strict, tune_eps=config.tune_eps,
                                  eps_floor=config.eps_floor, switching_max=config.switching_max,
                                  poses=poses)
    # Start at pole placement (for a pose-dependent family at the parameterisation's reference
    # pose, made feasible at every start pose); eps as set.
    g0 = param.initial_gains(config.omega)
    if param.has_switching:
        g0 = g0.replace(eps=jnp.full(2, float(config.eps)))
    radius_ok = param.feasible(g0, strict=False)
    if not radius_ok:
        raise ConfigError(f"the pole-placement start (omega = {config.omega:g} rad/s) is outside the "
                          f"pole bound {radius:g} rad/s; lower --omega")
    raw0 = param.raw_from_gains(g0)
    # the first step: at raw0, eps_at(0), the configured mode ("auto" measures both)
    first_step = ((raw0, _eps_at(config, param, 0), config.grad_mode)
                  if warm and config.steps > 0 and config.grad_mode != "auto" else None)
    obj = Objective(config.controller, params, config.plant, scen, param,
                    measurement=config.measurement, friction=config.friction,
                    iae_weight=config.iae_weight, aggregation=config.objective,
                    temperature=config.temperature, cvar_alpha=config.cvar_alpha,
                    fail_penalty=config.fail_penalty, survival_weight=config.survival_weight,
                    normalise=config.normalise, omega=config.omega, references=references,
                    engine=config.engine_settings(), warm_gradient=first_step)
    return Problem(config, params, scen, param, obj, raw0, radius)


def make_optimizer(config: TuneConfig):
    n = max(config.steps, 1)
    if config.schedule == "cosine":
        lr = optax.cosine_decay_schedule(config.lr, n, alpha=0.1)
    elif config.schedule == "exponential":
        lr = optax.exponential_decay(config.lr, n, 0.1)
    else:
        lr = optax.constant_schedule(config.lr)
    b2 = config.b2
    opt = {"adam": lambda s: optax.adam(s, b2=b2), "adamw": lambda s: optax.adamw(s, b2=b2),
           "adabelief": lambda s: optax.adabelief(s, b2=b2),
           "sgd": lambda s: optax.sgd(s, momentum=0.9)}[config.optimizer](lr)
    return opt, lr
