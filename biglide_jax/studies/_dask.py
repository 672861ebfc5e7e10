"""Chunks of a study on a Dask cluster (``--scheduler ADDRESS`` or ``--workers N``).

The driver (the process that runs ``biglide sweep`` or ``biglide eval``) submits one task
per chunk; a worker computes the chunk with the library's batched engine on its own
devices and returns the result arrays; the driver writes them exactly as an in-process
run does, so the output is the same, byte for byte, whatever the number of workers.

The ``distributed`` package is imported here only, inside the functions that need it: a
run without ``--scheduler``/``--workers`` never loads it (it is the optional ``dask``
extra). Faults: a task whose worker dies is rescheduled by the scheduler on another
worker (up to ``distributed.scheduler.allowed-failures`` deaths of the same task, 3 by
default; then :class:`ClusterError`), and a task that raises is retried ``RETRIES`` times.
"""

from __future__ import annotations

import contextlib
import os
import socket
import uuid

import jax

from .._errors import ClusterError, ConfigError

RETRIES = 2  # a task that raises (a transient error on its worker) is run up to 3 times
ALLOWED_FAILURES = 3  # worker deaths one task survives on a local cluster (Dask's default)
EXTRA_HINT = "pip install 'biglide-jax[dask]' (the distributed package)"


def check_cluster_options(scheduler=None, workers=None) -> bool:
    """Validate ``scheduler``/``workers``; True when the run goes to a cluster."""
    if scheduler is not None and workers is not None:
        raise ConfigError("--scheduler and --workers exclude each other: connect to a running "
                          "scheduler, or start a local cluster of N workers")
    if workers is not None and (not isinstance(workers, int) or isinstance(workers, bool) or workers < 1):
        raise ConfigError(f"--workers {workers!r} must be a positive integer")
    if isinstance(scheduler, str) and not scheduler.strip():
        raise ConfigError("--scheduler needs an address, e.g. tcp://127.0.0.1:8786")
    return scheduler is not None or workers is not None


def _distributed():
    # distributed is an optional heavy dependency (the `dask` extra, tens of modules and
    # a tornado event loop): imported only when a run is sent to a cluster.
    try:
        import distributed
    except ModuleNotFoundError:
        raise ConfigError(f"--scheduler/--workers need Dask: {EXTRA_HINT}") from None
    return distributed


@contextlib.contextmanager
def cluster_client(scheduler=None, workers=None, *, say=None):
    """A ``distributed.Client``: ``scheduler`` (an address, or a Client, used as is) or a
    local cluster of ``workers`` processes of one thread each, closed at the end.

    ``say(line)`` receives one line: the workers, their threads and the dashboard address.
    """
    distributed = _distributed()
    if isinstance(scheduler, distributed.Client):
        _announce(scheduler, say)
        yield scheduler
        return
    with contextlib.ExitStack() as stack:
        if workers is not None:
            # distributed.scheduler.allowed-failures is read by the scheduler, which runs
            # in this process for a local cluster.
            dask = _dask_config()
            stack.enter_context(dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES}))
            cluster = stack.enter_context(distributed.LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True))
            client = stack.enter_context(distributed.Client(cluster))
        else:
            try:
                client = stack.enter_context(distributed.Client(scheduler))
            except (OSError, ValueError) as err:
                raise ClusterError(f"cannot connect to the Dask scheduler at {scheduler}: {err} (is `dask "
                                   "scheduler` running there, its port open?)") from None
            if not _scheduler_info(client).get("workers"):
                if say is not None:
                    say(f"dask: no worker at {scheduler} yet; waiting for one to join "
                        f"(dask worker {scheduler} --nworkers 1 --nthreads 1)")
                client.wait_for_workers(1)
        _announce(client, say)
        yield client


def _dask_config():
    # dask itself comes with distributed (the same optional dependency).
    import dask
    return dask


def _scheduler_info(client) -> dict:
    """The scheduler's information on every worker (some versions list 5 unless asked)."""
    try:
        return client.scheduler_info(n_workers=-1)
    except TypeError:  # distributed before n_workers existed: all of them
        return client.scheduler_info()


def _announce(client, say):
    if say is None:
        return
    info = _scheduler_info(client)
    ws = info.get("workers", {})
    threads = sum(int(w.get("nthreads", 0)) for w in ws.values())
    try:
        link = client.dashboard_link
    except Exception:  # no dashboard service (bokeh not installed on the scheduler)
        link = None
    dash = f"dashboard {link}" if link else "no dashboard (install bokeh where the scheduler runs)"
    say(f"dask: {len(ws)} worker(s), {threads} thread(s) at {info.get('address', '?')}; {dash}")


def _on_worker(fn, args):
    """Run ``fn(*args)`` on a worker; also say whether it computed in float64 and where."""
    return fn(*args), bool(jax.config.jax_enable_x64), f"{socket.gethostname()} pid {os.getpid()}"


def map_chunks(client, fn, arg_list, *, name: str):
    """Yield ``(i, fn(*arg_list[i]))`` as the tasks finish on the cluster, in any order.

    Every task's key is ``NAME-RUN-i`` (RUN unique to this call), so the dashboard groups
    them under ``NAME`` and two runs on one scheduler never share a result. A worker that
    computed in another precision than this process (``JAX_ENABLE_X64`` set differently
    in its environment) stops the run: its results would differ from an in-process run.
    """
    distributed = _distributed()
    run = uuid.uuid4().hex[:8]
    futures = [client.submit(_on_worker, fn, tuple(args), key=f"{name}-{run}-{i:06d}", pure=False,
                             retries=RETRIES) for i, args in enumerate(arg_list)]
    index = {f.key: i for i, f in enumerate(futures)}
    pending = set(index)
    x64 = bool(jax.config.jax_enable_x64)
    try:
        for fut in distributed.as_completed(futures):
            pending.discard(fut.key)
            try:
                result, worker_x64, where = fut.result()
            except distributed.KilledWorker as err:
                raise ClusterError(f"{name} {index[fut.key]} was lost: the workers running it died more "
                                   f"often than the scheduler allows (distributed.scheduler.allowed-"
                                   f"failures; {err})") from None
            if worker_x64 != x64:
                raise ClusterError(f"the worker on {where} computes in float{64 if worker_x64 else 32} and "
                                   f"this process in float{64 if x64 else 32}: set JAX_ENABLE_X64 alike "
                                   f"(or unset it) for the workers and the driver")
            fut.release()
            yield index[fut.key], result
    finally:
        if pending:  # stopped early (an error, Ctrl-C): the cluster drops the rest
            client.cancel([f for f in futures if f.key in pending])
