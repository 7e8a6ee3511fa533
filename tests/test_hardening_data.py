"""Issue 10, "data integrity": a damaged dataset is detected on read, naming the session; NaN and
infinite values are refused by `train` and `experiments r2`, naming the session; every JSON file the
project writes is strict JSON; `replay` says when a flight log was cut short and how many ticks it
recovered. Bytes are flipped and logs cut at generated places, in real files."""

from __future__ import annotations

import ast
import io
import json
import math
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

h5py = pytest.importorskip("h5py")

from follower.cli import main  # noqa: E402
from follower.dataset import FIELDS, Dataset, DatasetError, write_dataset  # noqa: E402
from follower.learn.toydata import toy_session, write_toy_dataset  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ROOT / "policies"
pytestmark = pytest.mark.timeout(120)
FLOATS = [k for k, (_, dtype) in FIELDS.items() if dtype.kind == "f"]


def cli(argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def read_everything(path) -> dict:
    """All a reader can get from the file: arrays, attributes, the test split."""
    with Dataset(path) as ds:
        got = {"attrs": {k: repr(v) for k, v in ds.attrs.items()}, "test": ds.test_sessions()}
        for s in ds:
            got[s.name] = ({k: getattr(s, k).tobytes() for k in FIELDS}, {k: repr(v) for k, v in s.attrs.items()})
    return got


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    path = write_toy_dataset(tmp_path_factory.mktemp("toy") / "toy.h5", sessions=2, frames=4)
    return path, path.read_bytes(), read_everything(path)


# -- corruption ---------------------------------------------------------------------------------


def flipped(toy, tmp_path, offset: int, mask: int) -> Path:
    _, data, _ = toy
    b = bytearray(data)
    b[offset % len(b)] ^= mask
    out = tmp_path / "flipped.h5"
    out.write_bytes(bytes(b))
    return out


def detected_or_harmless(toy, path: Path) -> bool:
    """A damaged byte is a DatasetError naming the file (and the session, for a session's bytes),
    or it changed nothing a reader can see (free space in the file). Never silently other data."""
    try:
        got = read_everything(path)
    except DatasetError as exc:
        assert str(exc).startswith(str(path)), exc
        assert len(str(exc).splitlines()) == 1
        return True
    assert got == toy[2], "a flipped byte changed the data without an error"
    return False


def test_every_region_of_the_file_is_checked(toy, tmp_path):
    _, data, _ = toy
    offsets = range(0, len(data), 331)  # a sweep over the whole file: header, metadata, chunks, heaps
    detected = 0
    for offset in offsets:
        try:
            detected += detected_or_harmless(toy, flipped(toy, tmp_path, offset, 0x5A))
        except AssertionError:
            raise AssertionError(f"byte {offset} of {len(data)}") from None
    assert detected > 0.8 * len(offsets)  # nearly all of the file is data and metadata


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(offset=st.integers(min_value=0, max_value=10**7), mask=st.integers(min_value=1, max_value=255))
def test_a_flipped_byte_is_detected_or_harmless(toy, tmp_path, offset, mask):
    detected_or_harmless(toy, flipped(toy, tmp_path, offset, mask))


@pytest.mark.parametrize("session,key", [("s00", "image"), ("s01", "control"), ("s01", "odom"), ("s00", "pose")])
def test_a_damaged_array_names_its_session(toy, tmp_path, session, key):
    path, data, _ = toy
    with h5py.File(path, "r") as f:
        info = f[session][key].id.get_chunk_info(0)
    out = flipped(toy, tmp_path, info.byte_offset + info.size // 2, 0x01)
    with Dataset(out) as ds:  # the metadata is intact: the file opens
        with pytest.raises(DatasetError, match=f"session {session}: cannot read {key}: checksum mismatch"):
            ds.read(session, key)
    code, _, err = cli(["experiments", "r2", "--data", out, "--policies", POLICIES / "a3", "--split", "all",
                        "--out", tmp_path / "r2"])
    assert code == 2 and len(err.splitlines()) == 1, err
    assert f"session {session}" in err and "Traceback" not in err


def test_old_files_without_checksums_still_read_and_say_so(tmp_path, capsys):
    old = tmp_path / "old.h5"
    with h5py.File(old, "w") as f:  # how files were written before checksums: no filter, the old format
        f.attrs["schema_version"] = 1
        f.attrs["test_sessions"] = '["s01"]'
        for i, name in enumerate(["s00", "s01"]):
            s = toy_session(name, 3, i)
            g = f.create_group(name)
            for k in FIELDS:
                g.create_dataset(k, data=getattr(s, k))
    with Dataset(old) as ds:
        assert not ds.checksummed
        assert "without checksums" in ds.integrity_note()
        assert ds.read("s00", "control").shape == (3, 4)
    new = write_toy_dataset(tmp_path / "new.h5", sessions=2, frames=3)
    with Dataset(new) as ds:
        assert ds.checksummed and ds.integrity_note() is None
    from follower.commands.learn import warn_unchecked

    warn_unchecked(old)
    assert capsys.readouterr().err.count("without checksums") == 1


# -- NaN and infinite values ----------------------------------------------------------------------


def poison(src: Path, dst: Path, session: str, key: str, row: int, value: float) -> Path:
    dst.write_bytes(src.read_bytes())
    with h5py.File(dst, "r+") as f:  # HDF5 rewrites the chunk with a fresh checksum: only the value is bad
        d = f[session][key]
        a = d[...]
        a.reshape(len(a), -1)[row % len(a), 0] = value
        d[...] = a
    return dst


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(session=st.sampled_from(["s00", "s01"]), key=st.sampled_from(FLOATS), row=st.integers(0, 3),
       value=st.sampled_from([math.nan, math.inf, -math.inf]))
def test_non_finite_values_are_refused_naming_the_session(toy, tmp_path, session, key, row, value):
    bad = poison(toy[0], tmp_path / "bad.h5", session, key, row, value)
    with Dataset(bad) as ds:
        with pytest.raises(DatasetError, match=f"session {session}: {key} holds a NaN or infinite value"):
            for s in ds.sessions:
                for k in FIELDS:
                    ds.read(s, k)


@pytest.mark.parametrize("session,argv", [  # train reads the training sessions, r2 the test session s01
    ("s00", ["train", "--model", "m3", "--data", "BAD", "--out", "RUN", "--no-progress"]),
    ("s00", ["train", "--model", "m2", "--data", "BAD", "--out", "RUN", "--no-progress"]),
    ("s01", ["experiments", "r2", "--data", "BAD", "--policies", POLICIES / "a3", "--out", "RUN"]),
], ids=["train m3", "train m2", "r2"])
def test_train_and_r2_refuse_nan_labels_naming_the_session(toy, tmp_path, session, argv):
    bad = poison(toy[0], tmp_path / "bad.h5", session, "control", 2, math.nan)
    argv = [bad if a == "BAD" else tmp_path / "run" if a == "RUN" else a for a in argv]
    code, out, err = cli(argv)
    assert code == 2, err
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert f"session {session}: control holds a NaN" in err
    assert not (tmp_path / "run" / "r2.json").exists()


def test_writers_refuse_non_finite_values(tmp_path):
    s = toy_session("s07", 3, 0)
    s.control[1, 2] = np.nan
    with pytest.raises(ValueError, match="session s07: control holds a NaN"):
        write_dataset(tmp_path / "x.h5", [s])
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "x.h5.partial").exists()


# -- strict JSON ----------------------------------------------------------------------------------


def strict_loads(text: str):
    def refuse(name):
        raise ValueError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


leaves = st.one_of(st.floats(), st.integers(), st.booleans(), st.none(), st.text(max_size=5),
                   st.floats(width=32).map(np.float32), st.floats().map(np.float64),
                   st.lists(st.floats(), max_size=3).map(np.array))
values = st.recursive(leaves, lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=3), inner, max_size=3)
                      | st.tuples(inner, inner), max_leaves=12)


