"""The benchmark suite: every bench/NAME.py with a main() is a benchmark, run by one harness.

    python -m bench --list                               one line per benchmark
    python -m bench NAME [--json PATH] [--force] [ARGS]  e.g. python -m bench wakeup --json runs/wakeup.json --rounds 3
    follower bench ...                                   the same, from a source checkout

Run from the repository's root, so that `follower` and `tests` are this checkout's. ARGS are the
benchmark's own (`python -m bench NAME --help`); after a `--` every argument is the benchmark's, even
one spelt --json. The report a benchmark prints is shown as it runs. With --json, PATH gets one JSON
object of the common schema (SCHEMA):

    schema     "follower-bench/1"
    benchmark  its name; kind: "benchmark", "diagnostic" (a study cited by docs/learning.md) or "fuzzer"
    date       when it started (UTC, ISO 8601); seconds: how long it ran
    commit     the checkout's commit, and whether it had uncommitted changes (dirty)
    machine    the CPU model and its flags that matter here, cores, memory, OS, Python, niceness, and the
               load average at the start and the end (the machines are shared: read it with the figures)
    args       the benchmark's arguments
    figures    what it measured: a dict whose every number has its unit in its key's name or in an
               enclosing key's (`p50_ms`, `worst_excursion_m`, `rate_hz`, `found_count`; UNITS)
    exit_status, error   0 and null, or why it failed (a missing data file or policy: one line, exit 2)
    output     the printed report, line by line

A benchmark's main(argv) returns its figures, or (figures, exit status) where it has a verdict (the
fuzzers: 1 when they found something). Inputs it needs are checked before it starts (the argument
types below), so that a missing data file, policy or system program is one line, not a traceback.
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import datetime as _dt
import importlib
import io
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
SCHEMA = "follower-bench/1"
NOT_BENCHMARKS = {"__init__", "__main__"}
ALIASES = {"latency": "glass_latency"}  # `follower bench latency`, as before the suite
KINDS = ("benchmark", "diagnostic", "fuzzer")
# The last word of a figure's key (or of an enclosing key's) says its unit. Dimensionless figures say
# what they are: a count, a ratio (x), a fraction (0..1), a share in percent, an R², levels of a uint8
# image, multiply-adds, a training loss, or "units": in the units of a model's outputs (a difference).
UNITS = {"ns", "us", "ms", "s", "min", "h", "hz", "fps", "m", "deg", "rad", "mb", "mib", "ghz", "pct", "fraction",
         "x", "count", "r2", "levels", "macs", "loss", "units"}
# The Python modules of the optional extras (pyproject.toml), for the error a missing one gives.
EXTRAS = {"torch": "train", "onnx": "train", "onnxscript": "train", "matplotlib": "train", "mujoco": "sim",
          "h5py": "sim", "rosbags": "sim", "ray": "ray"}


class MissingInput(Exception):
    """Something the benchmark needs is not here: a data file, a policy, a system program. One line."""


# -- argument types that check inputs before the benchmark starts ---------------------------------------


def _refuse(message: str):
    raise argparse.ArgumentTypeError(message)


def data_file(text: str) -> Path:
    """A dataset (HDF5) or other input file that must exist; data/ is made by `follower sim acquire`."""
    path = Path(text)
    if not path.is_file():
        hint = " (data files are made by `follower sim acquire` or `follower data import-bags`; see docs/dataset.md)" \
            if path.suffix == ".h5" else ""
        _refuse(f"{text}: no such file{hint}")
    return path


def policy_folder(text: str) -> Path:
    """A policy folder: a shipped one (policies/a1) or one made by `follower export` / `follower quantize`."""
    path = Path(text)
    if not (path / "policy.toml").is_file():
        shipped = " ".join(f"policies/{p.name}" for p in sorted((ROOT / "policies").glob("*")) if (p / "policy.toml").is_file())
        _refuse(f"{text}: not a policy folder (no policy.toml); the shipped ones: {shipped}")
    return path


def shipped_policy(text: str) -> str:
    """A shipped policy's name (a folder under policies/), or any policy folder."""
    if "/" not in text and (ROOT / "policies" / text / "policy.toml").is_file():
        return text
    return str(policy_folder(text))


def simple_name(text: str) -> str:
    """A name, not a path (a policy's under a folder given apart)."""
    if not text or "/" in text or text.startswith("."):
        _refuse(f"{text!r}: expected a name, not a path")
    return text


