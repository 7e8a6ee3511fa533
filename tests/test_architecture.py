"""The shape of the code: which package may import which (dependencies point inwards, towards core),
that tests import nothing from bench/, and how large a function or class may grow.

Every import statement counts, including the lazy ones inside functions.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "follower"

# Package (or top-level module) of follower/ -> the others of ours it may import (besides itself).
# "follower" is the package's own __init__. Top down: each row names only rows above it (no cycles).
ALLOWED = {
    "follower": set(),  # the package's __init__: its version only
    "core": set(),  # pure: numbers, types and laws, no I/O
    "files": set(),  # atomic writes and sha256
    "tomlfile": set(),
    "progress": set(),
    "shipped": set(),  # the files the wheel carries (policies, configs, unit)
    "dataset": {"core", "files"},  # the dataset schema: sim writes it, learn reads it
    "video": {"core"},
    "links": {"core"},
    "policy": {"core", "files", "tomlfile"},
    "config": {"core", "policy", "shipped", "tomlfile", "links", "video"},  # links and video: their kinds
    "sim": {"core", "dataset", "policy", "video", "links"},  # policy: the oracle; links: the Bebop codec
    "learn": {"core", "dataset", "files", "policy", "video"},
    "daemon": {"follower", "core", "config", "files", "policy"},
    # The composition root: the one place that puts a daemon together (its devices, policies, outlets, console).
    "compose": {"core", "config", "policy", "links", "video", "sim", "daemon"},
    "testing": {"core", "config", "daemon", "policy", "compose"},  # test doubles, for tests and benches
    "experiments": {"core", "config", "dataset", "files", "learn", "policy", "progress", "sim", "daemon", "compose"},
    "commands": {"core", "config", "dataset", "files", "learn", "policy", "progress", "sim", "daemon", "experiments",
                 "links", "video", "shipped", "compose"},
    "cli": {"follower", "commands"},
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
    return parts[1] if len(parts) > 1 else "follower"


def room_of(path: Path) -> str:
    """The row of ALLOWED a file of follower/ belongs to: its package, or the module itself at the top."""
    rel = path.relative_to(PACKAGE)
    return rel.parts[0] if len(rel.parts) > 1 else ("follower" if rel.stem == "__init__" else rel.stem)


def files(room_name: str):
    return sorted((PACKAGE / room_name).rglob("*.py"))


def all_files():
    return sorted(PACKAGE.rglob("*.py"))


def test_every_package_has_a_row():
    rooms = {room_of(p) for p in all_files()}
    assert rooms == set(ALLOWED), f"add a row to ALLOWED for {sorted(rooms - set(ALLOWED))}; " \
                                  f"remove the rows of {sorted(set(ALLOWED) - rooms)}"


@pytest.mark.parametrize("room_name", sorted(ALLOWED))
def test_inner_rooms_import_only_inwards(room_name):
    allowed = ALLOWED[room_name] | {room_name}
    bad = [f"{path.relative_to(PACKAGE.parent)} imports {module}"
           for path in all_files() if room_of(path) == room_name
           for module in sorted(follower_imports(path)) if room(module) not in allowed]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("room_name", NEVER_DAEMON)
def test_nothing_outside_the_daemon_imports_it(room_name):
    bad = [f"{path.relative_to(PACKAGE.parent)} imports {module}"
           for path in files(room_name) for module in sorted(follower_imports(path)) if room(module) == "daemon"]
    assert not bad, "\n".join(bad)


def test_the_table_allows_only_what_is_used():
    """Pinned both ways: an edge no file needs any more is taken out of the table, so it cannot come
    back unnoticed."""
    used = {name: set() for name in ALLOWED}
    for path in all_files():
        if room_of(path) in used:
            used[room_of(path)] |= {room(m) for m in follower_imports(path)} - {room_of(path)}
    unused = {name: sorted(ALLOWED[name] - used[name]) for name in ALLOWED if ALLOWED[name] - used[name]}
    assert not unused, f"remove from ALLOWED: {unused}"


def test_each_row_names_only_rows_above_it():
    order = list(ALLOWED)
    upward = {name: sorted(r for r in ALLOWED[name] if order.index(r) >= order.index(name)) for name in order}
    assert not any(upward.values()), f"reorder ALLOWED, or these import upwards: { {k: v for k, v in upward.items() if v} }"


def test_the_table_has_no_cycles():
    def reaches(start, goal, seen=()):
        return any(n == goal or (n not in seen and reaches(n, goal, (*seen, n))) for n in ALLOWED.get(start, ()))

    cycles = [name for name in ALLOWED if reaches(name, name)]
    assert not cycles, f"rooms that import themselves back through others: {cycles}"


def test_tests_import_nothing_from_bench():
    bad = []
    for path in sorted((ROOT / "tests").rglob("*.py")):
        text = path.read_text()
        tree = ast.parse(text)
        for node in ast.walk(tree):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            bad += [f"{path.relative_to(ROOT)} imports {n}" for n in names if n == "bench" or n.startswith("bench.")]
            loads = (isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", None))
                     in ("spec_from_file_location", "run_path", "SourceFileLoader"))
            if loads and any(isinstance(n, ast.Constant) and isinstance(n.value, str) and n.value.startswith("bench")
                             for n in ast.walk(node)):
                bad.append(f"{path.relative_to(ROOT)} loads a file of bench/ by its path")
    assert not bad, "\n".join(bad)


def test_the_checker_sees_lazy_and_relative_imports():
    source = "import os\ndef f():\n    from follower.daemon import runtime\n    from ..links import open_link\n"
    assert imports_in(source, "follower.core") == {"follower.daemon", "follower.links"}


def test_the_checker_places_top_level_modules_in_their_own_row():
    assert room_of(PACKAGE / "config.py") == "config" and room_of(PACKAGE / "sim" / "vehicles" / "bebop.py") == "sim"
    assert room("follower.files") == "files" and room("follower") == "follower"


MAX_FUNCTION_LINES = 100
MAX_CLASS_METHODS = 40
# Known offenders in files another branch is changing now, each named so that it can be cleared.
KNOWN_LARGE: set[str] = set()


def large_units(path: Path, source: str | None = None) -> list[str]:
    """Every function over MAX_FUNCTION_LINES lines (nested ones too) and class over MAX_CLASS_METHODS
    methods in a file, as "path: function name (n lines)" / "path: class Name (n methods)"."""
    rel = path.relative_to(ROOT).as_posix() if path.is_absolute() else path.as_posix()
    found = []
    for node in ast.walk(ast.parse(source if source is not None else path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            lines = node.end_lineno - node.lineno + 1
            if lines > MAX_FUNCTION_LINES:
                found.append((f"{rel}: function {node.name}", f"{lines} lines"))
        elif isinstance(node, ast.ClassDef):
            methods = sum(isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) for n in node.body)
            if methods > MAX_CLASS_METHODS:
                found.append((f"{rel}: class {node.name}", f"{methods} methods"))
    return found


def test_no_function_over_100_lines_nor_class_over_40_methods():
    found = [unit for path in all_files() for unit in large_units(path)]
    new = [f"{name} ({size})" for name, size in found if name not in KNOWN_LARGE]
    assert not new, "split these:\n" + "\n".join(new)
    cleared = KNOWN_LARGE - {name for name, _ in found}
    assert not cleared, f"no longer large, remove from KNOWN_LARGE: {sorted(cleared)}"


def test_the_size_check_counts_lines_and_methods():
    long_function = "def f():\n" + "    x = 1\n" * MAX_FUNCTION_LINES
    many_methods = "class C:\n" + "".join(f"    def m{i}(self): pass\n" for i in range(MAX_CLASS_METHODS + 1))
    assert large_units(Path("a.py"), long_function) == [("a.py: function f", f"{MAX_FUNCTION_LINES + 1} lines")]
    assert large_units(Path("b.py"), many_methods) == [("b.py: class C", f"{MAX_CLASS_METHODS + 1} methods")]
    assert large_units(Path("c.py"), "def g():\n" + "    x = 1\n" * (MAX_FUNCTION_LINES - 1)) == []


def test_one_composition_root_puts_every_daemon_together():
    """follower/compose.py's build() is the one place that makes a Daemon (`follower run`, the demo, the
    closed loop, the benches, follower.testing): no hand-wired copy to drift. Tests may make their own."""
    calls = []
    for path in [*all_files(), *sorted((ROOT / "bench").rglob("*.py"))]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", None)) == "Daemon":
                calls.append(path.relative_to(ROOT).as_posix())
    assert calls == ["follower/compose.py"], f"build these with follower.compose.build: {sorted(set(calls) - {'follower/compose.py'})}"


def test_bench_files_import_this_checkout_without_touching_sys_path():
    """Run as `python -m bench NAME` from the repository's root, they import this checkout's follower
    (and tests) as it is: no bench file edits sys.path."""
    bad = [p.name for p in sorted((ROOT / "bench").glob("*.py")) if "sys.path.insert" in p.read_text()
           or "sys.path.append" in p.read_text()]
    assert not bad, f"these edit sys.path: {bad}"