@settings(max_examples=200, deadline=None)
@given(values)
def test_to_json_is_strict_and_maps_non_finite_to_null(obj):
    from follower.core.jsonable import dumps, to_json

    for text in (to_json(obj), to_json(obj, indent=2), dumps(obj).decode()):
        strict_loads(text)
    parsed = strict_loads(to_json([obj]))[0]

    def same(a, b):
        if isinstance(a, (float, np.floating)):
            return b is None if not math.isfinite(a) else math.isclose(float(a), b, rel_tol=1e-6, abs_tol=1e-30)
        if isinstance(a, np.ndarray):
            return same(a.tolist(), b)
        if isinstance(a, (list, tuple)):
            return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
        if isinstance(a, dict):
            return list(b) == [str(k) for k in a] and all(same(v, b[str(k)]) for k, v in a.items())
        return a == b

    assert same(obj, parsed)


# json.dumps calls reviewed as unable to meet a float (names, schema constants, strings); every other
# call must be follower.core.jsonable (or pass allow_nan=False). A new call site fails here until reviewed.
REVIEWED = {
    "follower/core/jsonable.py": "the strict encoder itself",
    "follower/daemon/flightlog.py": "the JSON schemas, constants",
    "follower/daemon/topics.py": "the JSON schemas, constants",
    "follower/daemon/console.py": "the client's request, whose values `follower console` keeps finite",
    "follower/policy/manifest.py": "TOML keys and strings",
    "follower/sim/acquire.py": "lists of names",
    "follower/learn/bags.py": "the list of test session names",
    "follower/learn/toydata.py": "the list of test session names",
    "follower/links/bebop/discovery.py": "the Bebop's discovery handshake: strings and integers",
    "follower/testing.py": "the console fuzzer's requests, malformed on purpose (moved from bench/)",
}


