"""The direction of imports (DESIGN.md, rooms): dependencies point inwards.

Every import statement counts, including the lazy ones inside functions.
"""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "follower"

# room -> the rooms of ours it may import (besides itself)
ALLOWED = {
    "core": set(),
    "links": {"core"},
    "video": {"core"},
}
NEVER_DAEMON = ("sim", "learn", "policy", "core", "links", "video")


def follower_imports(path: Path) -> set[str]:
    """The follower.* modules a file imports, relative imports resolved."""
    return imports_in(path.read_text(), ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts[:-1]))


def imports_in(source: str, package: str) -> set[str]:
    tree = ast.parse(source)
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                found.add(".".join(base + ([node.module] if node.module else [])))
            elif node.module:
                found.add(node.module)
    return {name for name in found if name == "follower" or name.startswith("follower.")}


def room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def files(room_name: str):
    return sorted((PACKAGE / room_name).rglob("*.py"))


@pytest.mark.parametrize("room_name", sorted(ALLOWED))
def test_inner_rooms_import_only_inwards(room_name):
    allowed = ALLOWED[room_name] | {room_name}
    bad = [f"{path.relative_to(PACKAGE.parent)} imports {module}"
           for path in files(room_name) for module in sorted(follower_imports(path)) if room(module) not in allowed]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("room_name", NEVER_DAEMON)
def test_nothing_outside_the_daemon_imports_it(room_name):
    bad = [f"{path.relative_to(PACKAGE.parent)} imports {module}"
           for path in files(room_name) for module in sorted(follower_imports(path)) if room(module) == "daemon"]
    assert not bad, "\n".join(bad)


def test_the_checker_sees_lazy_and_relative_imports():
    source = "import os\ndef f():\n    from follower.daemon import runtime\n    from ..links import open_link\n"
    assert imports_in(source, "follower.core") == {"follower.daemon", "follower.links"}
