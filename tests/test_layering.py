"""The library's layering (docs/architecture.md, "Layering"): every module of ``RobotSlicer.Logic`` imports only from
its own layer or below, the packages' import graph has no cycle, and only the app layer imports it or Slicer.

Imports are read from the source (``ast``), lazy imports inside functions included; imports under
``if TYPE_CHECKING:`` are type hints only and are not counted.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

LOGIC = Path(__file__).resolve().parents[1] / "RobotSlicer" / "Logic"

#: Layers, bottom to top, by the first component of the module name below ``RobotSlicer.Logic``.
LAYERS = {
    "errors": 0, "progress": 0,
    "arrays": 1, "backends": 1, "cloud": 1, "optim": 1,
    "kernels": 2, "ot": 2,
    "transforms": 3,
    "io": 4,
    "particles": 5, "synthetic": 5, "outputs": 5,
    "drobot": 6, "registration": 6,
    "app": 7,
}
#: Modules no library module may import, whatever its layer (the Slicer application and its bridge).
FORBIDDEN = ("slicer", "qt", "ctk", "vtkSlicer", "RobotSlicer.SlicerBridge", "RobotSlicer.RobotSlicer")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(LOGIC).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path) -> tuple[set[str], set[str]]:
    """The library modules (names below ``RobotSlicer.Logic``) and the other top-level modules ``path`` imports."""
    tree = ast.parse(path.read_text())
    name = _module_name(path)
    package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
    hints = {id(sub) for node in ast.walk(tree) if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(
        node.test) for sub in ast.walk(node)}
    library, other = set(), set()
    for node in ast.walk(tree):
        if id(node) in hints:
            continue
        if isinstance(node, ast.ImportFrom) and node.level:
            base = [p for p in package[: len(package) - (node.level - 1)] if p]
            if node.module:
                library.add(".".join([*base, node.module]))
            else:
                library.update(".".join([*base, a.name]) for a in node.names)
        elif isinstance(node, ast.ImportFrom | ast.Import):
            names = [node.module] if isinstance(node, ast.ImportFrom) else [a.name for a in node.names]
            for full in filter(None, names):
                if full.startswith("RobotSlicer.Logic."):
                    library.add(full.removeprefix("RobotSlicer.Logic."))
                else:
                    other.add(full)
    return {m for m in library if m}, other


MODULES = {(_module_name(p) or "(package)"): p for p in sorted(LOGIC.rglob("*.py"))}


def _layer(module: str) -> int:
    top = module.split(".")[0]
    assert top in LAYERS, f"{module}: not in LAYERS; give its package a layer here and in docs/architecture.md"
    return LAYERS[top]


@pytest.mark.parametrize("module", [m for m in MODULES if m != "(package)"])
def test_a_module_imports_only_its_own_layer_or_below(module):
    library, other = _imports(MODULES[module])
    above = sorted(d for d in library if _layer(d) > _layer(module))
    assert not above, f"{module} (layer {_layer(module)}) imports {above} from a higher layer"
    slicer = sorted(o for o in other if o.split(".")[0] in FORBIDDEN or o.startswith(FORBIDDEN))
    assert not slicer, f"{module} imports {slicer}: the library must import without Slicer"


def test_the_packages_import_graph_has_no_cycle():
    edges: dict[str, set[str]] = {}
    for module, path in MODULES.items():
        if module == "(package)":
            continue
        top = module.split(".")[0]
        edges.setdefault(top, set()).update(d.split(".")[0] for d in _imports(path)[0] if d.split(".")[0] != top)
    done: set[str] = set()

    def visit(node: str, trail: tuple[str, ...]) -> None:
        assert node not in trail, f"import cycle between packages: {' -> '.join((*trail, node))}"
        if node in done:
            return
        for nxt in sorted(edges.get(node, ())):
            visit(nxt, (*trail, node))
        done.add(node)

    for top in sorted(edges):
        visit(top, ())


def test_the_checker_sees_lazy_imports_and_skips_type_hints(tmp_path):
    """The reader itself: an import inside a function counts, one under ``TYPE_CHECKING`` does not."""
    source = LOGIC / "drobot" / "inference.py"
    library, _ = _imports(source)
    assert "registration.pipeline" not in library  # only under TYPE_CHECKING there
    library, _ = _imports(LOGIC / "app" / "cli.py")
    assert "drobot.training" in library  # imported inside a function
