"""Work run beside the caller's: a thread of its own whose batches go to other devices.

``biglide tune``'s gradient steps are one single-threaded program each, on the first
device; on a machine with more (the ``biglide`` command makes each core a device) the
baseline's value, the black-box comparison and the figures run here, on the others, at
the same time.
"""

from __future__ import annotations

from ..sim._workers import DeviceWorkers


class Alongside(DeviceWorkers):
    """Tasks run one after another in a thread of their own, their batches on ``devices``
    (:func:`~biglide_jax.sim.on_devices`, which also makes the first of them JAX's
    default device for the thread), while the caller's thread goes on: a
    :class:`~biglide_jax.sim._workers.DeviceWorkers` of one group.

    With ``devices`` None (a process with one device) nothing runs beside: a task runs in
    the caller's thread when :meth:`wait` first asks for its result.
    """

    def __init__(self, devices=None):
        super().__init__(None if devices is None else [devices], name="biglide-alongside")
