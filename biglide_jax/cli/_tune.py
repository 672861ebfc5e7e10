"""``biglide tune``: gradient tuning of one controller's gains under the pole constraint.

The flags map one to one onto :class:`biglide_jax.tuning.TuneConfig`; the work is
:func:`biglide_jax.tuning.run_tune`.
"""

from __future__ import annotations

import sys

from ..controllers import DEFAULT_OMEGA
from ..controllers._smc import DEFAULT_EPS
from ..tuning import (
    AGGREGATIONS, DEFAULT_B2, DEFAULT_CHECKPOINT_EVERY, DEFAULT_GRADIENT_RTOL, DEFAULT_LR, DEFAULT_STEPS, FAMILIES, GRAD_MODES,
    NORMALISATIONS, OPTIMIZERS, SCHEDULES, TuneConfig, parse_scenarios, run_tune,
)
from ..tuning._objective import (
    DEFAULT_CVAR_ALPHA, DEFAULT_FAIL_PENALTY, DEFAULT_IAE_WEIGHT, DEFAULT_TEMPERATURE, TUNE_ENGINE,
)
from ..tuning._config import GRADIENTS
from ..tuning._param import DEFAULT_EPS_FLOOR, DEFAULT_SWITCHING_MAX
from ._args import (
    add_controller_option, add_engine_options, add_format_option, add_json_option, add_plant_options, add_progress_option,
    json_line, load_params_arg, number,
)


def add_parser(sub, parents):
    sp = sub.add_parser(
        "tune", parents=list(parents), help="tune a controller's gains by gradients through the closed loop",
        description="Tune one controller's gains with optax (Adam, cosine schedule) on IAE and ISV over a "
                    "scenario set, normalised by the pole-placement baseline, with every nominal pole "
                    "kept in Re p < 0, |p| <= omega_r/2 by construction. Writes DIR/gains.json (usable as "
                    "--gains), history.csv, convergence.png and report.md; resumes from DIR/checkpoint.pkl.",
        epilog="example: biglide tune --controller smc-bs --plant rigid --steps 100 --out results/tune/smc-bs-rigid --json")
    add_controller_option(sp, names=tuple(FAMILIES))
    sp.add_argument("--steps", type=int, default=DEFAULT_STEPS, metavar="N",
                    help=f"optimiser steps (default {DEFAULT_STEPS})")
    sp.add_argument("--scenarios", nargs="+", metavar="S",
                    help="scenario set: T1 (both payloads 0 and dm_paper), T2@0.4 (one payload), T1-T4 "
                         "(a range); default T1-T4 x {0, 0.816}")
    sp.add_argument("--objective", default="mean", choices=list(AGGREGATIONS),
                    help="aggregation over the scenarios: mean (default), worst (smooth max), cvar")
    sp.add_argument("--out", metavar="DIR", help="output directory (default results/tune/CONTROLLER-PLANT)")
    add_json_option(sp, "last stdout line: one JSON summary object")
    add_plant_options(sp)
    sp.add_argument("--iae-weight", type=number, default=DEFAULT_IAE_WEIGHT, metavar="W",
                    help=f"weight of the IAE term, ISV gets 1 - W (default {DEFAULT_IAE_WEIGHT:g})")
    sp.add_argument("--cvar-alpha", type=number, default=DEFAULT_CVAR_ALPHA, metavar="A",
                    help=f"CVaR level: mean of the worst A fraction (default {DEFAULT_CVAR_ALPHA:g})")
    sp.add_argument("--temperature", type=number, default=DEFAULT_TEMPERATURE, metavar="TAU",
                    help=f"smooth-max temperature of --objective worst (default {DEFAULT_TEMPERATURE:g})")
    sp.add_argument("--fail-penalty", type=number, default=DEFAULT_FAIL_PENALTY, metavar="P",
                    help=f"cost of a failed rollout, in baselines (default {DEFAULT_FAIL_PENALTY:g})")
    sp.add_argument("--normalise", default="total", choices=list(NORMALISATIONS),
                    help="total: by the baseline's mean over the set (default); scenario: each by its own")
    sp.add_argument("--omega", type=number, default=DEFAULT_OMEGA, metavar="RAD_S",
                    help=f"bandwidth of the pole-placement baseline and start point (default {DEFAULT_OMEGA:g})")
    sp.add_argument("--omega-max", type=number, metavar="RAD_S",
                    help="pole bound R: every nominal |p| <= R (default omega_r / 2 = 14.5)")
    sp.add_argument("--strict", action="store_true",
                    help="also count the switching term's linear gain gamma/eps (eta/eps) in the poles")
    sp.add_argument("--tune-eps", action="store_true", help="tune the tanh width eps (above --eps-floor)")
    sp.add_argument("--eps", type=number, default=DEFAULT_EPS, metavar="M_S",
                    help=f"tanh width, fixed unless --tune-eps (default {DEFAULT_EPS:g} m/s)")
    sp.add_argument("--eps-floor", type=number, default=DEFAULT_EPS_FLOOR, metavar="M_S",
                    help=f"smallest tunable / annealed eps (default {DEFAULT_EPS_FLOOR:g} m/s)")
    sp.add_argument("--eps-anneal", type=number, metavar="M_S",
                    help="anneal the fixed eps geometrically to this value over the steps")
    sp.add_argument("--switching-max", type=number, default=DEFAULT_SWITCHING_MAX, metavar="M_S2",
                    help=f"upper bound of gamma / eta (default {DEFAULT_SWITCHING_MAX:g} m/s^2)")
    sp.add_argument("--lr", type=number, default=DEFAULT_LR, help=f"learning rate (default {DEFAULT_LR:g})")
    sp.add_argument("--optimizer", default="adam", choices=list(OPTIMIZERS), help="optax optimiser (default adam)")
    sp.add_argument("--b2", type=number, default=DEFAULT_B2,
                    help=f"second-moment decay of adam/adamw/adabelief (default {DEFAULT_B2:g}, see the docs)")
    sp.add_argument("--schedule", default="cosine", choices=list(SCHEDULES),
                    help="learning-rate schedule (default cosine decay to 10 %%)")
    sp.add_argument("--grad-mode", default="reverse", choices=list(GRAD_MODES),
                    help="how the adaptive gradient is taken (every step; with --gradient fast "
                         "the steps before any scenario is stable and the scenarios it cannot "
                         "verify): reverse (default: its cost does "
                         "not grow with the number of gains), forward, or auto: time both once "
                         "(12-30 s more) and use the faster")
    add_engine_options(sp, dt=TUNE_ENGINE.dt)
    sp.add_argument("--gradient", default="adaptive", choices=list(GRADIENTS),
                    help="the steps' gradients: adaptive (default; diffrax, --grad-mode) or fast "
                         "(fixed steps of --engine-dt, the continuous adjoint, each scenario's "
                         "value checked at half the step and recomputed adaptive when it misses; "
                         "adaptive while every scenario fails)")
    sp.add_argument("--gradient-rtol", type=number, metavar="RTOL",
                    help="relative tolerance of the adaptive gradient's integration once a scenario "
                         "is stable (before that, and on the reference path, 1e-7); default "
                         + ", ".join(f"{v:g} on the {k} plant" for k, v in DEFAULT_GRADIENT_RTOL.items())
                         + ": a step needs a direction, and every value the tune reports comes from "
                         "the engine; the rigid plant's steps do not get cheaper")
    sp.add_argument("--checkpoint-every", type=int, default=DEFAULT_CHECKPOINT_EVERY, metavar="N",
                    help=f"checkpoint interval in steps (default {DEFAULT_CHECKPOINT_EVERY})")
    sp.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint in DIR")
    sp.add_argument("--capacity-iters", type=int, default=6, metavar="N",
                    help="trisection rounds of the payload-capacity study (0: skip; default 6)")
    sp.add_argument("--no-exact", action="store_true", help="skip the exact-sign evaluation")
    sp.add_argument("--no-compare", action="store_true",
                    help="skip CMA-ES and random search at the same budget (one seed each; with "
                         "more than one device they run on the devices the gradient steps leave "
                         "idle, while those run)")
    add_format_option(sp)
    add_progress_option(sp)
    sp.set_defaults(func=cmd_tune)
    return sp


