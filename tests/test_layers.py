"""The layers of the code base (docs/architecture.md): each module imports only its own layer
and those below, never another module's private names, and no two modules import each other
round a cycle. Read from the source (every ``import``, also those inside functions), so a lazy
import does not hide a dependency."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# lowest first; a module's layer is that of the longest prefix of its name listed here
LAYERS: tuple[tuple[str, ...], ...] = (
    ("rthm.blocks",),
    ("rthm.config", "rthm.cases", "rthm.subcommands"),
    ("rthm.rig",),
    ("rthm.runtime",),
    ("rthm.transport",),
    ("rthm.logs",),
    ("rthm.results",),
    ("rthm.launcher",),
    ("rthm.services",),
    ("rthm.tools",),
    ("rthm.cli",),
)


def _rank(module: str) -> int | None:
    best: tuple[int, int] | None = None
    for rank, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if module == prefix or module.startswith(prefix + "."):
                if best is None or len(prefix) > best[1]:
                    best = (rank, len(prefix))
    return None if best is None else best[0]


def _modules() -> dict[str, Path]:
    found = {}
    for path in sorted((ROOT / "shared").rglob("*.py")):
        parts = path.relative_to(ROOT / "shared").with_suffix("").parts
        found[".".join(("rthm", *parts)).removesuffix(".__init__")] = path
    for path in sorted((ROOT / "services").glob("*.py")):
        found[f"rthm.services.{path.stem}".removesuffix(".__init__")] = path
    return found


MODULES = _modules()


def _absolute(node: ast.ImportFrom, module: str, is_package: bool) -> str | None:
    """The module a ``from`` import names, relative ones resolved against ``module``."""
    if node.level == 0:
        return node.module
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join([*base, *([node.module] if node.module else [])])


def _imports(path: Path, module: str = "rthm.x") -> list[tuple[int, str, str | None]]:
    """(line, module imported, name taken from it or None) for every rthm import, relative
    ones resolved; ``importlib.import_module("rthm…")`` of a literal name counts too."""
    out: list[tuple[int, str, str | None]] = []
    is_package = path.name == "__init__.py"
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) \
                and node.func.attr == "import_module" and node.args \
                and isinstance(node.args[0], ast.Constant) \
                and str(node.args[0].value).startswith("rthm."):
            out.append((node.lineno, str(node.args[0].value), None))
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name, None) for a in node.names if a.name.startswith("rthm")]
        elif isinstance(node, ast.ImportFrom) \
                and (target := _absolute(node, module, is_package)) \
                and target.split(".")[0] == "rthm":
            node.module = target
            for a in node.names:
                sub = f"{node.module}.{a.name}"
                # ``from rthm.transport import messages`` imports the module rthm.transport.messages
                out.append((node.lineno, sub, None) if sub in MODULES
                           else (node.lineno, node.module, a.name))
    return out


def _private(name: str | None) -> bool:
    return name is not None and name.startswith("_") and not name.startswith("__")


def test_every_module_has_a_layer() -> None:
    assert [m for m in MODULES if m != "rthm" and _rank(m) is None] == []


@pytest.mark.parametrize("module", sorted(m for m in MODULES if m != "rthm"))
def test_no_import_of_a_higher_layer_or_a_private_name(module: str) -> None:
    own = _rank(module)
    assert own is not None
    wrong = []
    for line, target, name in _imports(MODULES[module], module):
        rank = _rank(target)
        if target != "rthm" and rank is not None and rank > own:
            wrong.append(f"line {line}: {target} (layer {rank} above {own})")
        if _private(name) and target != module:
            wrong.append(f"line {line}: private {target}.{name}")
    assert wrong == []


def test_no_import_cycle() -> None:
    graph = {m: {t for _, t, _ in _imports(p, m) if t in MODULES and t != m}
             for m, p in MODULES.items()}
    cycles: list[list[str]] = []
    state: dict[str, int] = {}  # 1 on the stack, 2 done

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append([*stack[stack.index(nxt):], nxt])
            elif nxt not in state:
                visit(nxt, [*stack, nxt])
        state[node] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert cycles == []


def test_the_checker_sees_a_violation(tmp_path: Path) -> None:
    """The rules can fail: a lazy import of the launcher from a block, of a private name."""
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from rthm.launcher.launch import Launcher\n"
                   "    from rthm.runtime.mil import _motor_backend\n"
                   "    from ..tools import sweep\n"
                   "    import importlib; importlib.import_module('rthm.cli')\n")
    found = _imports(bad, "rthm.blocks.kpis")
    assert (2, "rthm.launcher.launch", "Launcher") in found
    assert (4, "rthm.tools.sweep", None) in found  # relative, resolved
    assert (5, "rthm.cli", None) in found
    assert _rank("rthm.launcher.launch") > _rank("rthm.blocks.kpis")  # type: ignore[operator]
    assert any(_private(name) for _, _, name in found)