def policy_name(text: str) -> str:
    """A policy's name under policies/ (what a daemon's config loads)."""
    if "/" in text or not (ROOT / "policies" / text / "policy.toml").is_file():
        shipped = " ".join(p.name for p in sorted((ROOT / "policies").glob("*")) if (p / "policy.toml").is_file())
        _refuse(f"{text!r}: not a policy under policies/ (one of: {shipped})")
    return text


def onnx_file(text: str) -> Path:
    path = Path(text)
    if not path.is_file():
        _refuse(f"{text}: no such file (an ONNX model, e.g. policies/a1/m1.onnx)")
    return path


def run_folder(text: str) -> Path:
    """A training run's folder (its run.json), as `follower train` makes it."""
    path = Path(text)
    if not (path / "run.json").is_file():
        _refuse(f"{text}: not a training run (no run.json)")
    return path


def positive(kind=float, low: float = 0.0, high: float = float("inf")):
    """A number in (low, high] (for counts: at least 1)."""
    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            _refuse(f"{text!r}: expected a{'n integer' if kind is int else ' number'}")
        if not (low < value <= high):
            _refuse(f"{text}: expected more than {low:g}" + (f" and at most {high:g}" if high != float("inf") else ""))
        return value
    parse.__name__ = kind.__name__
    return parse


def frame_size(text: str) -> tuple[int, int]:
    """WIDTHxHEIGHT, a camera's frame size in pixels."""
    try:
        width, height = map(int, text.split("x"))
    except ValueError:
        _refuse(f"{text!r}: expected WIDTHxHEIGHT, e.g. 640x480")
    if not (16 <= width <= 8192 and 16 <= height <= 8192):
        _refuse(f"{text}: expected 16..8192 pixels each way")
    return width, height


def need_gstreamer(*elements: str) -> None:
    """The camera's sender and the SDP pipeline run in Debian's python3 with GStreamer (scripts/system-deps.sh)."""
    python, launcher = "/usr/bin/python3", shutil.which("gst-launch-1.0")
    if not Path(python).exists() or launcher is None:
        raise MissingInput(f"needs {python} and gst-launch-1.0 with GStreamer: run scripts/system-deps.sh as root "
                           "(make system-deps)")
    wanted = elements or ("x264enc", "rtph264pay", "appsrc", "udpsink", "rtph264depay", "avdec_h264")
    probe = ("import gi; gi.require_version('Gst', '1.0'); from gi.repository import Gst; Gst.init(None); import sys; "
             f"missing = [e for e in {list(wanted)!r} if not Gst.ElementFactory.find(e)]; "
             "print(' '.join(missing)); sys.exit(1 if missing else 0)")
    try:
        done = subprocess.run([python, "-c", probe], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError) as exc:
        raise MissingInput(f"{python} cannot probe GStreamer: {exc}") from None
    if done.returncode != 0:
        what = done.stdout.strip() or (done.stderr.strip().splitlines() or ["python3-gi"])[-1]
        raise MissingInput(f"GStreamer lacks {what}: run scripts/system-deps.sh as root (make system-deps)")


# -- the record of a run ---------------------------------------------------------------------------------


def machine() -> dict:
    """What the figures were measured on: /proc/cpuinfo's model and the flags that change them, cores, memory."""
    model, flags, family = platform.processor() or platform.machine(), set(), {}
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = (part.strip() for part in line.partition(":"))
            if key == "model name":
                model = value
            elif key in ("cpu family", "model") and key not in family:
                family[key] = value
            elif key == "flags" and not flags:
                flags = set(value.split())
    memory_gib = None
    with contextlib.suppress(OSError, ValueError, IndexError):
        kb = next(line for line in Path("/proc/meminfo").read_text().splitlines() if line.startswith("MemTotal"))
        memory_gib = round(int(kb.split()[1]) / 2**20, 1)
    return {"cpu": model, "cpu_family_model": "/".join(family[k] for k in ("cpu family", "model") if k in family) or None,
            "cores": os.cpu_count(),
            "cpu_flags": sorted(flags & {"avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_tile"}),
            "memory_gib": memory_gib, "os": platform.platform(), "python": platform.python_version(),
            "nice": os.getpriority(os.PRIO_PROCESS, 0), "load_average_start": _load()}


