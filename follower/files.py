"""File utilities every layer shares: a file's sha256, and writing a file so that a reader never sees
half of it (written beside itself as `<name>.partial`, then renamed into place with os.replace).

Imports nothing of ours, so any package may use it.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


def sha256_file(path: str | Path, chunk: int = 1 << 22) -> str:
    """The hex sha256 of a file's bytes, read in chunks (a dataset may not fit in memory)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def partial_path(path: str | Path) -> Path:
    """Where `path` is written before it is renamed into place."""
    path = Path(path)
    return path.with_name(path.name + ".partial")


@contextmanager
def replacing(path: str | Path) -> Iterator[Path]:
    """Yield `<path>.partial` to write; renamed onto `path` when the block ends, removed if it raises
    (an interrupted writer leaves the old file or none, never half a new one)."""
    path = Path(path)
    partial = partial_path(path)
    try:
        yield partial
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    os.replace(partial, path)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write `text` to `path` through `<path>.partial`; returns the path."""
    with replacing(path) as partial:
        partial.write_text(text)
    return Path(path)
