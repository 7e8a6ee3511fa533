"""`follower bench latency` runs and writes its figures as JSON, in the suite's record (the benchmark
itself is not a test)."""

import json

import pytest

from follower.cli import main


@pytest.mark.slow  # three seconds of real-time flight
def test_bench_latency_in_process_writes_each_stage_as_json(tmp_path, capfd):
    out = tmp_path / "latency.json"
    assert main(["bench", "latency", "--paths", "inproc", "--seconds", "3", "--json", str(out)]) == 0
    record = json.loads(out.read_text())
    assert record["benchmark"] == "glass_latency" and record["exit_status"] == 0
    ours = record["figures"]["in_process"]
    assert ours["commands_count"] >= 30 and 0.0 < ours["p50_ms"] <= ours["p99_ms"]
    stages = ours["stages"]
    assert set(stages) == {"encode_network", "decode", "video", "wait", "inference", "send"}
    assert stages["encode_network"] is None and stages["decode"] is None  # no packets in process
    assert all(stages[s]["p50_ms"] >= 0.0 for s in ("wait", "inference", "send"))
    assert record["machine"]["cores"] >= 1 and "in_process: glass to command p50" in capfd.readouterr().out
    # An existing file is replaced only when asked.
    assert main(["bench", "latency", "--paths", "inproc", "--seconds", "3", "--json", str(out)]) == 2