def config_from_args(args, params) -> TuneConfig:
    """The :class:`TuneConfig` of the parsed flags, checked."""
    scen = parse_scenarios(args.scenarios, params) if args.scenarios else ()
    return TuneConfig(
        controller=args.controller, plant=args.plant, measurement=args.measure, friction=args.friction,
        scenarios=tuple((s.trajectory, s.dm) for s in scen), objective=args.objective,
        iae_weight=args.iae_weight, cvar_alpha=args.cvar_alpha, temperature=args.temperature,
        fail_penalty=args.fail_penalty, normalise=args.normalise, omega=args.omega,
        omega_max=args.omega_max, strict=args.strict, tune_eps=args.tune_eps, eps=args.eps,
        eps_floor=args.eps_floor, eps_final=args.eps_anneal, switching_max=args.switching_max,
        steps=args.steps, lr=args.lr, optimizer=args.optimizer, b2=args.b2, schedule=args.schedule,
        grad_mode=args.grad_mode, engine=args.engine, engine_dt=args.engine_dt, engine_dtype=args.dtype,
        gradient=args.gradient, gradient_rtol=args.gradient_rtol,
        checkpoint_every=args.checkpoint_every,
        capacity_iters=args.capacity_iters, exact_eval=not args.no_exact, compare=not args.no_compare,
    ).check()


def cmd_tune(args) -> int:
    params = load_params_arg(args)
    cfg = config_from_args(args, params)
    out = args.out or f"results/tune/{cfg.controller}-{cfg.plant}"
    log = (lambda m: print(m, file=sys.stderr)) if args.json else print
    fmt = args.fig_format or "png"
    res = run_tune(cfg, out, params=params, resume=not args.fresh, progress=not args.no_progress, log=log,
                   fig_format=fmt)
    tg = res["targets"]
    summary = (f"tuned {cfg.controller} on the {cfg.plant} plant: objective {res['baseline_objective']:.4g} -> "
               f"{res['objective']:.4g}; stable {res['baseline_stable']}/{res['n_scenarios']} -> "
               f"{res['stable']}/{res['n_scenarios']}; {res['rollouts']} rollouts in {res['seconds']:.0f} s")
    log(summary)
    if tg.get("iae_ratio") is not None:
        log(f"over the baseline-stable scenarios: IAE x {tg['iae_ratio']:.3f}, ISV x {tg['isv_ratio']:.3f}")
    log(f"wrote {out}/gains.json, history.csv, convergence.{fmt}, report.md")
    if args.json:
        keep = ("controller", "plant", "out", "gains", "baseline_gains", "objective", "baseline_objective",
                "rollouts", "tune_rollouts", "poles", "poles_strict", "pole_bound", "feasible",
                "feasible_strict", "stable", "baseline_stable", "n_scenarios", "grad_mode", "targets",
                "timings", "seconds", "scenario_costs", "comparison")
        print(json_line({k: res.get(k) for k in keep}))
    return 0
