"""The benchmarks as one suite: every file of bench/ with a main() is a benchmark, run by one harness.

    .venv/bin/python -m bench --list
    .venv/bin/python -m bench NAME [--json PATH] [-- ARGS...]     e.g. python -m bench wakeup --json runs/wakeup.json

From the repository's root, so that `follower` and `tests` are this checkout's. The benchmark's own
arguments follow `--` (its --help says which). The report it prints is shown as it runs; with --json,
PATH gets one JSON object: the benchmark, its arguments, the machine, when and how long, the exit
status, the printed report line by line, and `results` where the benchmark's main() returns a dict.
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
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
NOT_BENCHMARKS = {"__init__", "__main__"}


def benchmarks() -> dict[str, str]:
    """name -> the first line of its docstring, for every bench/NAME.py that defines main()."""
    found = {}
    for path in sorted(HERE.glob("*.py")):
        if path.stem in NOT_BENCHMARKS:
            continue
        tree = ast.parse(path.read_text())
        if any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in tree.body):
            found[path.stem] = (ast.get_docstring(tree) or "").strip().splitlines()[0] if ast.get_docstring(tree) else ""
    return found


def machine() -> dict:
    """What the figures were measured on."""
    return {"node": platform.node(), "system": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpus": os.cpu_count(), "python": platform.python_version()}


class _Tee(io.TextIOBase):
    """Writes through to the terminal and keeps a copy."""

    def __init__(self, through):
        self.through, self.copy = through, io.StringIO()

    def write(self, text: str) -> int:
        self.through.write(text)
        return self.copy.write(text)

    def flush(self) -> None:
        self.through.flush()


def run(name: str, args: list[str]) -> dict:
    """Run bench/NAME.py's main() with `args` as its command line; the record of the run."""
    module = importlib.import_module(f"bench.{name}")
    started, t0 = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat(), time.perf_counter()
    tee, argv = _Tee(sys.stdout), sys.argv
    sys.argv = [f"bench/{name}.py", *args]
    status, results = 0, None
    try:
        with contextlib.redirect_stdout(tee):
            returned = module.main()
        if isinstance(returned, dict):
            results = returned
        elif isinstance(returned, int):
            status = returned
    except SystemExit as exc:  # argparse, or the benchmark's own verdict
        status = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        if isinstance(exc.code, str):
            print(exc.code, file=sys.stderr)
    finally:
        sys.argv = argv
    return {"benchmark": name, "args": args, "machine": machine(), "started": started,
            "seconds": round(time.perf_counter() - t0, 3), "exit_status": status,
            "output": tee.copy.getvalue().splitlines(), "results": results}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    own, _, rest = (argv[: argv.index("--")], None, argv[argv.index("--") + 1:]) if "--" in argv else (argv, None, [])
    parser = argparse.ArgumentParser(prog="python -m bench", description=__doc__.splitlines()[0])
    parser.add_argument("name", nargs="?", help="the benchmark (see --list)")
    parser.add_argument("--json", type=Path, help="write the run's record here")
    parser.add_argument("--list", action="store_true", help="list the benchmarks")
    args = parser.parse_args(own)
    known = benchmarks()
    if args.list or args.name is None:
        for name, line in known.items():
            print(f"{name:22s} {line}")
        return 0 if args.list else 2
    if args.name not in known:
        parser.error(f"no benchmark {args.name!r}; one of: {', '.join(known)}")
    record = run(args.name, rest)
    if args.json is not None:
        from follower.core.jsonable import to_json
        from follower.files import write_text_atomic

        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.json, to_json(record, indent=2) + "\n")
    return record["exit_status"]


if __name__ == "__main__":
    sys.exit(main())
