"""Work spread over the devices: worker threads, each with devices of its own.

A batch of a few members keeps one device busy (``biglide reproduce`` runs 8 members a
call; ``biglide tune``'s gradient steps are one single-threaded program each), so a
command made of many such batches leaves the other cores idle unless independent pieces
of it run at the same time. :class:`DeviceWorkers` runs tasks in threads, one per group
of devices, each task's batches on its thread's group (:func:`~._batch.on_devices`).
The threads also overlap what cannot be overlapped within one program: while one thread
traces a program (Python, holding the interpreter's lock), another's is compiled by XLA
or runs, neither of which holds it.

A task's numbers are those it gives when run alone: a member's numbers do not depend on
the devices it runs on, nor on the batch it is in (``tests/test_batch.py``,
``tests/test_engine.py``).
"""

from __future__ import annotations

import itertools
import threading
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

from ._batch import on_devices


class _Deferred:
    """A call made when its result is first asked for (:class:`DeviceWorkers` without
    devices)."""

    def __init__(self, fn, args, kwargs):
        self._call = (fn, args, kwargs)
        self._done = False
        self._value = None

    def result(self):
        if not self._done:
            fn, args, kwargs = self._call
            self._value = fn(*args, **kwargs)
            self._done = True
        return self._value


class DeviceWorkers:
    """Tasks run in worker threads, one per group of ``groups`` (each a sequence of
    devices), a task's batches on its thread's group, each thread's tasks in the order
    they were submitted, while the caller's thread goes on.

    With ``groups`` None nothing runs beside: a task runs in the caller's thread when
    :meth:`wait` first asks for its result, so the order of the work is the caller's.

    :attr:`stopping` is set when the caller gives up (an exception, Ctrl-C while
    waiting): a long task that polls it (``run_blackbox(stop=...)``) stops after its
    current batch. Used as a context manager, leaving the block waits for the threads,
    after setting :attr:`stopping` and dropping the tasks not begun when it is left by an
    exception.
    """

    def __init__(self, groups=None, *, name: str = "biglide-devices"):
        self.stopping = threading.Event()
        if groups is None:
            self._pool = None
            return
        groups = [tuple(g) for g in groups]
        if not groups or not all(groups):
            raise ValueError(f"every group of devices needs at least one device, got {groups!r}")
        # One thread per group, so that a task's programs are compiled for its group's
        # devices only (an executable belongs to its device: a program run on two devices
        # is compiled twice).
        self._groups = groups
        self._pool = [ThreadPoolExecutor(1, thread_name_prefix=f"{name}-{i}") for i in range(len(groups))]
        self._keys = {}
        self._next = itertools.count()

    @property
    def beside(self) -> bool:
        """Whether the tasks run beside the caller (in threads on devices of their own)."""
        return self._pool is not None

    def submit(self, fn, *args, **kwargs):
        """Queue ``fn(*args, **kwargs)`` on the next group in turn; returns a handle for
        :meth:`wait` (its ``result()`` also gives the result)."""
        return self.submit_for(None, fn, *args, **kwargs)

    def submit_for(self, key, fn, *args, **kwargs):
        """:meth:`submit`, every task of one hashable ``key`` (a controller's name, say)
        on the same group, the keys given to the groups in turn as they first come:
        tasks that share programs then compile them for one group's devices only."""
        if self._pool is None:
            return _Deferred(fn, args, kwargs)
        if key is None:
            index = next(self._next) % len(self._pool)
        else:
            index = self._keys.setdefault(key, next(self._next) % len(self._pool))
        group = self._groups[index]

        def run():
            with on_devices(group):
                return fn(*args, **kwargs)
        return self._pool[index].submit(run)

    def wait(self, task):
        """The task's result (or its exception); interrupted while waiting, the threads
        are told to stop."""
        try:
            return task.result()
        except BaseException:
            self.stopping.set()
            raise

    def close(self, cancel: bool = False):
        """Wait for the threads; with ``cancel``, after telling their tasks to stop and
        dropping those not begun."""
        if cancel:
            self.stopping.set()
        for pool in self._pool or ():
            pool.shutdown(wait=True, cancel_futures=cancel)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(cancel=exc_type is not None)
        return False


# Blocks in flight at once in :func:`overlapped`: two keep both devices busy while one
# block is on the host. `biglide eval`'s 8,192 benchmark rows in blocks of 1,024, one
# process alternating: 1.38-1.62 s (median 1.51) against 1.42-1.90 s (1.73) one block
# after the other; a sweep's chunks of 4,096 runs, whose passes fill the devices, were
# no faster so (17.2 against 15.6 s median for 5,120 samples; BENCHMARKS.md, log row 89).
IN_FLIGHT = 2


def overlapped(fn, items, *, in_flight: int = IN_FLIGHT, name: str = "biglide-blocks"):
    """``(i, fn(*items[i]))`` for every item, in the order they finish: the first in the
    caller's thread (it traces and compiles the programs the others share), then the rest
    ``in_flight`` at a time in worker threads, each block's batches on every device.

    A command that runs its members in blocks (``biglide eval``) otherwise leaves devices
    idle whenever a block is on the host (between the fast engine's passes: gathering
    the results, the accuracy check, the next pass's members) and while a pass of a few
    members (a refinement) keeps one device busy. A block's numbers are those it gives
    alone (a member's do not depend on its batch, nor on what else runs). Interrupted (an
    exception in ``fn``, Ctrl-C while waiting), the blocks not begun are dropped and the
    running ones waited for, their results not given."""
    items = list(items)
    if not items:
        return
    yield 0, fn(*items[0])
    if len(items) == 1:
        return
    pool = ThreadPoolExecutor(max(1, int(in_flight)), thread_name_prefix=name)
    try:
        running = {pool.submit(fn, *items[i]): i for i in range(1, len(items))}
        while running:
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in sorted(done, key=running.get):
                yield running.pop(future), future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


class Ahead:
    """``fn(*args)`` started now in a thread of its own, for work done ahead of the call
    that needs it (a program compiled while the caller computes something else):
    :meth:`join` waits for it. What ``fn`` returns or raises is dropped: the call that
    needs the work does it again where it was not done, and raises there."""

    def __init__(self, fn, *args, name: str = "biglide-ahead"):
        def run():
            try:
                fn(*args)
            except Exception:  # the later call raises it, in its caller's thread
                pass

        self._thread = threading.Thread(target=run, name=name, daemon=True)
        self._thread.start()

    def join(self):
        self._thread.join()
