"""``biglide animate``: a GIF or MP4 of one rollout, simulated here or read from a saved series."""

from __future__ import annotations

from ..io._animate import VIDEO_FORMATS, animate
from ._args import add_json_option, json_line, load_params_arg, number
from ._simulate import add_simulation_options, run_from_args


def add_parser(sub, parents):
    sp = sub.add_parser(
        "animate", parents=parents, help="a GIF or MP4 of one rollout: carts, springs, struts, paths",
        description="Animate one rollout: the rail, the actuators and their springs (elastic plant; the "
                    "deflection magnified by --exaggerate), the carts, struts and platform, the reference "
                    "and the traced path, the time and the criteria so far. The rollout is simulated "
                    "with the options of `biglide simulate`, or read with --series from a file written "
                    "by `biglide simulate --save`.",
        epilog="example: biglide animate --controller smc-bs --trajectory T2 --plant rigid --out t2.gif",
    )
    add_simulation_options(sp)
    sp.add_argument("--series", metavar="FILE",
                    help="animate this saved series (.csv, .parquet or .npz of `biglide simulate --save`) "
                         "instead of simulating; --plant and --dm still say what to draw")
    sp.add_argument("--out", required=True, metavar="FILE", help="the video: " + " or ".join(VIDEO_FORMATS))
    sp.add_argument("--fps", type=number, default=20.0, help="frames per second (default 20)")
    sp.add_argument("--duration", type=number, metavar="S",
                    help="length of the video in seconds (default: the rollout's, real time)")
    sp.add_argument("--exaggerate", type=number, default=5.0, metavar="K",
                    help="magnification of the springs' deflection in the drawing (default 5)")
    sp.add_argument("--samples", type=int, default=401, metavar="N",
                    help="samples saved from the simulation (default 401)")
    add_json_option(sp)
    sp.set_defaults(func=cmd_animate)
    return sp


def cmd_animate(args) -> int:
    p = load_params_arg(args)
    if args.series:
        source, name = args.series, args.series
    else:
        source, name = run_from_args(args, max(args.samples, 3))
    info = animate(source, args.out, p, elastic=args.plant == "elastic", dm=args.dm, fps=args.fps,
                   duration=args.duration, exaggerate=args.exaggerate,
                   title=f"{args.controller if not args.series else ''} {args.plant} plant, {name}".strip())
    if args.json:
        print(json_line(info))
    else:
        print(f"wrote {info['path']}: {info['frames']} frames at {info['fps']:g} fps, "
              f"{info['size'][0]}x{info['size'][1]} px")
    return 0
