"""CMA-ES and random search on ``biglide tune``'s objective, constraint and rollout budget.

The implementation is in the library (``biglide_jax.tuning._baselines``) so that
``biglide tune`` can put one seed of each in its report; this module is what the scripts
of ``tuning/`` import. See that module for the rules that make the comparison fair: the
same objective, the same constrained raw parameters (every candidate is feasible), the
same start (pole placement) and the same number of rollouts, a gradient counting as the
rollouts it differentiates.
"""

from biglide_jax.tuning._baselines import CMA_SIGMA0, RANDOM_BOX, cma_es, gradient, random_search

__all__ = ["CMA_SIGMA0", "RANDOM_BOX", "cma_es", "gradient", "random_search"]
