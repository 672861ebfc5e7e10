"""Session set-up shared by every test module.

**One XLA compilation cache per test run.** Most of the suite's time is XLA compiling the
closed loop's programs, and the same program is often compiled again by the second
worker process, by the ``biglide`` commands the CLI tests start, and by the Dask
workers. The controller process (or the only process, without xdist) creates a fresh
directory for JAX's persistent compilation cache and exports it before any worker starts,
so every process of this run shares it, and removes it at the end: nothing is reused
from an earlier run, and a cached program is the very executable the compiling process
produced, so no result can differ. A directory the user set (``JAX_COMPILATION_CACHE_DIR``)
is used as it is and kept.
"""

from __future__ import annotations

import os
import shutil
import tempfile

_CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"
_created: list[str] = []


def pytest_configure(config):
    if hasattr(config, "workerinput") or os.environ.get(_CACHE_ENV):
        return  # a worker inherits the controller's directory; a user's one is kept
    path = tempfile.mkdtemp(prefix="biglide-test-xla-cache-")
    _created.append(path)
    os.environ[_CACHE_ENV] = path
    # Programs that compile in under half a second are not worth a file each.
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
    import jax  # noqa: E402  (already imported by a plugin or not: the option is read now)

    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def pytest_unconfigure(config):
    for path in _created:
        shutil.rmtree(path, ignore_errors=True)
