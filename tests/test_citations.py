"""No tracked file cites a file the repository does not contain: a citation of a notebook or a
document kept elsewhere leads a reader nowhere. Checked in every tracked text file:

- markdown links to a relative target (`[text](docs/x.md#anchor)`), resolved from the linking file;
- paths under the repository's own folders (follower/, tests/, bench/, docs/, configs/, systemd/,
  scripts/, policies/), backticked or not, resolved from the root; and under shared/ or notes/,
  which the repository does not have;
- capitalised document names (README.md, BENCHMARKS.md), which must name a tracked file.

Not checked: outputs a command makes (runs/, data/, /tmp/...), globs and placeholders (policies/a?,
runs/NAME), and module names (follower.policy.onnx).
"""

from __future__ import annotations

import os
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TEXT = {".py", ".md", ".toml", ".txt", ".service", ".sdp", ".sh", ".cfg", ".ini", ".yaml", ".yml", ""}
OURS = ("follower", "tests", "bench", "docs", "configs", "systemd", "scripts", "policies")
ELSEWHERE = ("shared", "notes")  # folders some notes live in outside the repository
LINK = re.compile(r"\]\(([^)\s#]+)(?:#[^)\s]*)?\)")
PATH = re.compile(r"(?<![\w/.\-~$])((?:%s)/[\w./\-]*\w)" % "|".join(OURS + ELSEWHERE))
MARKDOWN_NAME = re.compile(r"(?<![\w/.\-])([A-Z][\w\-]*\.md)\b")  # documents: README.md (a run's soak.md is an output)
PLACEHOLDER = re.compile(r"[*?\[\]{}<>]|\.\.\.|(^|/)[A-Z][A-Z0-9_]+(/|$|\.)")


def tracked() -> list[str]:
    done = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip("not a git checkout")
    return [f for f in done.stdout.split("\0") if f]


FILES = tracked() if (ROOT / ".git").exists() else []
EXISTING = set(FILES) | {str(parent) for f in FILES for parent in Path(f).parents}
BASENAMES = {Path(f).name for f in FILES}


def exists(path: str) -> bool:
    return os.path.normpath(path) in EXISTING


def missing_citations(name: str, text: str) -> list[str]:
    """'file:line: cited' for every citation in `text` (the file `name`) of something not in the repository."""
    found = []
    for number, line in enumerate(text.splitlines(), 1):
        cited = set()
        if name.endswith(".md"):
            for target in LINK.findall(line):
                if "://" not in target and not target.startswith(("mailto:", "/")):
                    cited.add(os.path.normpath(os.path.join(os.path.dirname(name), target)))
        cited |= {m.group(1) for m in PATH.finditer(line)
                  if not PLACEHOLDER.search(m.group(1)) and line[m.end():m.end() + 1] not in tuple("*?[{<")}
        bad = sorted(p for p in cited if not exists(p) and not p.startswith(".."))
        bad += sorted(p for p in cited if p.startswith(".."))  # out of the repository
        bad += sorted(m for m in MARKDOWN_NAME.findall(line) if m not in BASENAMES)
        found += [f"{name}:{number}: {b}" for b in bad]
    return found


def test_no_tracked_file_cites_a_file_the_repository_lacks():
    assert FILES, "no tracked files found"
    bad = []
    for name in FILES:
        path = ROOT / name
        if path.suffix not in TEXT or not path.is_file() or path.is_symlink() or path == Path(__file__).resolve():
            continue  # (this file cites missing ones on purpose, to test the checker)
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        bad += missing_citations(name, text)
    assert not bad, "state the fact instead of citing what the repository does not hold:\n" + "\n".join(bad)


def test_the_checker_finds_what_it_should_and_only_that():
    missing = "DESIGN" + ".md"  # spelt apart, so that this file does not cite it
    text = "\n".join([
        f"see {missing} and [the notes](../shared/MEASURED.md)",  # 1: a document elsewhere, a link out
        "bench/no_such_bench.py measures it; follower/core/fence.py and `docs/learning.md` exist",  # 2
        "[vehicles](docs/vehicles.md#simulated-cameras) and [away](https://example.com/docs/x.md)",  # 3: fine
        "runs/soak/soak.md, policies/NAME/policy.toml, policies/a?-int8, /tmp/follower/notes/x",  # 4: outputs, globs
        "notes/2026-12-24.txt",  # 5: a folder the repository lacks
    ])
    assert missing_citations("README.md", text) == [
        "README.md:1: ../shared/MEASURED.md", f"README.md:1: {missing}",
        "README.md:2: bench/no_such_bench.py", "README.md:5: notes/2026-12-24.txt"]
    assert missing_citations("docs/x.md", "[up](../README.md) [here](learning.md)") == []
