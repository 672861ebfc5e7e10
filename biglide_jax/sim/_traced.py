r"""Traced programs kept between runs, beside JAX's persistent compilation cache.

A command's second run loads its XLA executables from the compilation cache, but JAX looks
an executable up only after it has traced the Python program and lowered it, and the
library's programs take seconds to trace: a warm ``biglide tune --steps 2 --no-compare``
spent 30.6 of its 60.7 s tracing and 4.6 s lowering (cProfile; BENCHMARKS.md, log row
66). This store keeps each program's lowered form, ``jax.export``'s serialised StableHLO,
in ``<compilation cache>/biglide-traced/``; the next run deserialises it and compiles it,
which the compilation cache answers, without tracing. The lowered program is the one the
trace would give, so every result is the same bit for bit (``tests/test_traced.py``).

A stored program is used only where its key holds everything its trace depends on:

- the program, a module-level function of this package without a closure (a closure's
  captured values are not in its arguments);
- the static part of its arguments (:func:`~biglide_jax.sim._jit.filter_jit`'s split): the
  pytree structure with each node's type and data and every static leaf, all of types
  from this package, Python, NumPy, JAX or the JAX libraries it builds on (a user's own
  plant or controller class may change between runs without its name changing); arrays
  by their bytes, containers item by item, and no value whose text is an address
  or an abbreviation (:func:`_describe`);
- the shape, dtype and weak type of every traced leaf;
- the source of every module of this package, the versions of JAX and of the libraries
  traced into the programs, and the JAX settings that change a trace (``jax_enable_x64``,
  the default matmul precision, dtype promotion), and the backend.

Anything else (arguments under a trace, as when a user differentiates a driver; a program
``jax.export`` refuses) runs the usual way, and so does every program while JAX's
compilation cache is off.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import inspect
import os
import pathlib
import pickle
import threading
import types
from importlib import metadata

import jax
import numpy as np

_FORMAT = 1
_LIBRARIES = ("jax", "jaxlib", "equinox", "diffrax", "optimistix", "lineax", "numpy")
_MODULES = ("biglide_jax", "builtins", "numpy", "jax", "jaxlib", "equinox", "diffrax",
            "optimistix", "lineax")
_SETTINGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_dtype_promotion")

stats = {"loaded": 0, "stored": 0, "traced": 0}  # per process, for the tests and benchmarks


def store_dir() -> pathlib.Path | None:
    """Where the programs are kept: beside JAX's compilation cache, when it is on."""
    cache = jax.config.jax_compilation_cache_dir
    return pathlib.Path(cache) / "biglide-traced" if cache else None


@functools.cache
def _fingerprint() -> str:
    """The package's sources, the libraries' versions, the trace-changing settings."""
    h = hashlib.sha256(f"format {_FORMAT}".encode())
    root = pathlib.Path(__file__).resolve().parents[1]
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    for lib in _LIBRARIES:
        try:
            h.update(f"{lib} {metadata.version(lib)}".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{lib} -".encode())
    for name in _SETTINGS:
        h.update(f"{name}={getattr(jax.config, name, None)!r}".encode())
    h.update(jax.default_backend().encode())
    return h.hexdigest()


def _known(obj) -> bool:
    module = getattr(obj, "__module__", None) or ""
    return module.split(".")[0] in _MODULES


def eligible(fn) -> bool:
    """Whether ``fn`` may be stored at all: a closure-free function of this package."""
    return (isinstance(fn, types.FunctionType) and fn.__closure__ is None
            and fn.__module__.split(".")[0] == "biglide_jax")


def _describe(v) -> str | None:
    """A text for a static value that is the same in every process and differs wherever
    the value does, or None where there is none."""
    if v is None or isinstance(v, (bool, int, float, complex, str, bytes)):
        return f"{type(v).__name__}:{v!r}"
    if isinstance(v, (tuple, list, frozenset)):
        items = [_describe(x) for x in (sorted(v, key=repr) if isinstance(v, frozenset) else v)]
        return None if any(x is None for x in items) else f"{type(v).__name__}({','.join(items)})"
    if isinstance(v, dict):
        items = [(_describe(k), _describe(x)) for k, x in v.items()]
        if any(k is None or x is None for k, x in items):
            return None
        return "dict(" + ",".join(f"{k}:{x}" for k, x in items) + ")"
    if isinstance(v, (np.ndarray, np.generic, jax.Array)):
        arr = np.asarray(v)
        digest = hashlib.sha256(np.ascontiguousarray(arr).tobytes()).hexdigest()
        return f"ndarray:{arr.dtype}{arr.shape}:{digest}"
    if isinstance(v, np.dtype):
        return f"dtype:{v}"
    if inspect.isfunction(v) or inspect.isclass(v) or inspect.isbuiltin(v):
        return f"{v.__module__}.{v.__qualname__}" if _known(v) else None
    if isinstance(v, Constant):
        return v.text
    if not _known(type(v)):
        return None
    kind = f"{type(v).__module__}.{type(v).__qualname__}"
    leaves, treedef = jax.tree.flatten(v)
    if not (len(leaves) == 1 and leaves[0] is v):  # a pytree (an equinox module)
        texts = [_describe_tree(treedef)] + [_describe(x) for x in leaves]
        return None if any(t is None for t in texts) else f"{kind}<{'|'.join(texts)}>"
    if dataclasses.is_dataclass(v):  # field by field
        texts = [(f.name, _describe(getattr(v, f.name))) for f in dataclasses.fields(v)]
        if any(t is None for _, t in texts):
            return None
        return f"{kind}(" + ",".join(f"{n}={t}" for n, t in texts) + ")"
    # Another object of the libraries (a sentinel, an enum member): by its type and repr,
    # unless that is an address or an abbreviation, which could hide a difference.
    text = repr(v)
    if " at 0x" in text or "..." in text:
        return None
    return f"{kind}:{text}"


class Constant:
    """A static argument compared, hashed and keyed by its content (:func:`_describe`):
    for a program's constant that is not hashable itself, such as the tuner's
    parameterisation, which holds the controller's arrays. ``value`` is the object."""

    def __init__(self, value):
        self.value = value
        self.text = _describe(value)

    def __hash__(self):
        return hash(self.text) if self.text is not None else id(self)

    def __eq__(self, other):
        if not isinstance(other, Constant):
            return NotImplemented
        return self is other or (self.text is not None and self.text == other.text)

    def __repr__(self):
        return f"Constant({type(self.value).__qualname__})"


def _describe_tree(treedef) -> str | None:
    """The structure with every node's type (module and name) and data, or None."""
    data = treedef.node_data()
    if data is None:
        return "*"
    kind, aux = data
    aux_text = _describe(aux)
    if not _known(kind) or aux_text is None:
        return None
    parts = [_describe_tree(child) for child in treedef.children()]
    if any(p is None for p in parts):
        return None
    return f"{kind.__module__}.{kind.__qualname__}[{aux_text}]({','.join(parts)})"


def avals_of(traced) -> tuple:
    """The shape, dtype and weak type of each traced leaf."""
    return tuple((tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False))) for x in traced)


