r"""The array convention of the numerical core: component first, batch anywhere after.

Every model term, plant, controller, reference and criterion is written on *rows*: a
vector quantity is a tuple of its components (``P = (x, y)``, ``q = (q_1, q_2)``, a plant
state ``(q_a1, q_a2, x, y, ...)``), each component an array of any shape, the same for
all of them or broadcastable. One code path then serves

* one member under diffrax (every component a scalar; ``jax.vmap`` adds a batch), and
* a whole batch in the fixed-step driver (every component a ``(B,)`` row of a state laid
  out ``(n, B)``, the batch the contiguous axis, so every XLA kernel is a vectorised loop
  over members).

2x2 systems are solved in closed form on the components, never with ``linalg.solve``.
The public functions of the library keep the user's layout (component *last*,
``P.shape == (..., 2)``) and convert with :func:`pair` / :func:`unpair`.
"""

from __future__ import annotations

import contextlib
import contextvars

import jax
import jax.numpy as jnp


def rows(a):
    """The rows of ``a`` along its first axis, by ``lax.split``: its transpose in
    reverse-mode AD is one concatenate, where indexing each row would transpose to a
    zero-padded copy of the whole array per row (measured 23x against 9.5x a forward
    rollout for the gradient, BENCHMARKS.md)."""
    if a.shape[0] == 0:
        return ()
    return tuple(r.reshape(r.shape[1:]) for r in jax.lax.split(a, (1,) * a.shape[0], axis=0))


def stack_rows(rs):
    """The inverse of :func:`rows`: one array with the components along the first axis."""
    return jnp.stack(jnp.broadcast_arrays(*rs))


def pair(v):
    """The two components of a user-layout array ``(..., 2)`` (or of a pair of rows)."""
    if isinstance(v, tuple):
        return v
    v = jnp.asarray(v)
    return v[..., 0], v[..., 1]


def unpair(a, b):
    """Two components as one user-layout array ``(..., 2)``."""
    return jnp.stack(jnp.broadcast_arrays(a, b), -1)


def each(fn, *pairs):
    """``fn`` applied component by component: ``each(f, u, v) = (f(u[0], v[0]), f(u[1], v[1]))``."""
    return tuple(fn(*parts) for parts in zip(*pairs))


# One member (unvmapped, or a vmap of one) is left as it is: its kernels are scalar, and
# recomputing a chain in each consumer is cheaper than the kernel boundary a materialised
# value costs (one rollout on one core: 2.9-3.0 ms unmarked against 3.9-4.0 ms
# materialised; BENCHMARKS.md, log row 53).
@jax.custom_batching.custom_vmap
def _once_primal(r):
    return r


@_once_primal.def_vmap
def _once_batched(axis_size, in_batched, r):
    if axis_size > 1:
        r = _materialised(r)
    return r, in_batched[0]


def _materialised(r):
    return r / (1.0 + 0.0 * r)


def _identity_derivative(fn):
    """``fn`` (the identity on finite values) with the identity as its derivative."""
    wrapped = jax.custom_jvp(fn)
    wrapped.defjvp(lambda primals, tangents: (wrapped(primals[0]), tangents[0]))
    return wrapped


_once = _identity_derivative(_once_primal)
# In the batch-last driver's field every row is a whole batch, with no vmap to say so.
_once_batch_last = _identity_derivative(_materialised)


# Set while the batch-last driver traces its field (sim/_fixedstep.py): its rows are
# ``(B,)`` arrays outside any vmap, where the shared values of the field are recomputed
# in every kernel unless materialised (BENCHMARKS.md, log row 84). A trace-time switch,
# read by computed_once only.
_BATCH_LAST = contextvars.ContextVar("biglide_batch_last_rows", default=False)


@contextlib.contextmanager
def batch_last_rows():
    """Within it, :func:`computed_once` materialises unvmapped rows too: the batch-last
    driver traces its field in it, where every row is a whole batch."""
    token = _BATCH_LAST.set(True)
    try:
        yield
    finally:
        _BATCH_LAST.reset(token)


def computed_once(rs):
    """The rows ``rs`` (any pytree of arrays), their finite values unchanged, computed once
    where they hold a batch: under ``jax.vmap`` of more than one member, and in the
    batch-last driver's field (:func:`batch_last_rows`).

    XLA's CPU fusion recomputes a chain of cheap elementwise operations inside every
    kernel that consumes it (it duplicates producers freely unless they are "expensive",
    such as a division), so a value that feeds several output rows (the force, the
    measurement) is otherwise evaluated once per row that uses it. A division by a value XLA
    cannot prove to be one (``1 + 0 r``, not folded for floats) makes the chain
    expensive, so it is materialised once and read by every consumer (an
    ``optimization_barrier`` does not: XLA's CPU pipeline removes it before fusion). The
    derivative is the identity (a custom JVP). On one member it is the identity (see
    ``_once_primal``). A non-finite value becomes NaN, which is
    still a non-finite state to the failure bits. Measured in BENCHMARKS.md, log rows 50
    and 84."""
    if _BATCH_LAST.get():  # a value shared by the batch (a scalar row) has nothing to save
        once = lambda r: _once_batch_last(r) if jnp.ndim(r) > 0 else r
    else:
        once = _once
    return jax.tree.map(lambda r: once(r) if jnp.issubdtype(jnp.result_type(r), jnp.floating) else r, rs)
