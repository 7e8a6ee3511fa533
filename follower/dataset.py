"""The dataset: one HDF5 file, one group per recording session (a user); the same schema whether the
simulator made it (follower.sim.acquire) or the authors' recordings did (follower.learn.bags).

    /<session>/image     (N, 60, 108, 3) uint8   RGB frames, resized with follower.video.preprocess
    /<session>/pose      (N, 4) float32           head (x, y, z, theta) in the drone's yaw frame
    /<session>/odom      (N, 2) float32           (vx, vy) as the drone reports it (noisy, held at ~5 Hz)
    /<session>/velocity  (N, 2) float32           true (vx, vy), yaw frame
    /<session>/control   (N, 4) float32           labels: controller C(pose, velocity)
    /<session>/t         (N,)   float64           seconds since the session started
    session attributes: user height, headwear, lighting, seed, generator version, ...
    file attributes: schema_version, generator, test_sessions (the default test split), ...

Writing is atomic: sessions stream into `<out>.partial` and the file is renamed into place only when
every session is written, so an interrupted writer leaves either a complete file or none.

Integrity: every array is stored with HDF5's fletcher32 filter (each chunk carries a checksum that
HDF5 checks on every read), the file uses the HDF5 1.10 format, whose metadata (superblock, object
headers, chunk indexes) carry checksums too, and each group's attributes carry a CRC-32 of their
values (attrs_crc32; string attributes live in a heap that has no checksum of its own). A flipped bit
is then a DatasetError naming the session, never silently different data. Files written before this
(no checksums) still read; `Dataset.checksummed` says False and the commands say so. Non-finite
values are refused on write and on read, naming the session and the array.
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from follower.core.jsonable import to_json
from follower.core.types import IMAGE_SHAPE
from follower.files import partial_path, replacing

SCHEMA_VERSION = 1
# The standard unseen-user test set (docs/learning.md) is generated with this seed, kept for testing:
#   follower sim acquire --users 36 --minutes 1 --seed 9001 --test-sessions 0 --out data/test-users.h5
# Training refuses a file made with it, so no model ever sees those people.
TEST_SEED = 9001
# The robustness sets (follower.experiments.robustness) are each made with a seed of their own, kept for
# testing like TEST_SEED: far users, crowds, dark rooms, look-away.
ROBUSTNESS_SEEDS = {"far": 9101, "crowd": 9102, "dark": 9103, "look-away": 9104}
# The `generator` attribute of the files the simulator writes (follower.sim.acquire names itself with it).
SIM_GENERATOR = "follower.sim.acquire"
ATTRS_CRC = "attrs_crc32"  # the attribute holding a group's attribute checksum
# Checksums per chunk (fletcher32) and in the metadata (the 1.10 format; HDF5 >= 1.10 reads it).
LIBVER = ("v110", "latest")

# name -> (trailing shape, dtype)
FIELDS: dict[str, tuple[tuple[int, ...], np.dtype]] = {
    "image": (IMAGE_SHAPE, np.dtype(np.uint8)),
    "pose": ((4,), np.dtype(np.float32)),
    "odom": ((2,), np.dtype(np.float32)),
    "velocity": ((2,), np.dtype(np.float32)),
    "control": ((4,), np.dtype(np.float32)),
    "t": ((), np.dtype(np.float64)),
}


class DatasetError(Exception):
    """A dataset file that cannot be used; the message names the file."""


def held_out(attrs: dict) -> str | None:
    """What a file kept for testing is (the standard test set or a robustness set), or None: no model
    may train on such a file."""
    if attrs.get("generator") != SIM_GENERATOR:
        return None
    seed = int(attrs.get("seed", -1))
    if seed == TEST_SEED:
        return f"the standard unseen-user test set (seed {TEST_SEED})"
    names = {v: k for k, v in ROBUSTNESS_SEEDS.items()}
    return f"the {names[seed]} robustness set (seed {seed})" if seed in names else None


def _h5py():
    try:
        import h5py
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise DatasetError("reading or writing datasets needs h5py: pip install 'follower[sim]'") from exc
    return h5py


@dataclass
class Session:
    """One recording session in memory."""

    name: str
    image: np.ndarray
    pose: np.ndarray
    odom: np.ndarray
    velocity: np.ndarray
    control: np.ndarray
    t: np.ndarray
    attrs: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t)

    def validate(self) -> None:
        n = len(self.t)
        for name, (shape, dtype) in FIELDS.items():
            a = getattr(self, name)
            if a.shape != (n, *shape):
                raise ValueError(f"session {self.name}: {name} has shape {a.shape}, expected {(n, *shape)}")
            if a.dtype != dtype:
                raise ValueError(f"session {self.name}: {name} has dtype {a.dtype}, expected {dtype}")
            bad = non_finite_row(a)
            if bad is not None:
                raise ValueError(f"session {self.name}: {name} holds a NaN or infinite value (row {bad})")


def non_finite_row(a: np.ndarray) -> int | None:
    """The first row of a float array holding a NaN or an infinity, or None."""
    if a.dtype.kind != "f" or not len(a):
        return None
    finite = np.isfinite(a).reshape(len(a), -1).all(axis=1)
    return None if finite.all() else int(np.argmin(finite))


def _canonical(value) -> bytes:
    """Bytes of an attribute's value as h5py reads it back, for the attributes' CRC."""
    if isinstance(value, str):
        return b"s" + value.encode("utf-8", "surrogatepass")
    if isinstance(value, bytes):
        return b"b" + value
    a = np.asarray(value)
    if a.dtype == object:
        return b"o" + repr(a.tolist()).encode()
    return a.dtype.str.encode() + repr(a.shape).encode() + a.tobytes()


def attrs_crc(attrs) -> int:
    """CRC-32 over a group's attributes (names and values), ATTRS_CRC itself excluded."""
    crc = 0
    for key in sorted(k for k in attrs.keys() if k != ATTRS_CRC):
        crc = zlib.crc32(key.encode() + b"\0" + _canonical(attrs[key]) + b"\0", crc)
    return crc