def _load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def commit() -> dict:
    """The checkout's commit, and whether tracked files differ from it."""
    def git(*args):
        return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10)

    try:
        head = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return {"sha": None, "dirty": None}
    if head.returncode != 0:
        return {"sha": None, "dirty": None}
    return {"sha": head.stdout.strip(), "dirty": bool(dirty.stdout.strip())}


def unitless(figures, path: tuple = (), covered: bool = False) -> list[str]:
    """The numbers in `figures` whose key, and every enclosing key, lacks a unit (UNITS): "a.b.c"."""
    def has_unit(key) -> bool:
        return str(key).replace(" ", "_").replace("-", "_").lower().rsplit("_", 1)[-1] in UNITS

    found = []
    if isinstance(figures, dict):
        for key, value in figures.items():
            found += unitless(value, (*path, str(key)), covered or has_unit(key))
    elif isinstance(figures, (list, tuple)):
        for value in figures:
            found += unitless(value, path, covered)
    elif isinstance(figures, (int, float)) and not isinstance(figures, bool) and not covered:
        found.append(".".join(path) or "(the figures)")
    return sorted(set(found))


# -- the suite -------------------------------------------------------------------------------------------


def benchmarks() -> dict[str, dict]:
    """name -> {"kind", "summary"} for every bench/NAME.py that defines main(), read without importing it
    (its heavy imports stay unloaded). A module says its kind with KIND = "diagnostic" or "fuzzer"."""
    found = {}
    for path in sorted(HERE.glob("*.py")):
        if path.stem in NOT_BENCHMARKS:
            continue
        tree = ast.parse(path.read_text())
        if not any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in tree.body):
            continue
        kind = next((n.value.value for n in tree.body if isinstance(n, ast.Assign) and isinstance(n.value, ast.Constant)
                     and any(isinstance(t, ast.Name) and t.id == "KIND" for t in n.targets)), "benchmark")
        doc = ast.get_docstring(tree) or ""
        found[path.stem] = {"kind": kind, "summary": doc.strip().splitlines()[0] if doc.strip() else ""}
    return found


class _Tee(io.TextIOBase):
    """Writes through to the terminal and keeps a copy."""

    def __init__(self, through):
        self.through, self.copy = through, io.StringIO()

    def write(self, text: str) -> int:
        self.through.write(text)
        return self.copy.write(text)

    def flush(self) -> None:
        self.through.flush()


def _input_errors() -> tuple[type[BaseException], ...]:
    """What a benchmark raises when an input is missing or unreadable: reported in one line."""
    from follower.config import ConfigError
    from follower.dataset import DatasetError
    from follower.policy.base import PolicyError
    from follower.policy.onnx import ModelError

    return (MissingInput, argparse.ArgumentTypeError, FileNotFoundError, NotADirectoryError, PolicyError, ModelError,
            DatasetError, ConfigError)


def run(name: str, args: list[str]) -> dict:
    """Run bench/NAME.py's main(args); the record of the run (SCHEMA)."""
    name = ALIASES.get(name, name)
    kind = benchmarks().get(name, {}).get("kind", "benchmark")
    record = {"schema": SCHEMA, "benchmark": name, "kind": kind,
              "date": _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(),
              "commit": commit(), "machine": machine(), "args": list(args)}
    t0, tee, argv = time.perf_counter(), _Tee(sys.stdout), sys.argv
    sys.argv = [f"python -m bench {name}", *args]  # argparse's prog, for a benchmark's usage lines
    status, figures, error = 0, None, None
    try:
        with contextlib.redirect_stdout(tee):
            module = importlib.import_module(f"bench.{name}")
            returned = module.main(list(args))
        if isinstance(returned, tuple):
            returned, status = returned
        figures = returned
    except SystemExit as exc:  # argparse (2, or 0 for --help), or the benchmark's own verdict
        status = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if isinstance(exc.code, str):
            error = exc.code
    except ModuleNotFoundError as exc:
        extra = EXTRAS.get((exc.name or "").split(".")[0])
        status, error = 2, f"needs the Python module {exc.name}" + (f" (pip install -e '.[{extra}]')" if extra else "")
    except _input_errors() as exc:
        status = 2
        error = (f"{exc.filename}: no such file or directory" if isinstance(exc, OSError) and exc.filename
                 else " ".join(str(exc).split()) or type(exc).__name__)
    finally:
        sys.argv = argv
    if error is not None:
        print(f"error: {name}: {error}", file=sys.stderr)
    record["machine"]["load_average_end"] = _load()
    record.update(seconds=round(time.perf_counter() - t0, 3), exit_status=status, error=error, figures=figures,
                  output=tee.copy.getvalue().splitlines())
    bad = unitless(figures) if figures is not None else []
    if bad:
        print(f"warning: {name}: figures without a unit in their key: {', '.join(bad[:8])}", file=sys.stderr)
    return record


