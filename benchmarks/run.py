"""Run the throughput benchmark of issue 6 and write BENCHMARKS.md (``biglide bench``).

    python benchmarks/run.py            # full run, about 8-10 minutes on 2 cores
    python benchmarks/run.py --quick    # batches 1 and 64 only

The benchmark itself lives in ``biglide_jax/_bench.py`` (so that ``biglide bench`` works
from an installed package); this file is a thin wrapper that writes the report next to
the repository's README. The NumPy vector field and the C loop it compares against are
``benchmarks/numpy_field.py`` and ``benchmarks/rollout.c``.
"""

import pathlib
import sys

from biglide_jax._bench import main

if __name__ == "__main__":
    args = sys.argv[1:]
    if not any(a == "--out" or a.startswith("--out=") for a in args):
        args += ["--out", str(pathlib.Path(__file__).resolve().parent.parent / "BENCHMARKS.md")]
    sys.exit(main(args))
