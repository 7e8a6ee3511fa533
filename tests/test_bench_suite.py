"""The bench as a suite: `python -m bench NAME --json PATH` (and `follower bench NAME ...`) runs any
benchmark and records the run in the common schema; missing inputs are one line, not a traceback.
The benchmarks run as the command line runs them (a subprocess from the repository's root): the tests
import nothing from bench/ (tests/test_architecture.py)."""

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

from follower.cli import main

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"
SCHEMA_KEYS = {"schema", "benchmark", "kind", "date", "commit", "machine", "args", "seconds", "exit_status", "error",
               "figures", "output"}


def bench(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bench", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def benchmark_files() -> dict[str, ast.Module]:
    """bench/NAME.py -> its syntax tree, for every file that defines main() (the harness's rule)."""
    trees = {p.stem: ast.parse(p.read_text()) for p in sorted(BENCH.glob("*.py")) if p.stem not in ("__init__", "__main__")}
    return {name: t for name, t in trees.items() if any(isinstance(n, ast.FunctionDef) and n.name == "main" for n in t.body)}


BENCHMARKS = benchmark_files()


def record_of(path: Path) -> dict:
    record = json.loads(path.read_text())
    assert set(record) == SCHEMA_KEYS, set(record) ^ SCHEMA_KEYS
    assert record["schema"] == "follower-bench/1"
    assert record["machine"]["cores"] >= 1 and record["machine"]["cpu"] and record["machine"]["os"]
    assert len(record["machine"]["load_average_start"]) == 3 and len(record["machine"]["load_average_end"]) == 3
    assert record["date"].endswith("+00:00") and len(record["commit"]["sha"] or "") == 40
    return record


def test_every_file_of_bench_is_a_benchmark_and_listed_on_one_line_each():
    assert {p.stem for p in BENCH.glob("*.py")} - {"__init__", "__main__"} == set(BENCHMARKS)
    done = bench("--list")
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert [line.split()[0] for line in lines] == sorted(BENCHMARKS) and len(lines) == len(BENCHMARKS)
    kinds = {line.split()[0]: line.split()[1] if "(" not in line.split()[1] else line.split()[2] for line in lines}
    assert set(kinds.values()) <= {"benchmark", "diagnostic", "fuzzer"}
    assert kinds["fuzz_config"] == kinds["fuzz_console"] == "fuzzer" and kinds["lost_user"] == "diagnostic"
    assert "glass_latency (latency)" in done.stdout and "diagnostic (learning.md)" in done.stdout


def test_follower_bench_lists_and_runs_them_too(capfd, tmp_path):
    assert main(["bench", "--list"]) == 0
    assert "fence_overshoot" in capfd.readouterr().out
    out = tmp_path / "fence.json"
    assert main(["bench", "fence_overshoot", "--json", str(out), "--starts", "2"]) == 0
    assert record_of(out)["args"] == ["--starts", "2"] and "worst excursion" in capfd.readouterr().out
    assert main(["bench"]) == 2 and "--list" in capfd.readouterr().err


@pytest.mark.parametrize("name", sorted(BENCHMARKS))
def test_each_benchmark_takes_its_arguments_returns_its_figures_and_has_no_json_option_of_its_own(name):
    tree = BENCHMARKS[name]
    main_ = next(n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == "main")
    assert [a.arg for a in main_.args.args] == ["argv"], f"bench/{name}.py: main(argv) parses argv"
    assert any(isinstance(n, ast.Return) and n.value is not None for n in ast.walk(main_)), f"bench/{name}.py returns its figures"
    options = {c.args[0].value for c in ast.walk(tree) if isinstance(c, ast.Call) and getattr(c.func, "attr", "") == "add_argument"
               and c.args and isinstance(c.args[0], ast.Constant)}
    assert not options & {"--json", "--force", "--list"}, f"bench/{name}.py: those are the harness's"


@pytest.mark.slow  # imports every benchmark's dependencies (torch, MuJoCo, ONNX Runtime): about half a second each
@pytest.mark.parametrize("name", sorted(BENCHMARKS))
def test_each_benchmark_has_a_help(name):
    done = bench(name, "--help")
    assert done.returncode == 0 and "usage: python -m bench " + name in done.stdout, done.stderr


def test_a_benchmark_runs_and_its_record_is_json(tmp_path):
    out = tmp_path / "runs" / "fence.json"
    done = bench("fence_overshoot", "--json", str(out), "--starts", "3")
    assert done.returncode == 0, done.stderr
    assert "worst excursion" in done.stdout and "warning" not in done.stderr  # the report still prints as it runs
    record = record_of(out)
    assert record["benchmark"] == "fence_overshoot" and record["kind"] == "benchmark" and record["args"] == ["--starts", "3"]
    assert record["exit_status"] == 0 and record["error"] is None and record["seconds"] > 0
    assert any("worst excursion" in line for line in record["output"])
    assert set(record["figures"]) == {"braking law only", "fence (law + stopping bound)"}
    assert all(r["worst_excursion_m"] >= 0 and r["per_call_us"] > 0 for r in record["figures"].values())
    assert not out.with_name(out.name + ".partial").exists()
    again = bench("fence_overshoot", "--json", str(out), "--starts", "3")  # not replaced without --force
    assert again.returncode == 2 and "--force" in again.stderr
    assert bench("fence_overshoot", "--starts", "3", "--json", str(out), "--force").returncode == 0


@pytest.mark.parametrize("args, figure", [
    (["wakeup", "--ticks", "30", "--rounds", "1"], lambda f: f["MonotonicClock.sleep_until"]["late_p50_ms"][0] >= 0),
    (["preprocess", "--rounds", "20", "--sizes", "640x480"], lambda f: f["640x480 natural"]["preprocess_p50_ms"] > 0),
    (["fuzz_config", "--configs", "300"], lambda f: f["tried_count"] == 300 and f["crashes_count"] == 0),
])
def test_quick_benchmarks_write_figures_with_their_units(tmp_path, args, figure):
    out = tmp_path / "run.json"
    done = bench(*args, "--json", str(out))
    assert done.returncode == 0, done.stderr
    assert "without a unit" not in done.stderr, done.stderr  # the harness warns of a figure without a unit
    record = record_of(out)
    assert record["benchmark"] == args[0] and figure(record["figures"])


def test_the_latency_alias_runs_glass_latency(tmp_path):
    done = bench("latency", "--paths", "nowhere")
    assert done.returncode == 2 and "invalid choice: 'nowhere'" in done.stderr and "Traceback" not in done.stderr


def test_missing_data_or_policies_are_one_line_not_a_traceback(tmp_path):
    out = tmp_path / "missing.json"
    done = bench("a1_error_budget", "--data", str(tmp_path / "none.h5"), "--json", str(out))
    assert done.returncode == 2 and "none.h5: no such file" in done.stderr and "Traceback" not in done.stderr
    assert record_of(out)["exit_status"] == 2
    for args, says in ((["loop", "--policy", str(tmp_path)], "not a policy folder"),
                       (["flightlog_slow_disk", "--policy", "nothing"], "nothing: not a policy folder (no policy.toml)"),
                       (["subnormals", str(tmp_path / "m.onnx")], "no such file"),
                       (["pose_smoothing", "--data", str(tmp_path / "t.h5")], "no such file")):
        done = bench(*args)
        assert done.returncode == 2 and says in done.stderr and "Traceback" not in done.stderr, (args, done.stderr)


def test_a_failing_benchmark_gives_its_status_and_an_unknown_one_is_refused(tmp_path):
    out = tmp_path / "bad.json"
    done = bench("fence_overshoot", "--json", str(out), "--starts", "not-a-number")
    assert done.returncode == 2 and json.loads(out.read_text())["exit_status"] == 2  # argparse's refusal
    unknown = bench("no_such_benchmark")
    assert unknown.returncode == 2 and "no benchmark 'no_such_benchmark'" in unknown.stderr
    assert bench("--json").returncode == 2 and bench().returncode == 2
