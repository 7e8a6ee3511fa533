"""The MCAP flight log: round trip, Foxglove-readable schemas, truncation, and a SIGKILLed writer."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from follower.core.supervisor import State, Transition
from follower.daemon.flightlog import ANNOTATIONS, FRAME, TICK, TRANSITION, FlightLog, FlightReader, flight_path, read_flight

pytestmark = pytest.mark.timeout(60)

NS = 1_000_000_000


def frame_for(k: int) -> np.ndarray:
    """A smooth frame that JPEG keeps close, different for every tick."""
    yy, xx = np.mgrid[0:60, 0:108]
    img = np.stack([(xx * 2 + k) % 256, (yy * 4) % 256, np.full_like(xx, (k * 7) % 200 + 20)], axis=-1)
    return img.astype(np.uint8)


def record(k: int) -> dict:
    return {
        "tick": k,
        "time": k / 30,
        "frame_age": 0.02,
        "odometry_age": 0.1,
        "policy": "a1",
        "raw": np.array([0.1, -0.2, 0.0, float("nan") if k == 3 else 0.3]),
        "pose": (1.5, 0.1, 0.0, 0.05),
        "command": np.zeros(4, np.float32),
        "state": State.ENGAGED,
        "faults": [],
        "reason": "operator engage",
    }


def write(path, n, frames=True, **kw):
    with FlightLog(path, frames=frames, metadata={"config": "sim.toml", "policy": "a1"}, **kw) as log:
        for k in range(n):
            log.tick(record(k), frame_for(k), k * NS // 30)
            if k == 10:
                log.transition(Transition(k / 30, State.PASSIVE, State.ENGAGED, "operator engage"), k * NS // 30)
    return log


def test_round_trip(tmp_path):
    path = tmp_path / "f.mcap"
    log = write(path, 60)
    assert log.closed and log.ticks == 60
    reader = FlightReader(path)
    messages = list(reader)
    assert reader.complete and reader.stopped is None
    assert reader.metadata == {"follower": {"config": "sim.toml", "policy": "a1"}}
    ticks = [(t, v) for topic, t, v in messages if topic == TICK]
    assert [v["tick"] for _, v in ticks] == list(range(60))
    assert [t for t, _ in ticks] == [k * NS // 30 for k in range(60)]
    assert ticks[3][1]["raw"] == [0.1, -0.2, 0.0, None]  # NaN is logged as null, strictly JSON
    assert ticks[0][1]["pose"] == [1.5, 0.1, 0.0, 0.05] and ticks[0][1]["state"] == "engaged"
    [tr] = [v for topic, _, v in messages if topic == TRANSITION]
    assert tr == {"time": 10 / 30, "source": "passive", "target": "engaged", "reason": "operator engage"}
    frames = [(t, v) for topic, t, v in messages if topic == FRAME]
    assert len(frames) == 60
    for k, (t, img) in enumerate(frames):
        assert img.shape == (60, 108, 3) and img.dtype == np.uint8 and t == k * NS // 30
        assert np.abs(img.astype(int) - frame_for(k)).mean() < 3.0  # JPEG: close, not equal


def test_without_frames_and_none_frames(tmp_path):
    path = tmp_path / "f.mcap"
    write(path, 5, frames=False)
    assert {topic for topic, _, _ in read_flight(path)} == {TICK}
    with FlightLog(tmp_path / "g.mcap") as log:
        log.tick({"tick": 0}, None, 0)
    assert [topic for topic, _, _ in read_flight(tmp_path / "g.mcap")] == [TICK]


def test_mcap_reader_sees_json_channels_with_schemas(tmp_path):
    # What Foxglove relies on: json message encoding, jsonschema schemas, the well-known image name.
    path = tmp_path / "f.mcap"
    write(path, 20)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {TICK, TRANSITION, FRAME, ANNOTATIONS}
        for c in channels.values():
            schema = summary.schemas[c.schema_id]
            assert c.message_encoding == "json" and schema.encoding == "jsonschema"
            json.loads(schema.data)
        assert summary.schemas[channels[FRAME].schema_id].name == "foxglove.CompressedImage"
        assert summary.schemas[channels[ANNOTATIONS].schema_id].name == "foxglove.ImageAnnotations"
        assert summary.statistics.channel_message_counts[channels[TICK].id] == 20
        image = next(json.loads(m.data) for _, c, m in reader.iter_messages(topics=[FRAME]))
        assert image["format"] == "jpeg" and set(image["timestamp"]) == {"sec", "nsec"}


def test_chunks_are_written_as_the_flight_goes(tmp_path):
    path = tmp_path / "f.mcap"
    log = FlightLog(path, flush_interval=0.5)
    sizes = []
    for k in range(90):  # 3 s at 30 Hz
        log.tick(record(k), frame_for(k), k * NS // 30)
        sizes.append(os.path.getsize(path))
    grew = [k for k in range(1, 90) if sizes[k] > sizes[k - 1]]
    assert 5 <= len(grew) <= 7  # every 0.5 s of log time: 15 ticks
    assert all(b - a == 15 for a, b in zip(grew, grew[1:]))
    log.close()
    log.close()  # idempotent


def test_byte_limit_also_ends_a_chunk(tmp_path):
    path = tmp_path / "f.mcap"
    with FlightLog(path, flush_interval=3600, chunk_bytes=20_000) as log:
        sizes = []
        for k in range(60):
            log.tick(record(k), frame_for(k), k * NS // 30)
            sizes.append(os.path.getsize(path))
    assert len(set(sizes)) > 3


def test_every_truncation_reads_a_prefix(tmp_path):
    path = tmp_path / "f.mcap"
    write(path, 45, flush_interval=0.2)
    full = [(topic, t) for topic, t, _ in read_flight(path, decode_frames=False)]
    data = path.read_bytes()
    cut_path = tmp_path / "cut.mcap"
    previous = 0
    offsets = sorted(set(np.linspace(0, len(data), 150, dtype=int)) | {len(data) - 1, 8, 9})
    for cut in offsets:
        cut_path.write_bytes(data[:cut])
        reader = FlightReader(cut_path, decode_frames=False)
        got = [(topic, t) for topic, t, _ in reader]  # must not raise
        assert got == full[: len(got)], cut
        assert len(got) >= previous  # more file never reads fewer messages
        previous = len(got)
        assert not reader.complete or cut == len(data)
    assert previous == len(full)


def test_file_flight_path_is_new_each_time(tmp_path):
    a = flight_path(tmp_path / "flights", wall_time=0)
    a.touch()
    b = flight_path(tmp_path / "flights", wall_time=0)
    assert a.name == "flight-19700101-000000.mcap" and b.name == "flight-19700101-000000-2.mcap"


WRITER = textwrap.dedent(
    """
    import os, sys, time
    import numpy as np
    sys.path.insert(0, {root!r})
    from follower.daemon.flightlog import FlightLog
    path = sys.argv[1]
    log = FlightLog(path, frames=True, flush_interval=0.2)
    frame = np.random.default_rng(0).integers(0, 255, (60, 108, 3), dtype=np.uint8)
    size = os.path.getsize(path)
    k = 0
    while True:
        log.tick({{"tick": k, "pad": "x" * 200}}, frame, k * 1_000_000_000 // 30)
        k += 1
        new = os.path.getsize(path)
        if new != size:
            size = new
            print("flushed", k, flush=True)  # ticks 0..k-1 are in the file
        time.sleep(0.002)
    """
)


def test_log_survives_sigkill_to_its_last_complete_chunk(tmp_path):
    path = tmp_path / "killed.mcap"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.Popen([sys.executable, "-c", WRITER.format(root=root), str(path)],
                            stdout=subprocess.PIPE, text=True)
    flushed = []
    try:
        deadline = time.monotonic() + 30
        while len(flushed) < 4 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            flushed.append(int(line.split()[1]))
        assert len(flushed) == 4, "the writer did not flush"
        time.sleep(0.05)  # a few more ticks into the next chunk, then kill mid-flight
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        # Anything the writer printed before dying was flushed too.
        flushed += [int(l.split()[1]) for l in proc.stdout.read().splitlines() if l.startswith("flushed")]
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    reader = FlightReader(path)
    messages = list(reader)
    assert not reader.complete  # no footer: the writer never closed
    ticks = [v["tick"] for topic, _, v in messages if topic == TICK]
    frames = [v for topic, _, v in messages if topic == FRAME]
    assert ticks == list(range(len(ticks)))  # a prefix, nothing torn or out of order
    assert len(ticks) >= flushed[-1]  # everything up to the last flush reported
    assert len(frames) == len(ticks) and all(f.shape == (60, 108, 3) for f in frames)


def test_bad_frames_and_odd_values_do_not_break_the_log(tmp_path):
    path = tmp_path / "f.mcap"
    with FlightLog(path) as log:
        log.tick({"tick": 0, "obj": object(), "set": {1}}, np.full((60, 108, 3), np.nan, np.float32), 0)
        log.tick({"tick": 1}, np.zeros((60, 108), np.uint8), 1)
        log.tick({"tick": 2}, frame_for(2), 2)
    assert log.frames_skipped == 2
    messages = list(read_flight(path))
    assert [topic for topic, _, _ in messages] == [TICK, TICK, TICK, FRAME, ANNOTATIONS]
    assert messages[0][2]["obj"].startswith("<object object")


def test_the_tick_schema_documents_exactly_what_a_tick_record_carries():
    import dataclasses

    from follower.daemon.runtime import TickRecord
    from follower.daemon.topics import TICK_SCHEMA

    assert set(TICK_SCHEMA["properties"]) == {f.name for f in dataclasses.fields(TickRecord)}


def test_logged_frames_keep_colour_at_full_resolution(tmp_path):
    """Replay feeds the logged frames to a policy: one-pixel colour detail must survive the JPEG (JPEG's
    default 4:2:0 chroma averages each 2x2 block's colour and turns red/blue columns purple)."""
    img = np.zeros((60, 108, 3), np.uint8)
    img[:, 0::2] = (200, 30, 30)
    img[:, 1::2] = (30, 30, 200)
    path = tmp_path / "f.mcap"
    with FlightLog(path) as log:
        log.tick(record(0), img, 0)
    [logged] = [v for topic, _, v in FlightReader(path) if topic == FRAME]
    error = np.abs(logged.astype(int) - img).mean()
    assert error < 6.0, error
