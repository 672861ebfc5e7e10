"""biglide-jax: a differentiable JAX simulator and gain tuner for the Biglide robot."""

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
    ClosedLoop, Engine, Rollout, SolverConfig, run_members, batched_rollout, cpu_xla_flags, criteria_rows, equilibrium_state, failure_reason,
    initial_state, linearised_eigenvalues, rollout, run_batch, run_stacked, stack,
    vmapped_rollout,
)
from .analysis import LinearModels, linearize, margins as loop_margins
from .io._animate import animate, load_series
from .io._bode import bode_figure
from .io._plotting import FIGURE_FORMATS
from .studies._bode import BodeResult, bode
from .studies._simulate import PLANTS, SimResult, make_gains, make_plant, make_trajectory, simulate
from .studies._eval import GainTable, evaluate, parse_gain_table, read_table as read_gain_table
from .studies._sweep import DEFAULT_CONFIG as SWEEP_DEFAULTS, load_config as load_sweep_config, run_sweep
from .studies._reproduce import reproduce
from .studies._tuned import tuned_gains_from_dir
from .tuning import TuneConfig, run_tune
