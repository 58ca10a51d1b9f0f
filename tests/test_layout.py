"""The package's imports run one way (read from the source, any function's imports
included; those under ``if TYPE_CHECKING:`` are annotations only and left out):
geometry is the ground floor, ``models`` knows no sampler or simulator,
``inference`` takes log-densities, not worlds, the fused map's summary, stop rule
and scores know no driver, and only the CLI and plotting draw or parse."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "tactile_bb"

# Layers (``tactile_bb.<layer>``) that a layer's modules must not import.
ABOVE = {
    "geometry": {"models", "inference", "sim", "sensing", "mapping", "exploration", "cli", "plotting"},
    "models": {"inference", "sim", "sensing", "mapping", "exploration", "cli", "plotting"},
    "inference": {"sim", "sensing", "mapping", "exploration", "cli", "plotting"},
    "sim": {"inference", "mapping", "exploration", "cli", "plotting"},
    "sensing": {"inference", "mapping", "exploration", "cli", "plotting"},
    "mapping": {"exploration", "cli", "plotting"},
}
# Modules that a module must not import: the parts below a driver know no driver.
NOT_BELOW = {
    "tactile_bb.mapping.scoring": {"tactile_bb.mapping.fused", "tactile_bb.mapping.per_pose",
                                   "tactile_bb.mapping.summary", "tactile_bb.mapping.stopping"},
    "tactile_bb.mapping.summary": {"tactile_bb.mapping.fused", "tactile_bb.mapping.stopping"},
    "tactile_bb.mapping.stopping": {"tactile_bb.mapping.fused"},
    "tactile_bb.inference.fused_state": {"tactile_bb.inference.fused", "tactile_bb.inference.fused_moves"},
    "tactile_bb.inference.fused_moves": {"tactile_bb.inference.fused"},
    "tactile_bb.models.arena_data": {"tactile_bb.models.arena"},
}
DRAWING_OR_PARSING = {"matplotlib", "argparse"}


def _modules():
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        yield ".".join(parts[:-1] if parts[-1] == "__init__" else parts), path


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(module: str, path: Path) -> set[str]:
    """Every module ``path`` imports at run time (absolute names; for ``from a import
    b`` both ``a`` and ``a.b``, which may be a module)."""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    found = set()

    def visit(node):
        if isinstance(node, ast.If) and _is_type_checking(node.test):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = package[:len(package) - node.level + 1] if node.level else []
            name = ".".join(base + ([node.module] if node.module else []))
            found.add(name)
            found.update(f"{name}.{alias.name}" for alias in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(), str(path)))
    return found


def _layer(name: str) -> str | None:
    parts = name.split(".")
    return parts[1] if parts[0] == "tactile_bb" and len(parts) > 1 else None


MODULES = dict(_modules())


def test_every_layer_and_part_is_found():
    layers = {_layer(m) for m in MODULES}
    assert set(ABOVE) <= layers, set(ABOVE) - layers
    assert set(NOT_BELOW) <= set(MODULES), set(NOT_BELOW) - set(MODULES)
    # Edges that exist, read back from the source: the reader sees the package's imports.
    assert {"tactile_bb.mapping.summary", "tactile_bb.mapping.stopping", "jax"} <= _imports(
        "tactile_bb.mapping.fused", MODULES["tactile_bb.mapping.fused"])
    assert "tactile_bb.models.arena_data" in _imports("tactile_bb.models.arena", MODULES["tactile_bb.models.arena"])


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_run_one_way(module):
    imports = _imports(module, MODULES[module])
    upward = sorted(name for name in imports if _layer(name) in ABOVE.get(_layer(module), ()))
    assert not upward, f"{module} imports {upward}"
    inward = sorted(imports & NOT_BELOW.get(module, set()))
    assert not inward, f"{module} imports {inward}"
    if _layer(module) not in ("cli", "plotting"):
        drawing = sorted(name for name in imports if name.split(".")[0] in DRAWING_OR_PARSING)
        assert not drawing, f"{module} draws or parses: {drawing}"


def test_the_reader_sees_function_imports_and_skips_annotations(tmp_path):
    source = tmp_path / "tactile_bb" / "inference" / "probe.py"
    source.parent.mkdir(parents=True)
    source.write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from tactile_bb.sim import arena\n"
                      "def f():\n    from ..mapping import fused\n    import matplotlib.pyplot\n")
    imports = _imports("tactile_bb.inference.probe", source)
    assert {"tactile_bb.mapping", "tactile_bb.mapping.fused", "matplotlib.pyplot"} <= imports
    assert not any(name.startswith("tactile_bb.sim") for name in imports)
