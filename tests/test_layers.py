"""The package's layers: every module imports only from layers below its own (or from its own package).

A layer is a top-level name under coperc/ (a package or a module). The order says what may know
of what: models and sim know nothing of fusion, comm, runtime or cli; the ego's strategies
(fusion) build on models; evaluation on data, fusion and comm; the run on everything below it.
"""

import ast
from pathlib import Path

import coperc

LAYERS: list[set[str]] = [
    {"errors", "files", "progress", "allocator", "geometry", "validate"},
    {"warp"},
    {"config", "comm", "models"},
    {"sim"},
    {"data", "fusion", "bench"},
    {"eval"},
    {"train"},
    {"runtime"},
    {"cli"},
]
RANK = {name: rank for rank, names in enumerate(LAYERS) for name in names}
ROOT = Path(coperc.__file__).parent


def _layer_of(module: str) -> str:
    """'coperc.models.tvb' -> 'models'."""
    return module.split(".")[1]


def _coperc_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            modules = [node.module] if node.module != "coperc" else [f"coperc.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            modules = [a.name for a in node.names]
        else:
            continue
        names.update(_layer_of(m) for m in modules if m.startswith("coperc."))
    return names


def test_every_layer_is_known():
    layers = {p.stem if p.is_file() else p.name for p in ROOT.iterdir()
              if (p.suffix == ".py" and p.stem != "__init__") or (p / "__init__.py").is_file()}
    assert layers - {"weights"} <= set(RANK), f"give these a layer: {sorted(layers - set(RANK))}"


def test_no_module_imports_a_layer_above_or_beside_its_own():
    upward = []
    for path in sorted(ROOT.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        if parts == ("__init__",):
            continue
        own = parts[0]
        for layer in sorted(_coperc_imports(path) - {own}):
            if RANK[layer] >= RANK[own]:
                upward.append(f"{path.relative_to(ROOT.parent)} ({own}) imports coperc.{layer}")
    assert not upward, "imports that run up or across the layers:\n" + "\n".join(upward)


def test_the_check_sees_an_upward_import(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("from coperc.runtime.run import run\nimport coperc.cli\n")
    assert _coperc_imports(bad) == {"runtime", "cli"}