def _seal(attrs) -> None:
    # Computed from the values read back, so the reader's canonical form matches by construction.
    attrs[ATTRS_CRC] = np.uint32(attrs_crc(attrs))


def _attr_value(v):
    """HDF5 attributes hold scalars, strings and arrays; anything else is stored as JSON."""
    if isinstance(v, (str, int, float, bool, np.integer, np.floating, np.ndarray)):
        return v
    return to_json(v)


def write_dataset(path: str | Path, sessions: Iterable[Session], attrs: dict | None = None) -> Path:
    """Write sessions (possibly a generator) to `path` atomically. Returns the path."""
    h5py = _h5py()
    path = Path(path)
    try:
        with replacing(path) as partial, h5py.File(partial, "w", libver=LIBVER) as f:
            f.attrs["schema_version"] = SCHEMA_VERSION
            for k, v in (attrs or {}).items():
                f.attrs[k] = _attr_value(v)
            _seal(f.attrs)
            for s in sessions:
                s.validate()
                g = f.create_group(s.name)
                for name in FIELDS:
                    a = getattr(s, name)
                    chunks = (max(1, min(len(a), 256)), *a.shape[1:])
                    g.create_dataset(name, data=a, chunks=chunks, fletcher32=True)
                for k, v in s.attrs.items():
                    g.attrs[k] = _attr_value(v)
                _seal(g.attrs)
    except OSError as exc:
        partial_path(path).unlink(missing_ok=True)  # the rename itself may be what failed
        raise DatasetError(f"{path}: cannot write: {exc.strerror or exc}") from None
    return path


# What HDF5 raises on a damaged file: a failed checksum or filter is an OSError; damaged structures
# can surface as the others.
_CORRUPT = (OSError, KeyError, RuntimeError, ValueError, TypeError, UnicodeDecodeError)


