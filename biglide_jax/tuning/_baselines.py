"""Black-box baselines for ``biglide tune``: CMA-ES (the ``cma`` package) and random search.

(The scripts in ``tuning/`` use these as ``biglide_jax.tuning.cma_es`` etc.; ``biglide
tune`` runs one seed of each at its own budget for the report.)

Both optimise the *same* objective as the gradient tuner (``Problem.objective``: IAE and
ISV over the scenario set, normalised by the pole-placement baseline, failure penalty)
over the *same* raw parameters (``Problem.param``: every raw vector is a feasible gain
set, so the pole constraint holds for every candidate), under the *same* rollout budget:
one objective evaluation simulates one rollout per scenario, and a gradient step of the
gradient tuner counts as the rollouts it differentiates, so ``budget`` rollouts buy
``budget / n_scenarios`` evaluations here and as many gradient steps there.

Each returns a trace: a list of ``(rollouts, objective, best_so_far, seconds)`` (seconds
since the method started, for comparisons at equal wall time) and the best raw point. Candidates are evaluated in batches (:meth:`Objective.values`): a CMA-ES
generation at a time, random search in blocks of :data:`RANDOM_BLOCK`. Both start from the pole-placement point (the gradient tuner's start): CMA-ES as
its mean, random search as its first sample.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import time

import numpy as np

from ._optimise import optimise, select_tuned

RANDOM_BOX = 5.0  # raw parameters drawn uniformly in [-5, 5]: sigmoid(5) = 0.993 covers the set
CMA_SIGMA0 = 2.0  # initial CMA-ES step in raw units: a fifth of the random-search box
# Random candidates per batch: a generation of CMA-ES is one batch (its population), and
# random search, which needs no feedback, evaluates blocks of this many at once.
RANDOM_BLOCK = 50


def have_cma() -> bool:
    """Whether the ``cma`` package is installed (optional at run time: without it
    ``biglide tune`` reports CMA-ES as n/a). It is imported only by :func:`cma_es`: with
    scipy.stats it takes about 1.2 s, more than the rest of the package."""
    return importlib.util.find_spec("cma") is not None


def _trace_append(trace, rollouts, value, best, seconds):
    trace.append(dict(rollouts=int(rollouts), objective=float(value), best=float(best),
                      seconds=float(seconds)))


def _cut_short(t0, seconds, stop) -> bool:
    """Whether a search started at ``t0`` must stop: its ``seconds`` of wall time are
    spent, or its ``stop()`` turned true (either may be None)."""
    return ((seconds is not None and time.perf_counter() - t0 >= seconds)
            or (stop is not None and stop()))


def cma_es(problem, budget: int, *, sigma0: float = CMA_SIGMA0, seed: int = 0, popsize: int | None = None,
           progress=None, seconds: float | None = None, stop=None) -> dict:
    """CMA-ES on the raw parameters, ``budget`` rollouts (``budget // n`` evaluations), or
    fewer if ``seconds`` of wall time run out first or ``stop()`` turns true (both checked
    after each generation; the first always runs)."""
    if not have_cma():
        raise ImportError("CMA-ES needs the cma package (pip install cma)")
    import cma
    obj, eps = problem.objective, problem.final_eps
    n = obj.n
    evals = max(budget // n, 1)
    x0 = np.asarray(problem.raw0, dtype=float).ravel()
    opts = {"seed": seed + 1, "verbose": -9, "maxfevals": evals, "tolfun": 0, "tolx": 0,
            "tolfunhist": 0, "tolstagnation": 10 ** 9}
    if popsize:
        opts["popsize"] = popsize
    es = cma.CMAEvolutionStrategy(x0, sigma0, opts)
    trace, best, best_x, used = [], np.inf, x0, 0
    t0 = time.perf_counter()
    while used < evals and (used == 0 or not _cut_short(t0, seconds, stop)):
        xs = es.ask()
        xs = xs[: evals - used]
        # a generation is one batch of len(xs) n rollouts
        vals, _, _ = obj.values(np.reshape(xs, (len(xs),) + np.shape(problem.raw0)), eps)
        vals = [float(v) for v in vals]
        for x, v in zip(xs, vals):
            used += 1
            if v < best:
                best, best_x = v, np.array(x)
            _trace_append(trace, used * n, v, best, time.perf_counter() - t0)
        if progress is not None:
            progress.update(n * len(xs))
        if len(xs) == es.popsize:
            es.tell(xs, vals)
        else:
            break
    return dict(method="cma-es", trace=trace, best=best, raw=best_x.reshape(np.shape(problem.raw0)),
                seconds=time.perf_counter() - t0, seed=seed, popsize=es.popsize, sigma0=sigma0)


def random_search(problem, budget: int, *, seed: int = 0, box: float = RANDOM_BOX, progress=None,
                  seconds: float | None = None, stop=None) -> dict:
    """Uniform samples of the raw box (the first one the pole-placement start): ``budget``
    rollouts, or fewer if ``seconds`` of wall time run out first or ``stop()`` turns true
    (both checked per block; the first always runs)."""
    obj, eps = problem.objective, problem.final_eps
    n = obj.n
    evals = max(budget // n, 1)
    rng = np.random.default_rng(seed)
    shape = np.shape(problem.raw0)
    trace, best, best_x = [], np.inf, np.asarray(problem.raw0)
    t0 = time.perf_counter()
    for a in range(0, evals, RANDOM_BLOCK):
        if a > 0 and _cut_short(t0, seconds, stop):
            break
        # drawn block by block (the same sequence as one by one): a time-limited search
        # may be given a budget it never reaches
        xs = np.stack([np.asarray(problem.raw0, dtype=float) if i == 0 else rng.uniform(-box, box, size=shape)
                       for i in range(a, min(a + RANDOM_BLOCK, evals))])
        vals, _, _ = obj.values(xs, eps)
        for i, v in enumerate(vals, start=a):
            if v < best:
                best, best_x = float(v), xs[i - a]
            _trace_append(trace, (i + 1) * n, v, best, time.perf_counter() - t0)
        if progress is not None:
            progress.update(n * len(vals))
    return dict(method="random", trace=trace, best=best, raw=best_x, seconds=time.perf_counter() - t0,
                seed=seed, box=box)


def gradient(problem, budget: int, progress: bool = False) -> dict:
    """The gradient tuner (``biglide tune``'s optimiser) with ``budget // n`` steps."""
    n = problem.objective.n
    steps = max(budget // n, 1)
    cfg = dataclasses.replace(problem.config, steps=steps)
    prob = dataclasses.replace(problem, config=cfg)
    t0 = time.perf_counter()
    state = optimise(prob, out_dir=None, progress=progress, measure=False)
    trace, best = [], np.inf
    for k, row in enumerate(state["history"]):
        best = min(best, row["objective"])
        _trace_append(trace, (k + 1) * n, row["objective"], best, row["wall_s"])
    tuned = select_tuned(prob, state)  # its iterates' values verified on the engine
    return dict(method="gradient", trace=trace, best=tuned.value, raw=tuned.raw,
                seconds=time.perf_counter() - t0, steps=steps, grad_mode=state["grad_mode"])
