"""``biglide sweep``: a Monte Carlo robustness sweep over perturbed plants, resumable."""

from __future__ import annotations

import pathlib
import sys

from .._errors import OutputError
from ..studies._sweep import DEFAULT_CONFIG, load_config, run_sweep
from ._args import (
    ExamplesFormatter, add_cluster_options, add_controller_option, add_engine_options, add_format_option,
    add_gains_json_option, add_json_option, add_progress_option, add_sign_option, engine_arg, gains_arg,
    json_line, load_params_arg,
)


def add_parser(sub, parents):
    sp = sub.add_parser(
        "sweep", parents=parents, help="Monte Carlo robustness sweep over perturbed plants",
        description="Sample N perturbed plants (masses +-10%, payload in [0, 0.816] kg, k_t +-20%, "
                    "friction and damping +-30%; see --config) and run the controller on each across "
                    "T1-T4. Deterministic given --seed; Ctrl-C (or a crash) keeps the finished chunks "
                    "and rerunning the same command resumes, recomputing any chunk that does not match "
                    "its checksum. One sweep at a time per --out directory.",
        epilog="examples:\n  biglide sweep --controller smc-bs --samples 2000 --seed 1 --out results/sweep\n"
               "  biglide sweep --controller smc-bs --samples 2000 --seed 1 --workers 4 --out results/sweep\n"
               "  biglide sweep --controller smc-bs --samples 2000 --seed 1 --scheduler tcp://HOST:8786 "
               "--out results/sweep",
        formatter_class=ExamplesFormatter,
    )
    add_controller_option(sp, default=None)
    add_gains_json_option(sp)
    sp.add_argument("--samples", type=int, required=True, metavar="N", help="perturbed plants to sample")
    sp.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    sp.add_argument("--config", metavar="FILE",
                    help="TOML/JSON overrides of the perturbation config; keys: " + ", ".join(DEFAULT_CONFIG))
    sp.add_argument("--chunk", type=int,
                    help="samples per chunk file: the unit of resumption and of a Dask task "
                         f"(default {DEFAULT_CONFIG['chunk']})")
    add_sign_option(sp)
    add_engine_options(sp)
    add_progress_option(sp)
    add_format_option(sp)
    add_cluster_options(sp, "chunk")
    add_json_option(sp, "last stdout line: the summary as JSON")
    sp.add_argument("--out", required=True, metavar="DIR", help="output directory (resumed if it holds "
                                                               "a sweep of the same command)")
    sp.set_defaults(func=cmd_sweep)
    return sp


def _finished_chunks(out) -> int:
    try:
        return len(list(pathlib.Path(out, "chunks").glob("part-*.parquet")))
    except OSError:
        return 0


def cmd_sweep(args) -> int:
    p = load_params_arg(args)
    cfg = load_config(args.config, {"chunk": args.chunk} if args.chunk else None)
    try:
        fmt = args.fig_format or "png"
        summary = run_sweep(args.controller, args.out, samples=args.samples, seed=args.seed,
                            gains=gains_arg(args.gains), config=cfg, params=p,
                            progress=not args.no_progress, sign=args.sign, fig_format=fmt,
                            engine=engine_arg(args), scheduler=args.scheduler,
                            workers=args.workers).attrs
    except KeyboardInterrupt:
        done = _finished_chunks(args.out)
        print(f"biglide sweep: interrupted; {done} finished chunk(s) kept in {args.out}/chunks; "
              "rerun the same command to resume", file=sys.stderr)
        return 130
    except OutputError as err:
        done = _finished_chunks(args.out)
        print(f"biglide sweep: error: {err}; {done} finished chunk(s) kept in {args.out}/chunks: make room "
              "or fix the permissions, then rerun the same command to resume", file=sys.stderr)
        return 2
    print(f"wrote {args.out}/results.parquet ({summary['rollouts']} rollouts), summary.json, "
          f"criteria.{fmt}, failure_map.{fmt}; failure rate {summary['failure_rate']:.3f}; "
          f"marginal throughput {summary['marginal_rollouts_per_s']:.0f} rollouts/s this run")
    if args.json:
        print(json_line(summary))
    return 0