def _split(argv: list[str]) -> tuple[dict, str | None, list[str]]:
    """The harness's own options (anywhere before a `--`), the benchmark's name, and its arguments."""
    own = {"json": None, "force": False, "list": False, "help": False}
    name, rest, i = None, [], 0
    while i < len(argv):
        a = argv[i]
        if a == "--":
            rest += argv[i + 1:]
            break
        if a == "--json" or a.startswith("--json="):
            value = a.split("=", 1)[1] if "=" in a else (argv[i + 1] if i + 1 < len(argv) else "")
            if not value or (value.startswith("-") and "=" not in a):
                raise ValueError("--json: expected a file to write")
            own["json"], i = value, i + (1 if "=" in a else 2)
            continue
        if a == "--force":
            own["force"] = True
        elif name is None and a == "--list":
            own["list"] = True
        elif name is None and a in ("-h", "--help"):
            own["help"] = True
        elif name is None and a.startswith("-"):
            raise ValueError(f"unknown option {a} (the benchmark's own options follow its name)")
        elif name is None:
            name = a
        else:
            rest.append(a)
        i += 1
    return own, name, rest


def listing() -> list[str]:
    """One line per benchmark: its name (and alias), its kind (a diagnostic that docs/learning.md cites
    says so), what it measures."""
    aliases = {target: alias for alias, target in ALIASES.items()}
    learning = (ROOT / "docs" / "learning.md").read_text() if (ROOT / "docs" / "learning.md").is_file() else ""
    lines = []
    for name, info in benchmarks().items():
        label = f"{name} ({aliases[name]})" if name in aliases else name
        kind = info["kind"]
        if kind == "diagnostic" and (f"bench/{name}.py" in learning or f"bench.{name}" in learning):
            kind += " (learning.md)"
        lines.append(f"{label:24s} {kind:25s} {info['summary']}")
    return lines


def _check_output(path: Path, force: bool) -> str | None:
    if path.is_dir():
        return f"{path}: is a directory, expected a file to write"
    if path.exists() and not force:
        return f"{path}: already there; give --force to replace, or choose another --json"
    return None


def cli(argv: list[str] | None = None) -> int:
    """`python -m bench ...`: list, or run one benchmark and write its record."""
    argv = sys.argv[1:] if argv is None else argv
    usage = "usage: python -m bench [--list] NAME [--json PATH] [--force] [ARGS...] [-- ARGS...]"
    try:
        own, name, rest = _split(argv)
    except ValueError as exc:
        print(f"{usage}\npython -m bench: error: {exc}", file=sys.stderr)
        return 2
    if own["help"]:
        print(usage + "\n\n" + __doc__)
        return 0
    known = benchmarks()
    if own["list"] or name is None:
        print("\n".join(listing()), file=sys.stdout if own["list"] else sys.stderr)
        if not own["list"]:
            print(f"{usage}\npython -m bench: error: give a benchmark's name (the list above)", file=sys.stderr)
        return 0 if own["list"] else 2
    if ALIASES.get(name, name) not in known:
        print(f"python -m bench: error: no benchmark {name!r}; one of: {', '.join(known)}", file=sys.stderr)
        return 2
    out = None
    if own["json"] is not None:
        out = Path(own["json"])
        refused = _check_output(out, own["force"])
        if refused:
            print(f"python -m bench: error: {refused}", file=sys.stderr)
            return 2
    record = run(name, rest)
    if out is not None:
        from follower.core.jsonable import to_json
        from follower.files import write_text_atomic

        out.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out, to_json(record, indent=2) + "\n")
    return record["exit_status"]


def standalone(file: str) -> int:
    """`python -m bench.NAME ARGS`: the same as `python -m bench NAME ARGS`."""
    return cli([Path(file).stem, *sys.argv[1:]])
