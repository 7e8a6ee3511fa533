"""Strict JSON for everything the project writes or sends (console replies, status, flight log
records, summaries, metrics): never a NaN or Infinity literal, which strict parsers refuse."""

from __future__ import annotations

import dataclasses
import json
import math
from enum import Enum
from pathlib import PurePath
from typing import Any


def plain(obj: Any) -> Any:
    """A JSON-ready copy: non-finite floats become null (strict JSON has no NaN; a NaN policy output
    is still visible as null), numpy arrays and scalars become lists and numbers, dataclasses dicts."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Enum):
        return plain(obj.value)
    if isinstance(obj, (str, int, bool)) or obj is None:
        return obj
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return plain(obj.tolist())
    if isinstance(obj, PurePath):
        return str(obj)
    return obj  # let json.dumps refuse anything else


def dumps(obj: Any) -> bytes:
    # default=repr: an object nobody taught us to encode is logged as its repr rather than failing
    # the tick (or the console reply) that carried it.
    return json.dumps(plain(obj), allow_nan=False, separators=(",", ":"), default=repr).encode()


def to_json(obj: Any, indent: int | None = None) -> str:
    """Strict JSON text for files and stdout: NaN and infinities become null."""
    return json.dumps(plain(obj), allow_nan=False, indent=indent)
