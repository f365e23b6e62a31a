"""The package's floors: every import, lazy ones inside functions included, goes to its own floor or lower.

Bottom up: the top-level modules (``keys``, ``config``, ``files``, ``flow_schedule``, ...) and the shipped
``configs``; ``modules`` and ``data``; ``objectives`` and ``collectors``; ``trainers``; online fine-tuning
and ``analysis``; ``experiments``; the CLI and the demo. Read from the source (AST), nothing imported.
"""
import ast
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).parents[1] / "aed_rl"
#: Sub-package (or top-level module) -> floor; a top-level module not named here is on floor 0.
FLOORS = {"configs": 0, "modules": 1, "data": 1, "objectives": 2, "collectors": 2, "trainers": 3,
          "finetuning": 4, "analysis": 4, "experiments": 5, "cli": 6, "demo": 6}


def floor_of(part: str) -> int:
    """The floor of ``aed_rl.<part>`` (``part`` empty: the package root, floor 0)."""
    if part in FLOORS:
        return FLOORS[part]
    if part and (PACKAGE / part).is_dir():
        raise AssertionError(f"aed_rl/{part}/ has no floor: add it to FLOORS in {Path(__file__).name}")
    return 0


def _module_name(path: Path) -> list[str]:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return parts[:-1] if parts[-1] == "__init__" else parts


def imported_parts(path: Path) -> list[tuple[int, str]]:
    """``(line, aed_rl.<part> it imports)`` for every import of ``aed_rl`` in the file at ``path``."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name[:-1]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name.split(".") for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = (package[: len(package) - node.level + 1] if node.level else []) + \
                (node.module.split(".") if node.module else [])
            # `from aed_rl import experiments` imports a sub-package; `from aed_rl.x import y` imports x
            targets = [base + [alias.name] for alias in node.names] if base == ["aed_rl"] else [base]
        else:
            continue
        found += [(node.lineno, t[1] if len(t) > 1 else "") for t in targets if t[0] == "aed_rl"]
    return found


def upward_imports(path: Path) -> list[str]:
    name = _module_name(path)
    own = floor_of(name[1] if len(name) > 1 else "")
    return [f"{path.relative_to(PACKAGE.parent)}:{line} (floor {own}) imports aed_rl.{part} (floor {floor_of(part)})"
            for line, part in imported_parts(path) if part and floor_of(part) > own]


def test_the_scan_resolves_absolute_relative_and_lazy_imports(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", tmp_path / "aed_rl")
    source = tmp_path / "aed_rl" / "objectives" / "x.py"
    source.parent.mkdir(parents=True)
    source.write_text("import aed_rl.keys\nfrom ..modules import y\nfrom aed_rl import trainers, keys\n"
                      "def f():\n    from aed_rl.cli.train import run\n")
    assert imported_parts(source) == [(1, "keys"), (2, "modules"), (3, "trainers"), (3, "keys"), (5, "cli")]
    assert [line.split(" imports ")[1] for line in upward_imports(source)] == \
        ["aed_rl.trainers (floor 3)", "aed_rl.cli (floor 6)"]


@pytest.mark.parametrize("path", sorted(PACKAGE.rglob("*.py")), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_no_import_runs_up_the_floors(path):
    assert upward_imports(path) == []


def layout() -> str:
    """The layout drawn from the imports: each floor's folders (and ``demo``) with the others they import;
    the top-level modules (floor 0) are one entry."""
    def folder(part: str) -> str:
        return part if part in FLOORS or (part and (PACKAGE / part).is_dir()) else "(top level)"

    arrows: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        name = _module_name(path)
        here = folder(name[1] if len(name) > 1 else "")
        arrows.setdefault(here, set()).update(folder(part) for _, part in imported_parts(path) if folder(part) != here)
    floor = {name: floor_of("" if name == "(top level)" else name) for name in arrows}
    return "\n".join(f"{floor[name]}  {name:12s} -> {', '.join(sorted(arrows[name])) or '-'}"
                     for name in sorted(arrows, key=lambda n: (-floor[n], n)))


if __name__ == "__main__":  # python tests/test_floors.py: print the layout (docs/design.md, "Floors")
    print(layout())