def join(treedef, static, traced, marker):
    """The arguments ``(args, kwargs)`` again from :func:`~biglide_jax.sim._jit.filter_jit`'s
    split: the traced leaves put back at their markers among the static ones."""
    it = iter(traced)
    return jax.tree.unflatten(treedef, [next(it) if v is marker else v for v in static])


def program_key(fn, options, treedef, static, avals, marker) -> str | None:
    """The key of one program (module doc), or None where it cannot be complete."""
    tree = _describe_tree(treedef)
    leaves = [("<traced>" if v is marker else _describe(v)) for v in static]
    if tree is None or any(text is None for text in leaves):
        return None
    h = hashlib.sha256(_fingerprint().encode())
    for part in (f"{fn.__module__}.{fn.__qualname__}", repr(options), tree, "|".join(leaves), repr(avals)):
        h.update(b"\0" + part.encode())
    return h.hexdigest()


class _Leaf:
    """A leaf's place in a stored output structure."""


def _named(call, fn):
    """``call`` under ``fn``'s name, so that JAX's compilation log (``JAX_LOG_COMPILES``)
    and profiles say which library function a stored program is."""

    def program(*args):
        return call(*args)

    program.__name__ = program.__qualname__ = getattr(fn, "__name__", "program")
    return program


class Store:
    """The programs of one :func:`~biglide_jax.sim._jit.filter_jit` function: ``run``
    gives its outputs from a stored program, or None where the usual path must run."""

    def __init__(self, fn, compile_options):
        self.fn, self.compile_options = fn, compile_options
        self._programs = {}  # (treedef, static, avals) -> (jitted call, output treedef) or None

    def run(self, treedef, static, traced, marker):
        directory = store_dir()
        if directory is None or any(isinstance(x, jax.core.Tracer) for x in traced):
            return None
        avals = avals_of(traced)
        mem_key = (treedef, static, avals)
        try:
            program = self._programs.get(mem_key, False)
        except TypeError:  # an unhashable static leaf: the usual path says so
            return None
        if program is False:
            program = self._programs[mem_key] = self._load_or_export(
                directory, treedef, static, traced, avals, marker)
        if program is None:
            return None
        call, out_tree = program
        return jax.tree.unflatten(out_tree, call(*traced))

    def _load_or_export(self, directory, treedef, static, traced, avals, marker):
        options = self.compile_options() if callable(self.compile_options) else self.compile_options
        key = program_key(self.fn, sorted((options or {}).items()), treedef, static, avals, marker)
        if key is None:
            return None
        path = directory / f"{key}.exported"
        try:
            blob, skeleton = pickle.loads(path.read_bytes())
            exported = jax.export.deserialize(blob)
            out_tree = jax.tree.structure(skeleton, is_leaf=lambda x: isinstance(x, _Leaf))
            stats["loaded"] += 1
        except Exception:  # absent, unreadable or from another format: trace it
            exported, out_tree = self._export(treedef, static, traced, marker)
            if exported is None:
                return None
            self._write(path, exported, out_tree)
        return jax.jit(_named(exported.call, self.fn), compiler_options=options), out_tree

    def _export(self, treedef, static, traced, marker):
        fn, out = self.fn, {}

        def flat(*leaves):
            args, kwargs = join(treedef, static, leaves, marker)
            leaves_out, out["tree"] = jax.tree.flatten(fn(*args, **kwargs))
            return leaves_out

        shapes = [jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=getattr(x, "weak_type", False))
                  for x in traced]
        try:
            exported = jax.export.export(jax.jit(flat))(*shapes)
        except Exception:  # a program jax.export refuses runs the usual way
            return None, None
        stats["traced"] += 1
        return exported, out["tree"]

    @staticmethod
    def _write(path, exported, out_tree):
        skeleton = jax.tree.unflatten(out_tree, [_Leaf() for _ in range(out_tree.num_leaves)])
        try:
            blob = pickle.dumps((exported.serialize(), skeleton))
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp")  # per thread too
            tmp.write_bytes(blob)
            os.replace(tmp, path)
            stats["stored"] += 1
        except Exception:  # an unpicklable output structure, a read-only cache: not kept
            pass
