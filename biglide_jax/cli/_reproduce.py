"""``biglide reproduce``: the paper's comparison with figures and a report."""

from __future__ import annotations

from ..studies._reproduce import reproduce
from ._args import (
    add_engine_options, add_format_option, add_json_option, add_progress_option, engine_arg, json_line,
    load_params_arg,
)


def add_parser(sub, parents):
    sp = sub.add_parser(
        "reproduce", parents=parents, help="the paper's comparison, with figures and a report",
        description="Run the paper's study (5 controllers x T1-T4 x dm in {0, 0.816}) on the elastic "
                    "and rigid plants, a damping/measurement sensitivity study and the payload "
                    "capacity; beyond the paper, the same for the elastic-aware laws composite and "
                    "cascade (measurement both) and which controller to pick on this robot; write "
                    "metrics.csv, figures and report.md.",
    )
    sp.add_argument("--out", default="results/reproduce", metavar="DIR", help="default results/reproduce")
    sp.add_argument("--capacity-iters", type=int, default=6, metavar="N",
                    help="trisection rounds of the payload-capacity search (default 6)")
    sp.add_argument("--tuned", metavar="DIR", default=None,
                    help="add tuned controllers to the comparison (as NAME-tuned): a directory "
                         "written by `biglide tune`, or a directory of them (e.g. results/tune); "
                         "for each plant the tunes made on that plant are preferred")
    # adaptive by default: the whole study was measured slower on the fast engine (warm
    # cache, 290 s against 269 s: many of its runs fail and go to the adaptive path after
    # both fixed steps; BENCHMARKS.md, log row 61; 63.9-66.6 s against 48.8-49.0 s, row 77; on
    # the device workers 48.9-50.3 s against 36.9-37.7 s, row 78)
    add_engine_options(sp, default="adaptive")
    add_format_option(sp)
    add_progress_option(sp)
    add_json_option(sp, "last stdout line: a JSON summary")
    sp.set_defaults(func=cmd_reproduce)
    return sp


def cmd_reproduce(args) -> int:
    summary = reproduce(args.out, load_params_arg(args), progress=not args.no_progress,
                        capacity_iters=args.capacity_iters, tuned=args.tuned,
                        fig_format=args.fig_format or "png", engine=engine_arg(args)).attrs
    print(f"wrote {summary['out']}/metrics.csv, metrics_rigid.csv, sensitivity.csv, capacity.csv, "
          f"{summary['figures']} figures and report.md in {summary['seconds']} s")
    print(f"stable runs: elastic {summary['stable_elastic']}/{summary['runs_per_plant']}, "
          f"rigid {summary['stable_rigid']}/{summary['runs_per_plant']}")
    ea = summary.get("elastic_aware")
    if ea:
        print(f"beyond the paper: pick {ea['pick']}; elastic-aware stable runs: elastic "
              f"{ea['stable_elastic']}, rigid {ea['stable_rigid']}")
    if args.json:
        print(json_line(summary))
    return 0
