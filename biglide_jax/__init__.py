"""biglide-jax: a differentiable JAX simulator and gain tuner for the Biglide robot."""

import importlib
import os

import jax

# float64 by default: the criteria of the lightly damped loops need it (README, "Precision:
# float64"). A JAX_ENABLE_X64 set by the user is their choice, which JAX has already read.
if "JAX_ENABLE_X64" not in os.environ:
    jax.config.update("jax_enable_x64", True)

from ._errors import (
    BiglideError, ClusterError, ConfigError, GainError, OutputError, ParameterError, WorkspaceError,
)
from .model._params import PARAM_INFO, PARAM_NAMES, Params, load_params, paper_params, params_from_mapping, validate
from .model._kinematics import (
    check_pose, dgm, igm, jacobian, jacobian_inv, joint_force, joint_velocity,
    operational_force, operational_velocity, pose_flags, singularity_distances, strut_c,
)
from .model._dynamics import (
    forward_dynamics, inverse_dynamics, joint_inertia, mass_matrix, nonlinear_forces,
    operational_inertia,
)
from .plants import MEASUREMENTS, AbstractPlant, ElasticPlant, Measurement, RigidPlant, SensedPlant
from .plants._modes import (
    Modes, calibrate, calibrate_damping, calibrate_stiffness, elastic_mode_frequencies,
    lower_mode_damping_ratio, mode_map, modes,
)
from .trajectories import (
    PAPER_TRAJECTORIES, AbstractTrajectory, Hold, Path, Quintic, RefSample, check_reference,
    paper_trajectory,
)
from .controllers import (
    CONTROLLERS, CTC, DEFAULT_OMEGA, ELASTIC_CONTROLLERS, PAPER_CONTROLLERS, SIGN_MODES, SMC,
    FAST_DAMPING, FAST_RATIO, AbstractController, Cascade, CascadeGains, Composite, CompositeGains,
    CTCGains, Gains,
    PIDGains, PIDJoint, PIDOp, SMCBackstepping, SMCBSGains, SMCGains, check_omega,
    controller_class, make_controller, payload_demand, switching,
)
from .sim import (
    ADAPTIVE, ADJOINTS, ENGINES, FAILURE_REASONS, FAILURE_TEXT, AccuracyContract, BatchRunner,
    ClosedLoop, Engine, Rollout, SolverConfig, batch_devices, batched_rollout, cpu_xla_flags,
    criteria_rows, equilibrium_state, failure_reason, initial_state, linearised_eigenvalues,
    on_devices, rollout, run_batch, run_members, run_stacked, stack, vmapped_rollout,
)
from .analysis import LinearModels, linearize, margins as loop_margins
# The studies, the figures and the tuner pull in pandas, matplotlib, optax and tqdm, 0.8 s
# of ``import biglide_jax``'s 2.3 s (``python -X importtime``; BENCHMARKS.md, log row 71):
# their names are imported at first use (PEP 562), so that a user who only simulates
# does not wait for them.
_LAZY = {
    "animate": (".io._animate", "animate"),
    "load_series": (".io._animate", "load_series"),
    "bode_figure": (".io._bode", "bode_figure"),
    "FIGURE_FORMATS": (".io._plotting", "FIGURE_FORMATS"),
    "BodeResult": (".studies._bode", "BodeResult"),
    "bode": (".studies._bode", "bode"),
    "PLANTS": (".studies._simulate", "PLANTS"),
    "SimResult": (".studies._simulate", "SimResult"),
    "make_gains": (".studies._simulate", "make_gains"),
    "make_plant": (".studies._simulate", "make_plant"),
    "make_trajectory": (".studies._simulate", "make_trajectory"),
    "simulate": (".studies._simulate", "simulate"),
    "GainTable": (".studies._eval", "GainTable"),
    "evaluate": (".studies._eval", "evaluate"),
    "parse_gain_table": (".studies._eval", "parse_gain_table"),
    "read_gain_table": (".studies._eval", "read_table"),
    "SWEEP_DEFAULTS": (".studies._sweep", "DEFAULT_CONFIG"),
    "load_sweep_config": (".studies._sweep", "load_config"),
    "run_sweep": (".studies._sweep", "run_sweep"),
    "reproduce": (".studies._reproduce", "reproduce"),
    "tuned_gains_from_dir": (".studies._tuned", "tuned_gains_from_dir"),
    "TuneConfig": (".tuning", "TuneConfig"),
    "run_tune": (".tuning", "run_tune"),
}
_SUBPACKAGES = ("analysis", "cli", "controllers", "io", "model", "plants", "sim", "studies",
                "trajectories", "tuning")


def __getattr__(name):
    if name in _LAZY:
        module, attr = _LAZY[name]
        value = getattr(importlib.import_module(module, __name__), attr)
    elif name in _SUBPACKAGES:
        value = importlib.import_module(f".{name}", __name__)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY) | set(_SUBPACKAGES))