def test_every_json_writer_is_strict():
    loose = []
    for path in sorted((ROOT / "follower").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr in ("dumps", "dump")
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "json"):
                strict = any(k.arg == "allow_nan" and isinstance(k.value, ast.Constant) and k.value.value is False
                             for k in node.keywords)
                if not strict and rel not in REVIEWED:
                    loose.append(f"{rel}:{node.lineno}")
    assert not loose, "json.dumps without allow_nan=False (use follower.core.jsonable.to_json):\n" + "\n".join(loose)


def test_r2_files_are_strict_json_when_an_r2_does_not_exist(tmp_path):
    from follower.learn.evaluation import Evaluation, write

    # R² is NaN for a label without variance; an RMSE is infinite for a policy that diverged.
    nan = {"ax": math.nan, "ay": 0.5, "vz": math.nan, "wz": -0.25}
    inf = {"ax": math.inf, "ay": 0.5, "vz": -math.inf, "wz": -0.25}
    ev = Evaluation(frames=3, sessions=["s01"], r2={"A1": dict(nan), "mean": dict(nan)},
                    rmse={"A1": dict(inf), "mean": dict(inf)}, policies={"A1": "policies/a1"})
    write(ev, tmp_path)
    for name in ("r2.json", "r2-details.json"):
        parsed = strict_loads((tmp_path / name).read_text())
        r2 = parsed if name == "r2.json" else parsed["r2"]
        assert r2["A1"] == {"ax": None, "ay": 0.5, "vz": None, "wz": -0.25}
    assert strict_loads((tmp_path / "r2-details.json").read_text())["rmse"]["A1"]["vz"] is None


# -- truncated flight logs ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """A real flight log: 60 ticks with frames, a chunk every 5 ticks (as a 30 Hz flight every ~0.17 s)."""
    from follower.daemon.flightlog import FlightLog

    path = tmp_path_factory.mktemp("flight") / "flight.mcap"
    rng = np.random.default_rng(0)
    with FlightLog(path, frames=True, flush_interval=4.5 / 30) as log:
        for i in range(60):
            record = {"tick": i, "t": i / 30, "policy": "a2", "state": "engaged", "odom": [0.1, -0.1],
                      "raw": [0.0, 0.1, 0.0, -0.1], "command": [0.0, 0.1, 0.0, -0.1]}
            log.tick(record, rng.integers(0, 255, (60, 108, 3), dtype=np.uint8), int(i * 1e9 / 30))
    return path


def recovered(path: Path) -> tuple[int, bool, str | None]:
    from follower.commands.replay import ticks_with_frames
    from follower.daemon.flightlog import FlightReader

    reader = FlightReader(path)
    pairs, ticks = ticks_with_frames(reader)
    return ticks, reader.complete, reader.stopped


def test_truncated_logs_recover_their_complete_chunks(flight, tmp_path):
    data = flight.read_bytes()
    assert recovered(flight)[:2] == (60, True)
    counts = []
    for cut in sorted({*range(0, len(data), max(1, len(data) // 150)), len(data) - 1, len(data) - 8}):
        part = tmp_path / "cut.mcap"
        part.write_bytes(data[:cut])
        ticks, complete, _ = recovered(part)
        assert not complete, cut
        assert 0 <= ticks <= 60
        counts.append(ticks)
    assert counts == sorted(counts)  # more bytes never recover fewer ticks
    assert counts[-1] == 60 and 0 < counts[len(counts) // 2] < 60  # chunk by chunk


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fraction=st.floats(min_value=0.0, max_value=0.999))
def test_replay_says_the_log_was_truncated_and_how_many_ticks_it_recovered(flight, tmp_path, fraction):
    data = flight.read_bytes()
    part = tmp_path / "cut.mcap"
    part.write_bytes(data[: int(fraction * len(data))])
    ticks = recovered(part)[0]
    code, out, err = cli(["replay", part, "--policy", "a2", "--policies", POLICIES])
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert "truncated" in err and f"recovered {ticks} ticks" in err, err
    if ticks:
        assert code == 0 and f"over {ticks} ticks" in out
    else:
        assert code == 2 and err.startswith("error:")


def test_replay_of_a_complete_log_says_nothing_about_truncation(flight):
    code, out, err = cli(["replay", flight, "--policy", "a2", "--policies", POLICIES])
    assert code == 0 and err == "" and "over 60 ticks" in out
