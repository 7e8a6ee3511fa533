"""`follower log repair`: a flight log cut short by a real SIGKILL opens in mcap's seeking reader once
repaired, with every message the stream reader recovered; and what a flight log records about how it
was flown (follower.daemon.provenance)."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from follower.cli import main
from follower.config import load_config
from follower.daemon.flightlog import FlightReader
from follower.daemon.provenance import flight_metadata, git_commit
from tests.test_flightlog import WRITER, write

pytestmark = pytest.mark.timeout(60)
ROOT = Path(__file__).resolve().parents[1]


def killed_log(path: Path) -> None:
    """A FlightLog writer (frames on) SIGKILLed after its 4th chunk, mid-chunk."""
    proc = subprocess.Popen([sys.executable, "-c", WRITER.format(root=str(ROOT)), str(path)], stdout=subprocess.PIPE, text=True)
    try:
        for _ in range(4):
            assert proc.stdout.readline().startswith("flushed"), "the writer did not flush"
        time.sleep(0.05)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL


def seeking_read(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        messages = [(c.topic, m.log_time, m.sequence, m.data) for _, c, m in reader.iter_messages()]
        return messages, {m.name: dict(m.metadata) for m in reader.iter_metadata()}


def test_repair_makes_a_sigkilled_log_open_in_the_seeking_reader(tmp_path, capsys):
    path = tmp_path / "killed.mcap"
    killed_log(path)
    with pytest.raises(Exception):  # no summary, no footer: mcap's seeking reader refuses it
        seeking_read(path)
    stream = FlightReader(path, decode_frames=False)
    recovered = [(topic, t) for topic, t, _ in stream]
    assert not stream.complete and len(recovered) > 0
    assert main(["log", "repair", str(path)]) == 0
    assert f"{len(recovered)} messages; the log was cut short" in capsys.readouterr().out
    messages, metadata = seeking_read(path)
    assert [(topic, t) for topic, t, _, _ in messages] == recovered
    sequences = [s for topic, _, s, _ in messages if topic == "/tick"]
    assert sequences and sequences == list(range(len(sequences)))  # each tick's own sequence number kept
    again = FlightReader(path)
    assert [topic for topic, _, _ in again] == [topic for topic, _ in recovered] and again.complete
    assert not list(tmp_path.glob("*.partial"))


def test_repair_to_another_file_keeps_metadata_and_the_original(tmp_path, capsys):
    path, out = tmp_path / "f.mcap", tmp_path / "out.mcap"
    write(path, 20)
    before = path.read_bytes()
    assert main(["log", "repair", str(path), "--out", str(out)]) == 0
    assert "20 ticks" not in capsys.readouterr().err and path.read_bytes() == before
    messages, metadata = seeking_read(out)
    assert sum(topic == "/tick" for topic, *_ in messages) == 20
    assert metadata == {"follower": {"config": "sim.toml", "policy": "a1"}}


def test_repair_refuses_a_file_that_is_no_flight_log(tmp_path, capsys):
    path = tmp_path / "notes.mcap"
    path.write_text("not a flight log\n")
    assert main(["log", "repair", str(path)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not an MCAP file" in err
    assert path.read_text() == "not a flight log\n" and not list(tmp_path.glob("*.partial"))


def test_a_flight_log_records_the_package_config_policies_and_vehicle():
    config_path = ROOT / "configs" / "ardupilot.toml"
    config = load_config(config_path)
    records = flight_metadata(config_path, config, ["run", "--config", str(config_path)])
    assert records["follower"]["version"] == "0.1.0"
    assert re.fullmatch(r"[0-9a-f]{40}(\+changes)?", records["follower"]["git_commit"])  # this checkout
    assert records["config"]["text"] == config_path.read_text() and records["config"]["path"] == str(config_path.resolve())
    assert set(records["policies"]) == {"dir", "active", "a1.manifest_sha256", "a2.manifest_sha256", "a3.manifest_sha256"}
    assert all(re.fullmatch(r"[0-9a-f]{64}", v) for k, v in records["policies"].items() if k.endswith("sha256"))
    assert records["vehicle"] == {"link": "mavlink", "video": "rtsp", "address": "udpin:127.0.0.1:14550",
                                  "autopilot": "ardupilot", "video_url": "rtsp://127.0.0.1:8554/front"}


def test_no_git_commit_outside_a_checkout(tmp_path):
    assert git_commit(tmp_path) is None
