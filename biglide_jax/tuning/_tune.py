r"""Gradient-based gain tuning under the pole constraint ``|p| <= omega_r / 2``: ``biglide tune``.

The gains of one controller are tuned for a scenario set (default T1-T4 x dm in
{0, 0.816}) by an optax optimiser (Adam with a cosine schedule by default) on the
objective of :mod:`._objective`, with the gradient taken through the whole closed loop
(diffrax, forward or reverse mode) and the gains produced by the controller's
parameterisation (:func:`._param.make_parameterisation`), which keeps every nominal pole
inside ``{Re p < 0, |p| <= R}`` by construction, so every step is feasible.

``run_tune(config, out_dir)`` writes

- ``gains.json``: the tuned gains, keyed as ``--gains`` (``biglide simulate --gains
  DIR/gains.json``);
- ``history.csv``: per step the objective, its terms, the stable count and the gains;
- ``convergence.png``; ``report.md``: baseline against tuned per scenario (tanh sign as
  tuned, and the exact sign), the poles under both pole definitions, the targets,
  payload capacities, rollout budget and timings; ``result.json``: the summary;
- ``checkpoint.pkl`` every ``checkpoint_every`` steps: a tune started again with the same
  options in the same directory resumes from it and continues the same history.

The parts: options and problem in :mod:`._config`, the optimiser loop and checkpoints in
:mod:`._optimise`, the evaluation against the baseline in :mod:`._evaluate`, figures in
:mod:`._figures`, the report in :mod:`._report`. The command line is
:mod:`biglide_jax.cli._tune`; ``biglide reproduce --tuned`` reads the tune directories
with :func:`biglide_jax.studies._tuned.tuned_gains_from_dir`.
"""

from __future__ import annotations

import contextlib
import json
import pathlib
import time

from ..io._json import jsonable as _clean
from ..io._plotting import check_format
from ..sim._batch import batch_devices, on_devices
from ._config import TuneConfig, build_problem
from ._alongside import Alongside
from ._evaluate import (assemble_evaluation, compare_blackbox, evaluate_capacity, evaluate_criteria,
                        run_blackbox)
from ._figures import comparison_figure, convergence_figure
from ._optimise import CHECKPOINT, optimise, select_tuned
from ._report import _notes, _poles_json, write_history, write_report


