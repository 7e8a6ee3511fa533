"""The config loader's fuzzer (generation and oracle); bench/fuzz_config.py runs it long, tests/test_fuzz.py
briefly. See bench/fuzz_config.py for what it generates and what counts as a failure."""

from __future__ import annotations

import copy
import math
import random
import sys
import time
import tomllib
from pathlib import Path

from pydantic import BaseModel

from follower.config import Config, ConfigError, _TAG_MODELS, config_ranges, field_range, parse_config
from follower.tomlfile import read_toml

ROOT = Path(__file__).resolve().parents[1]

BASES = [{}] + [read_toml(p, ConfigError) for p in sorted((ROOT / "configs").glob("*.toml"))]
FIELDS = config_ranges()
# A section of a kind the field belongs to, so that the field is read by the model that owns it.
_KIND_BASE = {"rtsp": {"kind": "rtsp", "url": "rtsp://127.0.0.1:8554/x"}, "sdp": {"kind": "sdp", "url": "configs/bebop.sdp"},
              "mavlink": {"kind": "mavlink"}, "bebop": {"kind": "bebop"}}


def values(rng: random.Random, r) -> tuple[object, bool]:
    """(value, valid): a value for a field of Range r, and whether the range admits it."""
    if r.kind == "bool":
        v = rng.choice([True, False, 0, 1, "true", "yes", None, 1.0, [], {}])
        return v, isinstance(v, bool)
    lo = r.low if r.low is not None else -1e6
    hi = r.high if r.high is not None else 1e6
    span = hi - lo
    choices = [
        lambda: rng.uniform(lo, hi),
        lambda: lo, lambda: hi,
        lambda: lo - span * rng.choice([1e-9, 1e-3, 0.5, 10]), lambda: hi + span * rng.choice([1e-9, 1e-3, 0.5, 10]),
        lambda: math.nan, lambda: math.inf, lambda: -math.inf,
        lambda: rng.choice([1e308, -1e308, 1e-300, -1e-300, 5e-324, 0.0, -0.0]),
        lambda: rng.choice([10**30, -(10**30), 2**63, 0, 1, -1, 65535, 65536]),
        lambda: str(rng.uniform(lo, hi)), lambda: rng.choice(["30", "inf", "nan", "", "1e3"]),
        lambda: rng.choice([True, False]),
        lambda: None, lambda: [rng.uniform(lo, hi)], lambda: {"value": 1},
        lambda: int(rng.uniform(lo, hi)), lambda: float(int(rng.uniform(lo, hi))),
    ]
    v = rng.choice(choices)()
    return v, r.contains(v)


def _set_field(rng, data: dict, section: str, model, key: str, r) -> tuple[object, bool]:
    """Put a generated value at section.key in data; (the value, whether the range admits it)."""
    kinds = [k for k, m in _TAG_MODELS.get(section, {}).items() if m is model]
    sec = data.get(section)
    if kinds:
        if not isinstance(sec, dict) or sec.get("kind") not in kinds:
            sec = dict(_KIND_BASE[rng.choice(kinds)])
    elif not isinstance(sec, dict):
        sec = {}
    sec = dict(sec)
    default = model.model_fields[key].get_default()
    if isinstance(default, tuple):  # a (low, high) pair: change one end, or the whole pair
        if rng.random() < 0.8:
            existing = sec.get(key)
            pair = list(existing) if isinstance(existing, (list, tuple)) and len(existing) == 2 else list(default)
            i = rng.randrange(2)
            pair[i], ok = values(rng, r)
            value = pair
        else:
            value, ok = rng.choice([([1.0], False), ([1.0, 2.0, 3.0], False), ("0,1", False), (None, False), ({}, False)])
    else:
        value, ok = values(rng, r)
    sec[key] = value
    data[section] = sec
    return value, ok


def _to_toml(data: dict) -> str | None:
    """TOML text for data, or None where it holds what TOML cannot say (null, mixed tables)."""
    def scalar(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, int):
            return str(v)
        if isinstance(v, float):
            return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            items = [scalar(x) for x in v]
            return None if None in items else "[" + ", ".join(items) + "]"
        if isinstance(v, Path):
            return scalar(str(v))
        return None

    lines = []
    for section, table in data.items():
        if not isinstance(table, dict):
            return None
        lines.append(f"[{section}]")
        for k, v in table.items():
            text = scalar(v)
            if text is None:
                return None
            lines.append(f"{k} = {text}")
    return "\n".join(lines) + "\n"


