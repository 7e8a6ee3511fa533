"""Issue 10, the flight log: no disk condition stops the control loop.

The bad conditions are made, not listed: a real file whose disk "fills" (ENOSPC, EIO, EROFS, EFBIG,
EDQUOT) after any number of bytes (Hypothesis picks the number), /dev/full, the log's directory
removed or chmod'ed mid-flight, a disk whose writes sleep, a log directory that cannot be created,
a start that fails after the log was opened. In each the tick rate and the commands are those of a
flight without the failure, the failure is logged once and shown in the status, and what was
written reads back.

(The tests run as root here, so a chmod does not stop a write; a read-only remount, which does, is
injected as EROFS from the file object under the writer: FlightLog's `open_stream` seam.)
"""

from __future__ import annotations

import asyncio
import errno
import functools
import logging
import os
import shutil
import socket
import stat
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from follower.cli import main
from follower.config import parse_config
from follower.daemon.clock import MonotonicClock
from follower.daemon.flightlog import TICK, FlightLog, FlightReader, _Unbuffered
from follower.daemon.outlet import Outlet
from follower.daemon.runtime import Daemon
from follower.daemon.topics import FRAME, encode_tick_messages
from follower.sim.devices import simulated_world
from follower.sim.render import Renderer
from tests.simflight import TruePosePolicy, make_flight
from tests.sockets import free_port

pytestmark = pytest.mark.timeout(120)

ROOT = Path(__file__).resolve().parents[1]
NS = 1_000_000_000
ERRNOS = (errno.ENOSPC, errno.EIO, errno.EROFS, errno.EFBIG, errno.EDQUOT)


class FailingFile(_Unbuffered):
    """A real file on a disk that takes `budget` bytes and then fails every write with `code`
    (the write that crosses the limit is written in part first, as a full disk does)."""

    def __init__(self, path, fsync, *, budget: int, code: int):
        super().__init__(path, fsync)
        self.budget, self.code = budget, code

    def write(self, data) -> int:
        room = self.budget - self.position
        if len(data) > room:
            if room > 0:
                super().write(bytes(memoryview(data)[:room]))
            raise OSError(self.code, os.strerror(self.code))
        return super().write(data)


class SlowFile(_Unbuffered):
    """A real file on a disk whose every write takes `delay` seconds (a dying SD card, a stalled NFS)."""

    def __init__(self, path, fsync, *, delay: float):
        super().__init__(path, fsync)
        self.delay = delay

    def write(self, data) -> int:
        time.sleep(self.delay)
        return super().write(data)


class Errors(logging.Handler):
    """The daemon's ERROR lines."""

    def __init__(self):
        super().__init__(logging.ERROR)
        self.lines: list[str] = []

    def emit(self, record):
        self.lines.append(record.getMessage())

    def __enter__(self):
        logging.getLogger("follower").addHandler(self)
        return self

    def __exit__(self, *exc):
        logging.getLogger("follower").removeHandler(self)


def frame_for(k: int) -> np.ndarray:
    yy, xx = np.mgrid[0:60, 0:108]
    return np.stack([(xx * 2 + k) % 256, (yy * 4) % 256, np.full_like(xx, (k * 7) % 200 + 20)], -1).astype(np.uint8)