def _why(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if "checksum" in text.lower() or "filter returned failure" in text.lower():
        return f"checksum mismatch, the file is corrupt ({text})"
    return f"corrupt or unreadable ({type(exc).__name__}: {text})"


class Dataset:
    """A validated, read-only view of a dataset file. Arrays load on demand; every read is checked
    (checksums where the file has them, finite values always) and fails with a DatasetError that
    names the session."""

    def __init__(self, path: str | Path):
        h5py = _h5py()
        self.path = Path(path)
        if not self.path.exists():
            raise DatasetError(f"{self.path}: no such file")
        try:
            self._file = h5py.File(self.path, "r")
        except _CORRUPT as exc:
            raise DatasetError(f"{self.path}: not a readable HDF5 file (corrupt or truncated?): {exc}") from None
        try:
            self._validate()
        except DatasetError:
            self._file.close()
            raise

    def _validate(self) -> None:
        where = "the file's attributes"
        try:
            version = self._file.attrs.get("schema_version")
            if version != SCHEMA_VERSION:
                raise DatasetError(f"{self.path}: schema_version {version!r}, expected {SCHEMA_VERSION}")
            self._check_attrs(self._file.attrs, where)
            where = "the list of sessions"
            self._sessions = sorted(self._file.keys())
            if not self._sessions:
                raise DatasetError(f"{self.path}: holds no sessions")
            self.checksummed = ATTRS_CRC in self._file.attrs
            for name in self._sessions:
                where = f"session {name}"
                g = self._file[name]
                self._check_attrs(g.attrs, where)
                n = None
                for key, (shape, dtype) in FIELDS.items():
                    if key not in g:
                        raise DatasetError(f"{self.path}: session {name} lacks dataset {key!r}")
                    d = g[key]
                    n = d.shape[0] if n is None else n
                    if d.shape != (n, *shape) or d.dtype != dtype:
                        raise DatasetError(
                            f"{self.path}: {name}/{key} is {d.shape} {d.dtype}, expected {(n, *shape)} {dtype}"
                        )
                    self.checksummed = self.checksummed and d.fletcher32
        except _CORRUPT as exc:
            raise DatasetError(f"{self.path}: {where}: {_why(exc)}") from None

    def _check_attrs(self, attrs, where: str) -> None:
        stored = attrs.get(ATTRS_CRC)
        if stored is not None and int(stored) != attrs_crc(attrs):
            raise DatasetError(f"{self.path}: {where}: attribute checksum mismatch, the file is corrupt")

    def integrity_note(self) -> str | None:
        """One line for a file written without checksums (before they were added), else None."""
        if self.checksummed:
            return None
        return (f"{self.path}: written without checksums (an older follower): corruption cannot be detected; "
                "NaN and infinite values still are")

    @property
    def sessions(self) -> list[str]:
        return list(self._sessions)

    @property
    def attrs(self) -> dict:
        try:
            return {k: v for k, v in self._file.attrs.items() if k != ATTRS_CRC}
        except _CORRUPT as exc:
            raise DatasetError(f"{self.path}: the file's attributes: {_why(exc)}") from None

    def __len__(self) -> int:
        return sum(self.session_length(s) for s in self.sessions)

    def session_length(self, name: str) -> int:
        return self._file[name]["t"].shape[0]  # checked by _validate

    def read(self, name: str, key: str, index=slice(None)) -> np.ndarray:
        """One array (or rows of it) of one session; errors name the file and the session. A NaN or
        an infinity (a label, a pose, a time) is refused: nothing downstream can use it."""
        try:
            a = self._file[name][key][index]
        except _CORRUPT as exc:
            raise DatasetError(f"{self.path}: session {name}: cannot read {key}: {_why(exc)}") from None
        bad = non_finite_row(np.atleast_1d(a))
        if bad is not None:
            raise DatasetError(f"{self.path}: session {name}: {key} holds a NaN or infinite value "
                               f"(row {bad} of those read); fix or drop the session")
        return a

    def session_attrs(self, name: str) -> dict:
        """A session's attributes (its per-frame annotations among them) without its arrays."""
        try:
            return {k: v for k, v in self._file[name].attrs.items() if k != ATTRS_CRC}
        except _CORRUPT as exc:
            raise DatasetError(f"{self.path}: session {name}: {_why(exc)}") from None

    def session(self, name: str) -> Session:
        arrays = {key: self.read(name, key) for key in FIELDS}
        return Session(name=name, attrs=self.session_attrs(name), **arrays)

    def __iter__(self) -> Iterator[Session]:
        return (self.session(s) for s in self.sessions)

    def test_sessions(self) -> list[str]:
        value = self._file.attrs.get("test_sessions", "[]")
        try:
            names = json.loads(value) if isinstance(value, str) else list(value)
        except ValueError:
            raise DatasetError(f"{self.path}: attribute test_sessions is not a JSON list: {value!r}") from None
        return [n for n in names if n in self._sessions]

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "Dataset":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class CombinedDataset:
    """Several dataset files read as one, for training on more users than one file holds.

    The first file is the primary one: its sessions keep their names, and the split is its own (its
    test sessions; with val_mode "sessions", the same held-out users as when it is trained on alone),
    so runs on one file and on several validate on the same people. Every other file adds its
    non-test sessions to training, named "<file stem>/<session>". Two files made with the same
    generator seed hold the same people and are refused, as is the standard test set."""

    def __init__(self, paths: Iterable[str | Path]):
        self.parts: list[Dataset] = []
        try:
            for path in paths:
                self.parts.append(Dataset(path))
            if not self.parts:
                raise DatasetError("no dataset files given")
            seen: dict[object, Path] = {}
            stems: set[str] = set()
            for ds in self.parts:
                attrs = ds.attrs
                if held_out(attrs):
                    raise DatasetError(f"{ds.path} is {held_out(attrs)}: never train on it")
                if attrs.get("seed") is not None:
                    people = (attrs.get("generator"), int(attrs["seed"]))
                    if people in seen:
                        raise DatasetError(f"{ds.path} and {seen[people]} were generated with the same seed "
                                           f"({people[1]}): the same people twice")
                    seen[people] = ds.path
                if ds.path.stem in stems:
                    raise DatasetError(f"{ds.path}: another file given is also named {ds.path.stem!r}")
                stems.add(ds.path.stem)
        except BaseException:
            self.close()
            raise
        self.path = self.parts[0].path  # error messages name the primary file
        self._where: dict[str, tuple[Dataset, str]] = {s: (self.parts[0], s) for s in self.parts[0].sessions}
        for ds in self.parts[1:]:
            test = set(ds.test_sessions())
            for s in ds.sessions:
                if s not in test:
                    self._where[f"{ds.path.stem}/{s}"] = (ds, s)

    @property
    def primary(self) -> Dataset:
        return self.parts[0]

    @property
    def extra_sessions(self) -> list[str]:
        """The training sessions the files after the first add."""
        return [s for s, (ds, _) in self._where.items() if ds is not self.parts[0]]

    @property
    def sessions(self) -> list[str]:
        return list(self._where)

    @property
    def attrs(self) -> dict:
        return self.parts[0].attrs

    def session_length(self, name: str) -> int:
        ds, s = self._part(name)
        return ds.session_length(s)

    def read(self, name: str, key: str, index=slice(None)) -> np.ndarray:
        ds, s = self._part(name)
        return ds.read(s, key, index)

    def test_sessions(self) -> list[str]:
        return self.parts[0].test_sessions()

    def _part(self, name: str) -> tuple[Dataset, str]:
        try:
            return self._where[name]
        except KeyError:
            raise DatasetError(f"no session {name!r} in {', '.join(str(d.path) for d in self.parts)}") from None

    def close(self) -> None:
        for ds in self.parts:
            ds.close()

    def __enter__(self) -> "CombinedDataset":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


Index = list[tuple[str, np.ndarray]]  # (session, row indices) pairs


@dataclass(frozen=True)
class Split:
    train: Index
    val: Index
    test: Index

    @staticmethod
    def count(index: Index) -> int:
        return sum(len(rows) for _, rows in index)


def split(
    ds: "Dataset | CombinedDataset",
    *,
    val_frames: int = 13_000,
    val_mode: str = "frames",
    val_sessions: int = 2,
    seed: int = 0,
) -> Split:
    """The paper's split: whole test sessions (the file's `test_sessions`), then validation.

    val_mode "frames" draws `val_frames` frames at random from the training sessions, as the paper
    did (validation frames then have neighbours in training, so it is optimistic); "sessions" holds out
    `val_sessions` whole training sessions instead, which measures generalisation to new users.
    """
    if isinstance(ds, CombinedDataset):  # the primary file's split, then the other files' users to train on
        sp = split(ds.primary, val_frames=val_frames, val_mode=val_mode, val_sessions=val_sessions, seed=seed)
        extra = [(s, np.arange(ds.session_length(s))) for s in ds.extra_sessions]
        return Split(sp.train + extra, sp.val, sp.test)
    test = ds.test_sessions()
    rest = [s for s in ds.sessions if s not in test]
    rng = np.random.default_rng(seed)
    test_index = [(s, np.arange(ds.session_length(s))) for s in test]
    if val_mode == "sessions":
        if len(rest) <= val_sessions:
            raise DatasetError(f"{ds.path}: {len(rest)} training sessions cannot spare {val_sessions} for validation")
        held = set(rng.choice(rest, size=val_sessions, replace=False).tolist())
        train = [(s, np.arange(ds.session_length(s))) for s in rest if s not in held]
        val = [(s, np.arange(ds.session_length(s))) for s in rest if s in held]
        return Split(train, val, test_index)
    if val_mode != "frames":
        raise ValueError(f"val_mode must be 'frames' or 'sessions', got {val_mode!r}")
    sizes = [ds.session_length(s) for s in rest]
    total = sum(sizes)
    n_val = min(val_frames, total // 5)
    chosen = np.zeros(total, dtype=bool)
    chosen[rng.choice(total, size=n_val, replace=False)] = True
    train, val, start = [], [], 0
    for s, n in zip(rest, sizes):
        mask = chosen[start : start + n]
        train.append((s, np.flatnonzero(~mask)))
        val.append((s, np.flatnonzero(mask)))
        start += n
    return Split(train, val, test_index)