_MISSING = object()


def _get(data: dict, section: str, key: str):
    table = data.get(section)
    return table.get(key, _MISSING) if isinstance(table, dict) else _MISSING


def check_accepted(config: Config) -> list[str]:
    """Every number and boolean of a loaded config inside its range and of its type."""
    bad = []

    def walk(model: BaseModel, where: str):
        for key, field in type(model).model_fields.items():
            value = getattr(model, key)
            if isinstance(value, BaseModel):
                walk(value, f"{where}.{key}")
                continue
            r = field_range(key, field)
            if r is None:
                continue
            items = value if isinstance(value, tuple) else (value,)
            for item in items:
                if not r.contains(item) or (r.kind == "float" and not isinstance(item, float)):
                    bad.append(f"{where}.{key} = {item!r}")

    walk(config, "config")
    return bad


def fuzz(configs: int, seed: int) -> dict:
    """Parse `configs` generated configs; the counts, with the slowest parse and the time taken in seconds."""
    rng = random.Random(seed)
    counts = dict(tried=0, accepted=0, refused=0, refused_in_range=0, crashes=0, bypasses=0, hangs=0, via_toml=0,
                  toml_rejected=0)
    slowest = 0.0
    t_start = time.perf_counter()
    for i in range(configs):
        data = copy.deepcopy(rng.choice(BASES))
        changed = []
        for _ in range(rng.choice([1, 1, 1, 2, 4])):
            section, model, key, r, _, _ = rng.choice(FIELDS)
            value, ok = _set_field(rng, data, section, model, key, r)
            changed.append((section, key, value, ok))
        # A later change may have replaced the section (another link kind): only what is still there counts.
        all_ok = all(ok for section, key, value, ok in changed if _get(data, section, key) is value)
        if rng.random() < 0.05:  # an unknown key or an unknown kind as well
            target = rng.choice(["daemon", "fence", "link", "video", "nonsense"])
            if rng.random() < 0.5 and target in ("link", "video"):
                data[target] = {"kind": rng.choice(["carrier-pigeon", "", "SIM", "Mavlink"])}
            else:
                data.setdefault(target, {}) if isinstance(data.get(target, {}), dict) else None
                if isinstance(data.get(target), dict):
                    data[target] = {**data[target], "rate": 1}
            all_ok = False
        counts["tried"] += 1
        if rng.random() < 0.2:
            text = _to_toml(data)
            if text is not None:
                counts["via_toml"] += 1
                try:
                    data = tomllib.loads(text)
                except tomllib.TOMLDecodeError:
                    counts["toml_rejected"] += 1
                    continue
        t0 = time.perf_counter()
        try:
            config = parse_config(data, "fuzz.toml")
        except ConfigError as exc:
            text = str(exc)
            if "\n" in text or not text.startswith("fuzz.toml: ") or "pydantic" in text or "{'type'" in text:
                counts["crashes"] += 1
                print(f"unreadable refusal for {data!r:.300}: {text!r:.300}", file=sys.stderr)
            counts["refused"] += 1
            counts["refused_in_range"] += all_ok
        except BaseException as exc:  # noqa: BLE001 - what we are counting
            counts["crashes"] += 1
            if counts["crashes"] <= 10:
                print(f"CRASH {type(exc).__name__}: {exc} on {data!r:.300}", file=sys.stderr)
        else:
            counts["accepted"] += 1
            bad = check_accepted(config)
            if not all_ok or bad:
                counts["bypasses"] += 1
                if counts["bypasses"] <= 10:
                    print(f"BYPASS {bad} accepted from {data!r:.400} after {changed!r:.300}", file=sys.stderr)
        dt = time.perf_counter() - t0
        slowest = max(slowest, dt)
        if dt > 1.0:
            counts["hangs"] += 1
    return {**counts, "slowest_s": slowest, "seconds": time.perf_counter() - t_start}