# 60 ticks of a flight as the daemon encodes them (2 s at 30 Hz).
BATCHES = [(encode_tick_messages({"tick": k, "state": "engaged", "policy": "a1", "pose": [1.5, 0.0, 0.0, 0.0],
                                  "command": [0.1, 0.0, 0.0, 0.0]}, frame_for(k), k * NS // 30), k * NS // 30)
           for k in range(60)]


def ticks_in(path: Path) -> tuple[list[int], FlightReader]:
    reader = FlightReader(path, decode_frames=False)
    return [v["tick"] for topic, _, v in reader if topic == TICK], reader


def full_size() -> int:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "f.mcap"
        outlet = Outlet("flight log", FlightLog(path, flush_interval=0.2))
        for batch in BATCHES:
            outlet.put(*batch)
        assert outlet.close()
        return path.stat().st_size


FULL_SIZE = full_size()


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(budget=st.one_of(st.integers(0, 600), st.integers(0, FULL_SIZE + 100)), code=st.sampled_from(ERRNOS))
def test_a_disk_failing_after_any_number_of_bytes(budget, code):
    with tempfile.TemporaryDirectory() as d, Errors() as errors:
        path = Path(d) / "f.mcap"
        try:
            log = FlightLog(path, flush_interval=0.2, open_stream=functools.partial(FailingFile, budget=budget, code=code))
        except OSError as exc:  # the header did not fit: `follower run` exits 2 on this
            assert exc.errno == code and not path.exists()  # no empty log left behind
            return
        outlet = Outlet("flight log", log)
        worst = 0.0
        for batch in BATCHES:
            t0 = time.perf_counter()
            assert outlet.put(*batch) in (True, False)  # never raises
            worst = max(worst, time.perf_counter() - t0)
        outlet.close()
        failed = budget < FULL_SIZE
        assert (outlet.error is not None) == failed
        assert worst < 0.05  # the caller never waited on the disk
        ticks, reader = ticks_in(path)
        assert ticks == list(range(len(ticks)))  # what was written reads back, a prefix, nothing torn
        if failed:
            assert os.strerror(code) in outlet.error and outlet.status()["state"] == "failed"
            assert len([line for line in errors.lines if "flight log failed" in line]) == 1  # said once
            assert not reader.complete
        else:
            assert ticks == list(range(60)) and reader.complete and not errors.lines


def test_dev_full_at_start_is_an_oserror_and_leaves_the_device_alone():
    with pytest.raises(OSError) as exc:
        FlightLog("/dev/full")
    assert exc.value.errno == errno.ENOSPC
    assert stat.S_ISCHR(os.stat("/dev/full").st_mode)


def test_a_blocked_disk_drops_frames_first_and_never_blocks_the_caller(tmp_path):
    release = threading.Event()
    log = FlightLog(tmp_path / "f.mcap", flush_interval=0.2)
    outlet = Outlet("flight log", _HangOnWrite(log, release), maxsize=32)
    worst = 0.0
    for k in range(600):  # 20 s of ticks against a disk that takes none of them
        batch, t = BATCHES[k % 60]
        batch = [(topic, data) if topic != TICK else (TICK, b'{"tick":%d}' % k) for topic, data in batch]
        t0 = time.perf_counter()
        outlet.put(batch, k * NS // 30)
        worst = max(worst, time.perf_counter() - t0)
    status = outlet.status()
    assert worst < 0.05 and status["dropped"] > 0 and status["queued"] <= 32
    release.set()
    assert outlet.close(timeout=20)
    topics = [topic for topic, _, _ in FlightReader(tmp_path / "f.mcap", decode_frames=False)]
    ticks, reader = ticks_in(tmp_path / "f.mcap")
    assert reader.complete and ticks == sorted(ticks) and len(set(ticks)) == len(ticks)
    # Frames went first: more ticks than frames survived.
    assert topics.count(TICK) > topics.count(FRAME)


class _HangOnWrite:
    """A sink whose writes wait until `release` (a disk that stops answering)."""

    def __init__(self, log: FlightLog, release: threading.Event):
        self.log, self.release, self.topics = log, release, log.topics

    def write(self, messages, t):
        self.release.wait(30)
        self.log.write(messages, t)

    def close(self):
        self.log.close()

    def abandon(self):
        self.log.abandon()


# -- the daemon, flying the simulated world ------------------------------------------------------


@pytest.fixture(scope="module")
def renderer():
    r = Renderer()
    yield r
    r.close()


def config():
    return parse_config({"daemon": {"inference_deadline_ms": 1000}, "policies": {"load": ["truth"], "active": "truth"}})


SECONDS = 3.0
TICKS = 90


def fly(renderer, flight_log=None, seconds=SECONDS, actions=()):
    """Engaged from 0.5 s on the virtual clock; returns the daemon, its records and its last status."""
    flight, clock, camera, link = make_flight(renderer, 0)
    records = []
    daemon = Daemon(config(), camera, link, {"truth": TruePosePolicy(flight)}, clock, flight_log=flight_log,
                    on_tick=records.append)
    status = {}

    asyncio.run(daemon.fly(seconds, [(0.5, "engage"), *actions, (seconds - 0.1, lambda: status.update(daemon.status()))]))
    return daemon, records, status


def flown(records):
    return [(r.tick, r.state, r.command) for r in records]


@pytest.fixture(scope="module")
def baseline(renderer, tmp_path_factory):
    """The flight with a healthy log: what every other flight must send, and the size of its log."""
    path = tmp_path_factory.mktemp("baseline") / "f.mcap"
    daemon, records, status = fly(renderer, FlightLog(path))
    assert len(records) == TICKS and sum(r.state == "engaged" for r in records) > 50
    assert status["flight_log"]["state"] == "writing" and status["flight_log"]["dropped"] == 0
    ticks, reader = ticks_in(path)
    assert reader.complete and ticks == list(range(TICKS))
    return flown(records), path.stat().st_size


@pytest.mark.parametrize("code, fraction", [(errno.ENOSPC, 0.0), (errno.EIO, 0.4), (errno.EROFS, 0.8)])
def test_a_disk_failing_mid_flight_changes_nothing_the_vehicle_gets(renderer, baseline, tmp_path, code, fraction):
    commands, size = baseline
    path = tmp_path / "f.mcap"
    budget = 600 + int(fraction * size)  # 600: past the header, so the flight starts
    log = FlightLog(path, open_stream=functools.partial(FailingFile, budget=budget, code=code))
    with Errors() as errors:
        daemon, records, status = fly(renderer, log)
    assert flown(records) == commands  # every tick, the same states and the same commands
    assert daemon.stats.deadline_misses == 0
    final = daemon.outlets["flight log"].status()
    assert final["state"] == "failed" and os.strerror(code) in final["error"]
    if fraction < 0.5:  # failed in flight: the console's status says so
        assert status["flight_log"]["state"] == "failed" and status["flight_log"]["error"] == final["error"]
    assert len([line for line in errors.lines if "flight log failed" in line]) == 1
    ticks, _ = ticks_in(path)
    assert ticks == list(range(len(ticks))) and len(ticks) < TICKS


def test_the_log_directory_removed_mid_flight(renderer, baseline, tmp_path):
    d = tmp_path / "flights"
    d.mkdir()
    log = FlightLog(d / "f.mcap")
    with Errors() as errors:
        daemon, records, status = fly(renderer, log, actions=[(1.5, lambda: shutil.rmtree(d))])
    assert flown(records) == baseline[0]
    assert status["flight_log"]["state"] == "failed" and "deleted" in status["flight_log"]["error"]
    assert len([line for line in errors.lines if "flight log failed" in line]) == 1
    assert not d.exists()


def test_the_log_directory_made_read_only_mid_flight(renderer, baseline, tmp_path):
    # An open file stays writable after chmod (and root ignores modes): the log goes on, complete.
    d = tmp_path / "flights"
    d.mkdir()
    log = FlightLog(d / "f.mcap")
    try:
        daemon, records, status = fly(renderer, log, actions=[(1.5, lambda: d.chmod(0o500)),
                                                              (1.6, lambda: (d / "f.mcap").chmod(0o400))])
    finally:
        d.chmod(0o700)
    assert flown(records) == baseline[0]
    assert status["flight_log"]["state"] == "writing"
    ticks, reader = ticks_in(d / "f.mcap")
    assert reader.complete and ticks == list(range(TICKS))


def test_a_slow_disk_does_not_delay_the_tick_on_the_wall_clock(renderer, tmp_path):
    """Each write sleeps 0.2 s: written from the tick, every flush would make ticks late and skip slots."""
    clock = MonotonicClock()
    flight, camera, link = simulated_world(0, clock, renderer)
    path = tmp_path / "f.mcap"
    log = FlightLog(path, open_stream=functools.partial(SlowFile, delay=0.2))
    records = []
    daemon = Daemon(config(), camera, link, {"truth": TruePosePolicy(flight)}, clock, flight_log=log,
                    on_tick=records.append)

    asyncio.run(daemon.fly(3.0))
    late = np.array([r.late_ms for r in records])
    # Written on the tick, each flush (a chunk and its indexes: 5 writes, >= 1 s) would stall the loop:
    # about 2.5 ticks a second (bench/flightlog_slow_disk.py). The bounds leave room for a loaded CPU.
    assert len(records) + daemon.stats.deadline_misses == 90
    assert len(records) >= 60 and np.median(late) < 20.0 and late.max() < 400.0, (daemon.stats, late.max())
    assert any(r.state == "engaged" for r in records)
    ticks, _ = ticks_in(path)  # what reached the disk reads back, in order
    assert ticks == list(range(len(ticks))) and len(ticks) >= 30


# -- start ------------------------------------------------------------------------------------------


def write_config(tmp_path: Path, log_dir: Path, command_port: int | None = None) -> Path:
    command_port = command_port or free_port()
    path = tmp_path / "daemon.toml"
    path.write_text(
        f'[policies]\ndir = "{ROOT / "policies"}"\nload = ["a1"]\nactive = "a1"\n'
        f'[console]\ncommand = "tcp://127.0.0.1:{command_port}"\nstatus = "tcp://127.0.0.1:{free_port()}"\n'
        'unauthenticated_loopback = true\n'
        f'[log]\ndir = "{log_dir}"\n'
    )
    return path


@pytest.mark.parametrize("under", ["file", "device"])
def test_a_log_directory_that_cannot_be_created_is_one_line_and_exit_2(tmp_path, capsys, under):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    log_dir = (blocker if under == "file" else Path("/dev/null")) / "flights"
    cfg = write_config(tmp_path, log_dir)
    assert main(["config", "check", "--no-ports", str(cfg)]) == 2  # the default console port may be held
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "log.dir" in err and "not a directory" in err
    assert main(["run", "--config", str(cfg), "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if line.startswith("error:")]
    assert len(errors) == 1 and "log.dir" in errors[0] and "Traceback" not in "\n".join(err)


def test_a_failed_start_leaves_no_empty_flight_log(tmp_path, capsys):
    log_dir = tmp_path / "flights"
    with socket.socket() as taken:  # the console's port is taken: the start fails after the log was opened
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        cfg = write_config(tmp_path, log_dir, command_port=taken.getsockname()[1])
        assert main(["run", "--config", str(cfg), "--duration", "1"]) == 2
    assert "cannot start" in capsys.readouterr().err
    assert list(log_dir.glob("*.mcap")) == []
