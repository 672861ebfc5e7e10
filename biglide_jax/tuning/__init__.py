"""Gradient-based gain tuning under the pole constraint (``biglide tune``), and the black-box
optimisers it is compared with.

The names here are what scripts and tests use; the modules: options and problem
(``_config``), objective (``_objective``), the controller's parameterisation (``_param``;
the families themselves live beside their controllers), optimiser loop and checkpoints
(``_optimise``), evaluation against the baseline (``_evaluate``), black-box baselines
(``_baselines``), figures and report (``_figures``, ``_report``), and :func:`run_tune`,
which runs them in turn (``_tune``).
"""

from ..controllers import AbstractParameterisation
from ..studies._tuned import targets, tuned_gains_from_dir
from ._baselines import CMA_SIGMA0, RANDOM_BOX, cma_es, gradient, random_search
from ._config import (
    DEFAULT_B2, DEFAULT_CHECKPOINT_EVERY, DEFAULT_GRADIENT_RTOL, DEFAULT_LR, DEFAULT_STEPS, EXACT_DT,
    GRAD_MODES, GRADIENTS, OPTIMIZERS, SCHEDULES, Problem, TuneConfig, build_problem, make_optimizer,
)
from ._evaluate import compare_blackbox, evaluate_capacity, evaluate_criteria, evaluate_result, write_gain_table
from ._objective import AGGREGATIONS, NORMALISATIONS, Objective, Scenario, aggregate, parse_scenarios
from ._optimise import CHECKPOINT, RECHECKED, Selection, measure_costs, optimise, select_tuned
from ._param import FAMILIES, make_parameterisation
from ._report import read_history, write_history, write_report
from ._tune import run_tune

__all__ = [
    "AGGREGATIONS", "AbstractParameterisation", "CHECKPOINT", "CMA_SIGMA0", "DEFAULT_B2",
    "DEFAULT_CHECKPOINT_EVERY", "DEFAULT_GRADIENT_RTOL", "DEFAULT_LR", "DEFAULT_STEPS", "EXACT_DT", "FAMILIES",
    "GRAD_MODES", "GRADIENTS", "NORMALISATIONS", "OPTIMIZERS", "Objective", "Problem", "RANDOM_BOX", "RECHECKED",
    "SCHEDULES", "Scenario", "Selection", "TuneConfig", "aggregate", "build_problem", "cma_es", "compare_blackbox",
    "evaluate_capacity", "evaluate_criteria", "evaluate_result", "gradient", "make_optimizer", "make_parameterisation", "measure_costs", "optimise",
    "parse_scenarios", "random_search", "read_history", "run_tune", "select_tuned", "targets", "tuned_gains_from_dir",
    "write_gain_table", "write_history", "write_report",
]
