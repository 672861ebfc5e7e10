"""Work run beside the caller's: a thread of its own whose batches go to other devices.

``biglide tune``'s gradient steps are one single-threaded program each, on the first
device; on a machine with more (the ``biglide`` command makes each core a device) the
baseline's value, the black-box comparison and the figures run here, on the others, at
the same time.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

from ..sim._batch import on_devices


class _Deferred:
    """A call made when its result is first asked for (:class:`Alongside` without devices)."""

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


class Alongside:
    """Tasks run one after another in a thread of their own, their batches on ``devices``
    (:func:`~biglide_jax.sim.on_devices`, which also makes the first of them JAX's
    default device for the thread), while the caller's thread goes on.

    A task's numbers are those it gives when run alone: a member's numbers do not depend
    on the devices it runs on. With ``devices`` None (a process with one device) nothing
    runs beside: a task runs in the caller's thread when :meth:`wait` first asks for its
    result, so the order of the work is the caller's.

    :attr:`stopping` is set when the caller gives up (an exception, Ctrl-C while
    waiting): a long task that polls it (``run_blackbox(stop=...)``) stops after its
    current batch. Used as a context manager, leaving the block waits for the thread,
    after setting :attr:`stopping` and dropping the tasks not begun when it is left by an
    exception.
    """

    def __init__(self, devices=None):
        self.stopping = threading.Event()
        self._devices = None if devices is None else tuple(devices)
        self._pool = None if devices is None else ThreadPoolExecutor(1, thread_name_prefix="biglide-alongside")

    @property
    def beside(self) -> bool:
        """Whether the tasks run beside the caller (in a thread on devices of their own)."""
        return self._pool is not None

    def submit(self, fn, *args, **kwargs):
        """Queue ``fn(*args, **kwargs)``; returns a handle for :meth:`wait`."""
        if self._pool is None:
            return _Deferred(fn, args, kwargs)

        def run():
            with on_devices(self._devices):
                return fn(*args, **kwargs)
        return self._pool.submit(run)

    def wait(self, task):
        """The task's result (or its exception); interrupted while waiting, the thread is
        told to stop."""
        try:
            return task.result()
        except BaseException:
            self.stopping.set()
            raise

    def close(self, cancel: bool = False):
        """Wait for the thread; with ``cancel``, after telling its task to stop and
        dropping those not begun."""
        if cancel:
            self.stopping.set()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=cancel)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close(cancel=exc_type is not None)
        return False
