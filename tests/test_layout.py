"""The package's structure, read from its source with ``ast``, and its float64 default.

Layers, lowest first; a module imports only from its own layer or lower ones, and the
package's ``__init__.py`` (the public API) sits above them all::

    _errors, _failure, _rows < model < plants = trajectories < controllers < sim < analysis
    < io < studies < tuning < cli

Every import counts, those inside functions included. Each check returns the list of
problems it found, so that a failure names the module, the line and the import, and
``test_checks_catch_violations`` runs the same checks on a small package built to break
each rule.
"""

from __future__ import annotations

import ast
import os
import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "biglide_jax"

LAYERS = {
    "_errors": 0, "_failure": 0, "_rows": 0,
    "model": 1,
    "plants": 2, "trajectories": 2,
    "controllers": 3,
    "sim": 4,
    "analysis": 5,
    "io": 6,
    "studies": 7,
    "tuning": 8,
    "cli": 9,
}
TOP = max(LAYERS.values()) + 1  # the package's __init__.py
MAX_LINES = 600

# Imports inside a function or class body, {(module, imported module): why}. Only an
# optional heavy dependency earns one (its import cost is paid only by the code that needs
# it); any other such import fails the test until it is listed here with its reason.
FUNCTION_IMPORTS: dict[tuple[str, str], str] = {
    ("biglide_jax.studies._dask", "distributed"): "optional (the `dask` extra) and heavy: loaded only "
                                                  "by a run given --scheduler or --workers",
    ("biglide_jax.studies._dask", "dask"): "comes with distributed, for its config, on the same runs only",
    ("biglide_jax.analysis._linear", "control"): "python-control takes about 1.5 s to import (scipy.signal, "
                                                 "matplotlib.pyplot), more than the rest of the package: "
                                                 "loaded by the linear analysis only",
    ("biglide_jax.analysis._frequency", "control"): "the same, for the frequency analysis",
    ("biglide_jax.tuning._baselines", "cma"): "optional at run time (without it biglide tune reports "
                                              "CMA-ES as n/a) and about 1.2 s to import with scipy.stats",
}

# Module-level imports under ``try``/``if``: fallbacks for a dependency that depends on the
# Python version or is optional, {(module, imported module): why}.
GUARDED_IMPORTS = {
    ("biglide_jax.model._params", "tomllib"): "the TOML reader of the standard library from Python 3.11",
    ("biglide_jax.model._params", "tomli"): "its backport on Python 3.10, a dependency there",
    ("biglide_jax.studies._sweep", "tomllib"): "the TOML reader of the standard library from Python 3.11",
    ("biglide_jax.studies._sweep", "tomli"): "its backport on Python 3.10, a dependency there",
    ("biglide_jax.io._animate", "imageio_ffmpeg"): "optional (the `video` extra): the ffmpeg binary "
                                                  "MP4 needs; GIF is written without it",
    ("biglide_jax.io._files", "fcntl"): "POSIX only: the lock of a sweep's directory (not taken on Windows)",
}

# The package starts no process and builds no native code: that is the benchmark harness's
# job (benchmarks/, outside the package).
FORBIDDEN_MODULES = {
    "subprocess": "starts processes",
    "pty": "starts processes",
    "distutils": "drives a C compiler",
    "setuptools": "drives a C compiler",
    "cffi": "builds and loads C code",
    "ctypes": "loads native code",
}
FORBIDDEN_OS_CALLS = re.compile(r"^(system|popen|exec\w*|spawn\w*|posix_spawn\w*|fork\w*)$")
COMPILER_COMMAND = re.compile(r"^\s*(\S*/)?(gcc|g\+\+|cc|c\+\+|clang|clang\+\+|nvcc|icc|icx|tcc)(\s|$)")


# --- reading the package ---------------------------------------------------------------

