"""Simulation: the closed-loop field, its two drivers (diffrax per member, the fixed-step
batch driver), solvers, batching and sharding."""

from .._failure import FAILURE_REASONS, FAILURE_TEXT, failure_reason
from ._adjoint import ADJOINTS
from ._batch import batch_devices, criteria_rows, on_devices, run_batch, run_stacked, stack, vmapped_rollout
from ._engine import ADAPTIVE, ENGINES, FAST, AccuracyContract, Engine, engine_labels, run_members
from ._closedloop import (
    STARTS, ClosedLoop, Rollout, criteria_rates, equilibrium_state, initial_state,
    linearised_eigenvalues, rollout,
)
from ._fixedstep import batched_rollout
from ._runner import BatchRunner, cpu_xla_flags
from ._solver import SOLVERS, SolverConfig

__all__ = [
    "ADAPTIVE", "ADJOINTS", "AccuracyContract", "BatchRunner", "ENGINES", "Engine", "FAST",
    "engine_labels", "run_members", "ClosedLoop", "FAILURE_REASONS", "FAILURE_TEXT", "Rollout",
    "SOLVERS", "STARTS", "SolverConfig", "batch_devices", "batched_rollout", "cpu_xla_flags",
    "criteria_rates", "criteria_rows", "equilibrium_state", "failure_reason", "initial_state",
    "linearised_eigenvalues", "on_devices", "rollout", "run_batch", "run_stacked", "stack",
    "vmapped_rollout",
]
