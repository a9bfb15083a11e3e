"""The shape of the imports: the drive server's wire path loads no torch, the packages import no
circle (every import counted: in functions and TYPE_CHECKING blocks too), and the lazy model
registry's table of modules agrees with what the modules register."""
from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from models.core import registry

WIRE_PATH = ("drive_server.protocol", "drive_server.stats", "drive_server.controller", "drive_server.snapshot",
             "models.core.vehicle", "models.evaluation.autonomy")


@pytest.mark.parametrize("module", WIRE_PATH)
def test_wire_path_imports_no_torch_and_no_cv2(module):
    # A fresh interpreter: this test process has torch loaded already.
    code = (f"import sys, {module}; heavy = [m for m in ('torch', 'cv2', 'onnxruntime') if m in sys.modules]; "
            "print(','.join(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"importing {module} loaded {out.stdout.strip()}"


def test_every_registered_name_is_in_the_module_table():
    registered_by: dict[str, str] = {}
    for module, names in registry.ARCH_MODULES.items():
        before = set(registry._REGISTRY)
        importlib.import_module(module)
        added = set(registry._REGISTRY) - before
        for name in names:
            assert name in registry._REGISTRY, f"{module} does not register {name}"
            registered_by[name] = module
        # a name registered by this module but missing from its row would never be found lazily
        assert added <= set(names), f"{module} registers {sorted(added - set(names))} not listed in ARCH_MODULES"
    assert set(registered_by) == set(registry.list_models())


def test_a_model_is_found_without_importing_the_package_first():
    code = ("import sys; from models import create_model; m = create_model('laksnet'); "
            "print('models.core.backbones' in sys.modules, sum(p.numel() for p in m.parameters()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["False", "274017"]    # only LaksNet's module was imported


def test_an_unknown_model_name_lists_the_known_ones():
    with pytest.raises(KeyError, match="laksnet"):
        registry.create_model("no_such_net")


# ---------------------------------------------------------------------- no import circles
PACKAGES = ("drive_server", "models")


def _module_files(root: Path) -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            parts = f.relative_to(root).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            mods[name] = f
    return mods


def _imports(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """Every project module `name` imports anywhere: at the top, inside functions, under
    `if TYPE_CHECKING:` (ast.walk sees them all)."""
    is_package = path.name == "__init__.py"
    found = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                package = name.split(".") if is_package else name.split(".")[:-1]
                package = package[:len(package) - node.level + 1]
                base = ".".join(package + ([base] if base else []))
            targets = [base] + [f"{base}.{a.name}" for a in node.names]
        else:
            continue
        for t in targets:
            # `import a.b.c` also imports a and a.b: their __init__ runs first
            while t:
                if t in known and t != name:
                    found.add(t)
                    break
                t = t.rpartition(".")[0]
    return found


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    cycles, color, stack = [], {}, []

    def visit(u: str) -> None:
        color[u] = 1
        stack.append(u)
        for v in sorted(graph[u]):
            if color.get(v) == 1:
                cycles.append(stack[stack.index(v):] + [v])
            elif not color.get(v):
                visit(v)
        stack.pop()
        color[u] = 2

    for m in sorted(graph):
        if not color.get(m):
            visit(m)
    return cycles


def _graph() -> dict[str, set[str]]:
    mods = _module_files(Path(__file__).resolve().parents[1])
    return {m: _imports(m, f, mods) for m, f in mods.items()}


def test_the_packages_import_no_circle():
    cycles = _cycles(_graph())
    assert not cycles, "import circles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_the_circle_finder_sees_imports_in_functions_and_type_checking_blocks(tmp_path):
    pkg = tmp_path / "drive_server"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from drive_server.b import B\n")
    (pkg / "b.py").write_text("def f():\n    from .a import TYPE_CHECKING\n    return TYPE_CHECKING\n")
    mods = _module_files(tmp_path)
    graph = {m: _imports(m, f, mods) for m, f in mods.items()}
    assert graph["drive_server.a"] == {"drive_server.b"} and graph["drive_server.b"] == {"drive_server.a"}
    assert _cycles(graph) == [["drive_server.a", "drive_server.b", "drive_server.a"]]


def test_the_dashboard_reads_the_server_only_through_its_snapshot():
    graph = _graph()
    assert "drive_server.server" not in graph["drive_server.dashboard"]
    assert "drive_server.server" not in graph["drive_server.snapshot"]