def package_modules(root: pathlib.Path) -> dict[str, pathlib.Path]:
    """Dotted module name -> file, for every .py file under ``root`` (a package directory)."""
    mods = {}
    for f in sorted(root.rglob("*.py")):
        parts = list(f.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        mods[".".join(parts)] = f
    return mods


def imports_of(name: str, path: pathlib.Path, mods) -> list[dict]:
    """Every import statement of one module: the imported module's dotted name (for the
    package's own modules the module that is loaded, else the name as written), its line,
    whether it is internal, and where it stands: ``top`` (the module's body), ``guarded``
    (module level under try/if/with) or ``function`` (inside a def, lambda or class)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = []

    def add(target, node, place):
        internal = target == root or target.startswith(root + ".")
        if internal:
            # the longest prefix that is a module of the package (`from .x import f` loads x)
            while target not in mods and "." in target:
                target = target.rpartition(".")[0]
        found.append(dict(target=target, line=node.lineno, where=place, internal=internal,
                          text=ast.unparse(node)))

    def visit(node, place):
        for child in ast.iter_child_nodes(node):
            inner = place
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda, ast.ClassDef)):
                inner = "function"
            elif place == "top" and isinstance(child, (ast.Try, ast.If, ast.With)):
                inner = "guarded"
            if isinstance(child, ast.Import):
                for alias in child.names:
                    add(alias.name, child, place)
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    up = package.split(".")
                    base = ".".join(up[: len(up) - child.level + 1])
                    target = f"{base}.{child.module}" if child.module else base
                else:
                    target = child.module
                for alias in child.names:
                    sub = f"{target}.{alias.name}"
                    add(sub if sub in mods else target, child, place)
            visit(child, inner)

    root = name.split(".")[0]
    visit(ast.parse(path.read_text(), filename=str(path)), "top")
    return found


def read_package(root: pathlib.Path):
    mods = package_modules(root)
    return mods, {m: imports_of(m, f, mods) for m, f in mods.items()}


def shown(path: pathlib.Path) -> str:
    """A module's path from the directory that holds the package (biglide_jax/...)."""
    top = next(d for d in path.parents if (d / "__init__.py").exists() and not (d.parent / "__init__.py").exists())
    return path.relative_to(top.parent).as_posix()


def where(mods, module, imp) -> str:
    return f"{shown(mods[module])}:{imp['line']} `{imp['text']}`"


def layer(module: str):
    """The rank of a module's layer, TOP for the package root, None if it has none."""
    parts = module.split(".")
    return TOP if len(parts) == 1 else LAYERS.get(parts[1])


# --- the checks ------------------------------------------------------------------------

def unlayered(mods, imports) -> list[str]:
    return [f"{shown(f)}: no layer; add {m.split('.')[1]!r} to LAYERS in tests/test_layout.py"
            for m, f in mods.items() if layer(m) is None]


def upward_imports(mods, imports) -> list[str]:
    problems = []
    for m, imps in imports.items():
        for imp in imps:
            if not imp["internal"] or layer(m) is None or layer(imp["target"]) is None:
                continue
            if layer(imp["target"]) > layer(m):
                problems.append(f"{where(mods, m, imp)}: {m} (layer {layer(m)}) imports "
                                f"{imp['target']} of a higher layer ({layer(imp['target'])})")
    return problems


def import_cycles(mods, imports) -> list[str]:
    """Cycles of the graph in which a module imports what its import statements load:
    the named module and the packages above it (their ``__init__`` runs first), except
    the importer's own packages, which are already being imported."""
    edges = {m: {} for m in mods}
    for m, imps in imports.items():
        own = {".".join(m.split(".")[:i]) for i in range(1, len(m.split(".")) + 1)}
        for imp in imps:
            if not imp["internal"]:
                continue
            parts = imp["target"].split(".")
            for i in range(1, len(parts) + 1):
                t = ".".join(parts[:i])
                if t in mods and t not in own:
                    edges[m].setdefault(t, imp)
    problems, done = [], set()
    for start in mods:
        # depth-first search with an explicit path: a back edge closes a cycle
        if start in done:
            continue
        path, on_path, stack = [start], {start: 0}, [(start, iter(sorted(edges[start])))]
        while stack:
            node, it = stack[-1]
            nxt = next(it, None)
            if nxt is None:
                stack.pop(); path.pop(); del on_path[node]; done.add(node)
                continue
            if nxt in on_path:
                cyc = path[on_path[nxt]:] + [nxt]
                steps = "; ".join(where(mods, a, edges[a][b]) for a, b in zip(cyc, cyc[1:]))
                problems.append(f"import cycle {' -> '.join(cyc)}: {steps}")
            elif nxt not in done:
                on_path[nxt] = len(path); path.append(nxt)
                stack.append((nxt, iter(sorted(edges[nxt]))))
    return problems


def long_modules(mods, imports) -> list[str]:
    return [f"{shown(f)}: {n} lines (at most {MAX_LINES})"
            for f in mods.values() if (n := len(f.read_text().splitlines())) > MAX_LINES]


def processes_and_compilers(mods, imports) -> list[str]:
    problems = []
    for m, imps in imports.items():
        for imp in imps:
            top = imp["target"].split(".")[0]
            if top in FORBIDDEN_MODULES:
                problems.append(f"{where(mods, m, imp)}: imports {top}, which {FORBIDDEN_MODULES[top]}")
    for m, f in mods.items():
        for node in ast.walk(ast.parse(f.read_text())):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id == "os" and FORBIDDEN_OS_CALLS.match(node.attr)):
                problems.append(f"{shown(f)}:{node.lineno}: os.{node.attr} starts a process")
            elif isinstance(node, ast.Constant) and isinstance(node.value, str) \
                    and COMPILER_COMMAND.match(node.value):
                problems.append(f"{shown(f)}:{node.lineno}: {node.value!r} runs a compiler")
    return problems


def unlisted_imports(mods, imports) -> list[str]:
    """Imports that are not at a module's top level and not in the allow-lists, and
    allow-list entries that match nothing any more (so the lists stay true)."""
    problems, seen = [], set()
    lists = {"function": FUNCTION_IMPORTS, "guarded": GUARDED_IMPORTS}
    for m, imps in imports.items():
        for imp in imps:
            if imp["where"] == "top":
                continue
            key = (m, imp["target"] if imp["internal"] else imp["target"].split(".")[0])
            allowed = lists[imp["where"]]
            if imp["internal"] or key not in allowed:
                kind = "inside a function or class" if imp["where"] == "function" else "under try/if/with"
                problems.append(f"{where(mods, m, imp)}: an import {kind}; move it to the top of the "
                                f"module, or, for an optional heavy dependency, list {key} with the "
                                f"reason in tests/test_layout.py")
            seen.add((imp["where"], key))
    for kind, allowed in lists.items():
        for key in allowed:
            if (kind, key) not in seen:
                problems.append(f"allow-listed import {key} ({kind}) is no longer in {key[0]}: "
                                f"remove it from the list")
    return problems


