"""The bench as a suite: `python -m bench NAME --json PATH` runs any benchmark and records the run."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def bench(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bench", *args], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def test_every_benchmark_file_is_listed():
    listed = {line.split()[0] for line in bench("--list").stdout.splitlines()}
    files = {p.stem for p in (ROOT / "bench").glob("*.py")} - {"__init__", "__main__"}
    assert listed == files and "fence_overshoot" in listed


def test_a_benchmark_runs_and_its_record_is_json(tmp_path):
    out = tmp_path / "runs" / "fence.json"
    done = bench("fence_overshoot", "--json", str(out), "--", "--starts", "3")
    assert done.returncode == 0, done.stderr
    assert "worst excursion" in done.stdout  # the report still prints as it runs
    record = json.loads(out.read_text())
    assert record["benchmark"] == "fence_overshoot" and record["args"] == ["--starts", "3"]
    assert record["exit_status"] == 0 and record["seconds"] > 0 and record["machine"]["cpus"] >= 1
    assert any("worst excursion" in line for line in record["output"])
    assert set(record["results"]) == {"braking law only", "fence (law + stopping bound)"}
    assert all(r["worst_excursion_m"] >= 0 for r in record["results"].values())
    assert not out.with_name(out.name + ".partial").exists()


def test_a_failing_benchmark_gives_its_status_and_an_unknown_one_is_refused(tmp_path):
    out = tmp_path / "bad.json"
    done = bench("fence_overshoot", "--json", str(out), "--", "--starts", "not-a-number")
    assert done.returncode == 2 and json.loads(out.read_text())["exit_status"] == 2  # argparse's refusal
    unknown = bench("no_such_benchmark")
    assert unknown.returncode == 2 and "no benchmark 'no_such_benchmark'" in unknown.stderr
