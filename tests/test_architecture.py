"""The package's structure, read from its own source: layers without import cycles (function-local
imports count), no core module importing the CLI, no private name taken across modules, few
function-local imports, small modules, and fast start-up (``docs/architecture.md``)."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "bayescal"
MAX_LINES = 700
MAX_LOCAL_IMPORTS = 15  # function-local imports of the package's own modules outside bayescal.cli
DEPENDENCIES = {"numpy", "jax", "optimistix", "lineax", "equinox", "emcee", "arviz", "xarray", "h5netcdf", "h5py",
                "serial", "pygeomag", "tqdm", "matplotlib", "scipy", "coverage", "pytest", "dask", "pyarrow"}


def _modules() -> dict[str, Path]:
    out = {}
    for p in sorted(PKG.rglob("*.py")):
        parts = list(p.relative_to(PKG.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


MODULES = _modules()


def _targets(module: str, path: Path, node) -> set[str]:
    """The package modules one import statement reaches (longest known prefix of each name)."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
        if node.level:
            base = base[: len(base) - (node.level - 1)]
            prefix = ".".join(base + ([node.module] if node.module else []))
        else:
            prefix = node.module or ""
        names = [prefix] + [f"{prefix}.{a.name}" for a in node.names]
    out = set()
    for n in names:
        while n and n not in MODULES:
            n = n.rpartition(".")[0]
        if n and n != "bayescal":
            out.add(n)
    return out


def _analyse():
    edges, local, private = {}, [], []
    for m, p in MODULES.items():
        tree = ast.parse(p.read_text(encoding="utf-8"))
        in_function = {id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
                       for n in ast.walk(f) if isinstance(n, (ast.Import, ast.ImportFrom))}
        for n in ast.walk(tree):
            if not isinstance(n, (ast.Import, ast.ImportFrom)):
                continue
            targets = _targets(m, p, n) - {m}
            edges.setdefault(m, set()).update(targets)
            if targets and id(n) in in_function:
                local.append((m, n.lineno))
            if isinstance(n, ast.ImportFrom) and targets:
                private += [(m, a.name) for a in n.names if a.name.startswith("_") and not a.name.startswith("__")]
    return edges, local, private


EDGES, LOCAL, PRIVATE = _analyse()


def _is_cli(m: str) -> bool:
    return m == "bayescal.cli" or m.startswith("bayescal.cli.")


def _cycles(edges) -> list[list[str]]:
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_the_walk_sees_every_module_and_catches_a_planted_cycle():
    assert {"bayescal.model", "bayescal.fitting.sensor", "bayescal.cli.main"} <= set(MODULES)
    planted = {k: set(v) for k, v in EDGES.items()}
    planted.setdefault("bayescal.model", set()).add("bayescal.fitting.sensor")  # sensor imports model
    assert _cycles(planted), "a cycle through model would not be caught"


def test_no_import_cycle():
    assert _cycles(EDGES) == []


def test_no_core_module_imports_the_cli():
    assert sorted((m, t) for m, ts in EDGES.items() for t in ts if _is_cli(t) and not _is_cli(m)) == []


def test_no_private_name_crosses_modules():
    assert PRIVATE == []


def test_few_function_local_imports_each_with_a_reason():
    local = [(m, line) for m, line in LOCAL if not _is_cli(m)]
    assert len(local) <= MAX_LOCAL_IMPORTS, local
    for m, line in local:
        text = MODULES[m].read_text(encoding="utf-8").splitlines()[line - 1]
        assert "#" in text, f"{m}:{line}: a function-local import says why it is local"


def test_modules_are_small_documented_and_not_named_after_a_library():
    for m, p in MODULES.items():
        src = p.read_text(encoding="utf-8")
        assert src.count("\n") <= MAX_LINES, f"{m}: {src.count(chr(10))} lines"
        assert ast.get_docstring(ast.parse(src)), f"{m} has no docstring saying what it owns"
        leaf = m.rpartition(".")[2]
        assert leaf not in sys.stdlib_module_names and leaf not in DEPENDENCIES, f"{m} shadows {leaf}"


def test_subpackage_inits_import_nothing():
    for m, p in MODULES.items():
        if p.name == "__init__.py" and m != "bayescal":
            tree = ast.parse(p.read_text(encoding="utf-8"))
            assert not [n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))], m


@pytest.mark.parametrize("code", [
    "import bayescal",
    "from bayescal.cli.main import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass",
    "from bayescal.cli.main import main\ntry:\n    main(['fit', '--help'])\nexcept SystemExit:\n    pass",
])
def test_start_up_does_not_load_jax(code):
    probe = code + "\nimport sys\nprint(sorted(m for m in ('jax', 'emcee', 'arviz', 'matplotlib', 'scipy') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"