CHECKS = (unlayered, upward_imports, import_cycles, long_modules, processes_and_compilers,
          unlisted_imports)


@pytest.fixture(scope="module")
def package():
    return read_package(PACKAGE)


@pytest.mark.parametrize("check", CHECKS, ids=[c.__name__ for c in CHECKS])
def test_package_layout(package, check):
    mods, imports = package
    assert len(mods) > 40, "the package's modules were not found"
    problems = check(mods, imports)
    assert not problems, "\n".join(problems)


def test_imports_are_read(package):
    """The reader sees the imports the checks rely on: relative, from a package, and
    guarded ones."""
    mods, imports = package
    targets = {i["target"] for i in imports["biglide_jax.cli"]}
    assert {"biglide_jax.cli._eval", "biglide_jax.cli._tune", "biglide_jax._errors"} <= targets
    targets = {i["target"] for i in imports["biglide_jax"]}
    assert {"biglide_jax.model._params", "biglide_jax.plants", "biglide_jax.sim"} <= targets
    guarded = {(i["target"], i["where"]) for i in imports["biglide_jax.model._params"]}
    assert ("tomli", "guarded") in guarded


def test_checks_catch_violations(tmp_path):
    """Each rule broken once in a small package named like the real one."""
    pkg = tmp_path / "biglide_jax"
    files = {
        "__init__.py": "from .model import _params\n",
        "_errors.py": "class E(Exception):\n    pass\n",
        "model/__init__.py": "",
        "model/_params.py": "from ..cli import _args\nimport os\n\ndef f():\n    os.system('true')\n",
        "cli/__init__.py": "",
        "cli/_args.py": "from .. import model\nfrom ..model import _params\n",
        "sim/__init__.py": "",
        "sim/_solver.py": "import subprocess\n\ndef build():\n    import numpy\n    return ['gcc', '-O2']\n",
        "io/_json.py": "try:\n    import yaml\nexcept ImportError:\n    yaml = None\n",
        "extra.py": "x = 1\n" * (MAX_LINES + 1),
    }
    for rel, text in files.items():
        (pkg / rel).parent.mkdir(parents=True, exist_ok=True)
        (pkg / rel).write_text(text)
    mods, imports = read_package(pkg)
    found = {c.__name__: "\n".join(c(mods, imports)) for c in CHECKS}
    assert "biglide_jax/extra.py: no layer" in found["unlayered"]
    assert ("model/_params.py:1 `from ..cli import _args`: biglide_jax.model._params (layer 1) "
            "imports biglide_jax.cli._args of a higher layer (9)") in found["upward_imports"]
    assert "biglide_jax.cli._args -> biglide_jax.model._params" in found["import_cycles"]
    assert "model/_params.py:1 `from ..cli import _args`" in found["import_cycles"]
    assert f"biglide_jax/extra.py: {MAX_LINES + 1} lines" in found["long_modules"]
    assert "sim/_solver.py:1 `import subprocess`: imports subprocess" in found["processes_and_compilers"]
    assert "os.system starts a process" in found["processes_and_compilers"]
    assert "sim/_solver.py:5: 'gcc' runs a compiler" in found["processes_and_compilers"]
    assert "sim/_solver.py:4 `import numpy`: an import inside a function" in found["unlisted_imports"]
    assert "io/_json.py:2 `import yaml`: an import under try/if/with" in found["unlisted_imports"]
    assert "is no longer in biglide_jax.model._params" in found["unlisted_imports"]


# --- float64 ---------------------------------------------------------------------------

PROBE = ("import sys, jax, jax.numpy as jnp, biglide_jax as bj\n"
         "if sys.argv[1] == 'off': jax.config.update('jax_enable_x64', False)\n"
         "M = bj.mass_matrix(bj.paper_params(), jnp.array([0.0, 0.04]))\n"
         "print(jax.config.jax_enable_x64, M.dtype)\n")


@pytest.mark.parametrize("env, after, expected", [
    (None, "keep", "True float64"),       # the package's default
    ("0", "keep", "False float32"),       # the user's choice before the import is kept
    (None, "off", "False float32"),       # and one made after it, before any array is built
])
def test_float64_default_and_opt_out(env, after, expected):
    environ = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}
    environ["PYTHONPATH"] = os.pathsep.join([str(ROOT)] + [p for p in [environ.get("PYTHONPATH")] if p])
    environ["JAX_PLATFORMS"] = "cpu"
    if env is not None:
        environ["JAX_ENABLE_X64"] = env
    out = subprocess.run([sys.executable, "-c", PROBE, after], env=environ, cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == expected
