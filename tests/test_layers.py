"""The package's layers point only down: no import (function-local ones included) reaches a
unit above its own, and no two units import each other.

The units, bottom to top, are :data:`LAYERS` (``docs/architecture.md`` draws them). A module
belongs to the longest unit name that prefixes it; ``icndm_mpc/__init__.py`` (the lazy public
facade) is above every unit.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "icndm_mpc"

#: Units from the bottom up; an import may only point to the same unit or one listed earlier.
LAYERS = (
    "_core",
    "plants",
    "data",
    "nn",
    "contraction",
    "training",
    "export",
    "control",
    "control.compiled",
    "closedloop",
    "campaigns",
    "cli",
)
RANK = {name: i for i, name in enumerate(LAYERS)}


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def unit_of(module: str) -> str | None:
    """The unit of a dotted ``icndm_mpc.`` module name (``None``: the facade)."""
    rest = module.split(".")[1:]
    for n in range(len(rest), 0, -1):
        name = ".".join(rest[:n])
        if name in RANK:
            return name
    return None


def imports(path: Path) -> list[tuple[int, str]]:
    """``(line, module)`` of every ``icndm_mpc`` import in the file, wherever it stands."""
    return imports_of(path.read_text(), module_name(path), path.name == "__init__.py")


def imports_of(source: str, module: str, is_package: bool) -> list[tuple[int, str]]:
    """``(line, module)`` of every ``icndm_mpc`` import in ``source`` (of ``module``)."""
    tree = ast.parse(source)
    me = module.split(".")
    package = me if is_package else me[:-1]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target == "icndm_mpc":  # from icndm_mpc import x: the module icndm_mpc.x
                out += [(node.lineno, f"icndm_mpc.{a.name}") for a in node.names]
            elif target.startswith("icndm_mpc."):
                out.append((node.lineno, target))
        elif isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names if a.name.startswith("icndm_mpc.")]
    return out


def edges() -> list[tuple[str, int, str, str, str]]:
    """``(file, line, target, unit, target unit)`` of every import between two units."""
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        unit = unit_of(module_name(path))
        if unit is None:
            continue
        for line, target in imports(path):
            other = unit_of(target)
            if other is None:
                raise AssertionError(f"{path}:{line}: imports the package facade ({target}); "
                                     "import the defining module")
            if other != unit:
                out.append((str(path.relative_to(PACKAGE.parent)), line, target, unit, other))
    return out


def test_every_module_has_a_unit():
    missing = [str(p) for p in PACKAGE.rglob("*.py")
               if p != PACKAGE / "__init__.py" and unit_of(module_name(p)) is None]
    assert missing == []


def test_imports_point_down():
    up = [f"{f}:{line}: {unit} imports {target} ({other} is above {unit})"
          for f, line, target, unit, other in edges() if RANK[other] > RANK[unit]]
    assert up == [], "\n".join(up)


def test_no_cycle_between_units():
    pairs = {(unit, other) for _, _, _, unit, other in edges()}
    cycles = sorted({tuple(sorted(p)) for p in pairs if (p[1], p[0]) in pairs})
    assert cycles == []


@pytest.mark.parametrize("source, unit", [
    ("from icndm_mpc.control.rti import RTIController\n", "control"),
    ("def f():\n    from icndm_mpc.campaigns.registry import build_controller\n", "campaigns"),
    ("from ..closedloop import sim\n", "closedloop"),
    ("import icndm_mpc.cli\n", "cli"),
])
def test_the_check_sees_upward_imports(source, unit):
    """Module-level, function-local and relative imports are found and point up from
    ``_core`` (the check can fail)."""
    found = [unit_of(t) for _, t in imports_of(source, "icndm_mpc._core.probe", False)]
    assert found == [unit]
    assert RANK[unit] > RANK["_core"]


if __name__ == "__main__":  # the same check by hand: `python tests/test_layers.py`
    found = edges()
    for unit in LAYERS:
        below = sorted({o for _, _, _, u, o in found if u == unit}, key=RANK.get)
        print(f"{unit:18s} -> {', '.join(below) or '-'}")
    bad = [e for e in found if RANK[e[4]] > RANK[e[3]]]
    for f, line, target, unit, other in bad:
        print(f"UP: {f}:{line}: {unit} imports {target} ({other})")
    raise SystemExit(1 if bad else 0)