def run_tune(config: TuneConfig, out_dir, *, params=None, resume=True, progress=True,
             callback=None, log=None, fig_format: str = "png") -> dict:
    """Tune, evaluate and write every output into ``out_dir`` (figures as ``fig_format``:
    png, pdf or svg); returns the summary dict."""
    check_format(fig_format)
    t_start = time.perf_counter()
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if not resume and (out / CHECKPOINT).exists():
        (out / CHECKPOINT).unlink()
    problem = build_problem(config, params, warm=True)
    obj = problem.objective
    if log:
        log(f"{config.controller} on the {config.plant} plant, {obj.n} scenarios; references from "
            + ", ".join(sorted({r['source'] for r in obj.references})))
    tune_rollouts = config.steps * obj.n
    compare = config.compare and config.steps > 0
    devices = batch_devices()
    fig_title = f"{config.controller}, {config.plant} plant"
    # The baseline's value, the comparison and the figures beside the steps where there
    # is a device to spare; with one, after them, in this thread (Alongside).
    with Alongside(devices[1:] if len(devices) > 1 else None) as side:
        where = (f", on {len(devices) - 1} of the {len(devices)} devices, alongside the gradient steps"
                 if side.beside else "")

        def comparison():
            if log:
                log(f"CMA-ES and random search at the same budget ({tune_rollouts} rollouts){where}")
            return run_blackbox(problem, tune_rollouts, stop=side.stopping.is_set)

        baseline = side.submit(obj.value_gains, obj.baseline_gains)
        blackbox = side.submit(comparison) if compare else None
        with on_devices(devices[:1]) if side.beside else contextlib.nullcontext():
            state = optimise(problem, out_dir=out, resume=resume, progress=progress,
                             callback=callback, log=log)
            tuned = select_tuned(problem, state)
            gains = problem.gains(tuned.raw)
        # The criteria on the spare device while the capacity searches run on the first:
        # both are rounds of small batches, each of which keeps one device busy.
        criteria = side.submit(evaluate_criteria, problem, gains, out, log=log)
        base_val, base_J, _ = side.wait(baseline)
        figures = [side.submit(convergence_figure, state["history"], base_val, out / f"convergence.{fig_format}",
                               f"{fig_title}, {config.objective}")]
        comp = None
        if compare:
            comp = compare_blackbox(problem, state["history"], tune_rollouts, tuned.value,
                                    side.wait(blackbox))
            comp["alongside"] = side.beside
            figures.append(side.submit(comparison_figure, comp, base_val, out / f"compare.{fig_format}",
                                       f"{fig_title}: same objective, constraint, budget"))
        with on_devices(devices[:1]) if side.beside else contextlib.nullcontext():
            cap = evaluate_capacity(problem, gains)
        ev = assemble_evaluation(side.wait(criteria), cap)
        ev["side_by_side"] = side.beside
        for f in figures:
            side.wait(f)
    rollouts = obj.rollouts + ev["rollouts"] + cap.get("rollouts", 0)
    base_g = obj.baseline_gains[0]
    par = problem.param
    poles_all = {
        "baseline": dict(linear=par.baseline_poles(config.omega),
                         strict=par.poles(base_g, strict=True) if par.has_switching else None),
        "tuned": dict(linear=par.poles(gains, strict=False),
                      strict=par.poles(gains, strict=True) if par.has_switching else None),
    }
    gains_d = gains.as_dict()
    (out / "gains.json").write_text(json.dumps(gains_d, indent=2) + "\n")
    write_history(out / "history.csv", state["history"])
    result = dict(
        controller=config.controller, plant=config.plant, measurement=config.measurement,
        out=str(out), gains=gains_d, baseline_gains=base_g.as_dict(),
        baseline_gains_per_scenario=[g.as_dict() for g in obj.baseline_gains]
        if par.pose_dependent else None,
        objective=tuned.value, baseline_objective=base_val,
        scenario_costs=dict(zip([s.label for s in problem.scenarios], map(float, tuned.J))),
        baseline_scenario_costs=dict(zip([s.label for s in problem.scenarios], map(float, base_J))),
        rollouts=int(rollouts), tune_rollouts=int(tune_rollouts), steps=config.steps,
        poles=_poles_json(poles_all["tuned"]["linear"]),
        poles_strict=_poles_json(poles_all["tuned"]["strict"]) if par.has_switching else None,
        poles_all=poles_all, pole_bound=problem.radius, strict=config.strict,
        feasible=par.feasible(gains, strict=False), feasible_strict=par.feasible(gains, strict=True),
        grad_mode=state["grad_mode"], timings=state["timings"], selected=tuned.description,
        history_gap=tuned.history_gap, gradient_rtol=config.gradient_tolerance(),
        optimise_s=state["elapsed_s"], resumed_at=state.get("resumed_at"),
        stable=sum(r["stable"] for r in ev["tanh"]["tuned"]),
        baseline_stable=sum(r["stable"] for r in ev["tanh"]["baseline"]), n_scenarios=obj.n,
        targets=ev["targets"], evaluation=ev, config=config.as_dict(),
        comparison={k: v for k, v in comp.items()} if comp else None, fig_format=fig_format,
    )
    if comp:
        result["targets"]["gradient_lowest"] = comp["gradient_lowest"]
    result["notes"] = _notes(problem, ev)
    result["seconds"] = time.perf_counter() - t_start
    write_report(out / "report.md", problem, result)
    public = {k: v for k, v in result.items() if k not in ("poles_all", "evaluation", "comparison")}
    if comp:
        public["comparison"] = {m: ({k: v for k, v in comp[m].items() if k != "trace"} if isinstance(comp[m], dict)
                                    else comp[m]) for m in comp}
    public["evaluation"] = {k: v for k, v in ev.items() if k in ("tanh", "exact")}
    (out / "result.json").write_text(json.dumps(_clean(public), indent=2) + "\n")
    return public
