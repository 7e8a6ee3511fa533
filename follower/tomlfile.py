"""Reading a TOML file with errors that name it: one line for a missing, unreadable or malformed file,
including what tomllib itself cannot survive (nesting deeper than the interpreter's recursion limit,
an integer of more digits than int() converts), which then names the line and key where it can."""

from __future__ import annotations

import re
import sys
import tomllib
from pathlib import Path

_HEADER = re.compile(r"^\s*\[\[?\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")
_KEY = re.compile(r"^\s*([A-Za-z0-9_.\"' -]+?)\s*=")
_DEEP = 64  # brackets or braces opened on one line: where "nested too deep" points


def read_toml(path: str | Path, error: type[Exception], missing: str = "no such file") -> dict:
    """Parse `path`; raise `error` with a one-line message naming the file otherwise."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise error(f"{path}: {missing}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise error(f"{path}: cannot read: {exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None
    except RecursionError:
        where = _where(text, lambda line: line.count("[") + line.count("{") > _DEEP)
        raise error(f"{path}: not valid TOML: nested too deep{where}") from None
    except ValueError as exc:  # int(): "Exceeds the limit (4300 digits) for integer string conversion"
        limit = sys.get_int_max_str_digits()
        digits = re.compile(r"\d{%d}" % (limit + 1))
        where = _where(text, lambda line: digits.search(line.replace("_", "")) is not None)
        raise error(f"{path}: not valid TOML: an integer of more than {limit} digits{where}"
                    if where else f"{path}: not valid TOML: {exc}") from None


def _where(text: str, bad) -> str:
    """' at line N (table.key)' for the first line bad(line) holds for, or ''."""
    table = ""
    for number, line in enumerate(text.splitlines(), 1):
        header = _HEADER.match(line)
        if header and not bad(line):
            table = header.group(1).replace(" ", "")
            continue
        if bad(line):
            key = _KEY.match(line)
            name = ".".join(p for p in (table, key.group(1).strip() if key else "") if p)
            return f" at line {number}" + (f" ({name})" if name else "")
    return ""
