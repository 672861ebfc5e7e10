"""Run the throughput benchmark and write its section of BENCHMARKS.md.

    python benchmarks/run.py                      # full run, about 50 minutes on 2 cores
    python benchmarks/run.py --no-commands        # without the commands (g), about 16 minutes
    python benchmarks/run.py --quick --no-write   # batches 1 and 64 only, printed (about 6 min)

The measurements are ``harness.py`` (JAX in subprocesses: ``workers.py``, ``startup.py``),
the baselines ``baselines.py`` (SciPy over the NumPy model of ``reference_model.py``, the
C loop of ``rollout.c``), the markdown ``report.py``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from harness import run_all
from report import report, write_markdown

DEFAULT_OUT = pathlib.Path(__file__).resolve().parent.parent / "BENCHMARKS.md"


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python benchmarks/run.py",
        description="Measure batched rollouts, SciPy LSODA, a scalar C loop, gradients, start-up, "
                    "memory and the biglide commands on this machine and write the report.")
    ap.add_argument("--out", default=str(DEFAULT_OUT),
                    help="markdown file to write (default: the repository's BENCHMARKS.md)")
    ap.add_argument("--json", default=None, help="also write every figure as JSON here")
    ap.add_argument("--quick", action="store_true", help="batches 1 and 64 only (a smoke test)")
    ap.add_argument("--reps", type=int, default=3, help="timed repetitions per figure (best is kept)")
    ap.add_argument("--scipy-runs", type=int, default=3, help="SciPy rollouts timed (default: %(default)s)")
    ap.add_argument("--no-commands", action="store_true",
                    help="skip (g), the biglide commands as users run them (eval, sweep, reproduce, "
                         "tune, each cold and warm: about 33 minutes)")
    ap.add_argument("--no-write", action="store_true", help="print the report instead of writing it")
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    res = run_all(quick=args.quick, reps=args.reps, scipy_runs=args.scipy_runs,
                  commands=not args.no_commands, log=log)
    if args.json:  # first: the measurements survive a failure of the report
        pathlib.Path(args.json).write_text(json.dumps(res, indent=1))
    body = report(res)
    if args.no_write:
        print(body)
    else:
        write_markdown(pathlib.Path(args.out), body)
        log(f"[bench] wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
