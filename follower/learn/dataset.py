"""The dataset: one HDF5 file, one group per recording session (a user), as in DESIGN.md section 4.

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
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from follower.core.types import IMAGE_SHAPE

SCHEMA_VERSION = 1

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


def _attr_value(v):
    """HDF5 attributes hold scalars, strings and arrays; anything else is stored as JSON."""
    if isinstance(v, (str, int, float, bool, np.integer, np.floating, np.ndarray)):
        return v
    return json.dumps(v)


def write_dataset(path: str | Path, sessions: Iterable[Session], attrs: dict | None = None) -> Path:
    """Write sessions (possibly a generator) to `path` atomically. Returns the path."""
    h5py = _h5py()
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    try:
        with h5py.File(partial, "w") as f:
            f.attrs["schema_version"] = SCHEMA_VERSION
            for k, v in (attrs or {}).items():
                f.attrs[k] = _attr_value(v)
            for s in sessions:
                s.validate()
                g = f.create_group(s.name)
                for name in FIELDS:
                    a = getattr(s, name)
                    chunks = (min(len(a), 256), *a.shape[1:]) if len(a) else None
                    g.create_dataset(name, data=a, chunks=chunks)
                for k, v in s.attrs.items():
                    g.attrs[k] = _attr_value(v)
        os.replace(partial, path)
    except OSError as exc:
        partial.unlink(missing_ok=True)
        raise DatasetError(f"{path}: cannot write: {exc.strerror or exc}") from None
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    return path


class Dataset:
    """A validated, read-only view of a dataset file. Arrays load on demand."""

    def __init__(self, path: str | Path):
        h5py = _h5py()
        self.path = Path(path)
        if not self.path.exists():
            raise DatasetError(f"{self.path}: no such file")
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as exc:
            raise DatasetError(f"{self.path}: not a readable HDF5 file (corrupt or truncated?): {exc}") from None
        try:
            self._validate()
        except DatasetError:
            self._file.close()
            raise

    def _validate(self) -> None:
        version = self._file.attrs.get("schema_version")
        if version != SCHEMA_VERSION:
            raise DatasetError(f"{self.path}: schema_version {version!r}, expected {SCHEMA_VERSION}")
        if not self.sessions:
            raise DatasetError(f"{self.path}: holds no sessions")
        for name in self.sessions:
            g = self._file[name]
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

    @property
    def sessions(self) -> list[str]:
        return sorted(self._file.keys())

    @property
    def attrs(self) -> dict:
        return dict(self._file.attrs)

    def __len__(self) -> int:
        return sum(self._file[s]["t"].shape[0] for s in self.sessions)

    def session_length(self, name: str) -> int:
        return self._file[name]["t"].shape[0]

    def read(self, name: str, key: str, index=slice(None)) -> np.ndarray:
        """One array (or rows of it) of one session; errors name the file."""
        try:
            return self._file[name][key][index]
        except (OSError, KeyError) as exc:
            raise DatasetError(f"{self.path}: cannot read {name}/{key}: {exc}") from None

    def session(self, name: str) -> Session:
        arrays = {key: self.read(name, key) for key in FIELDS}
        return Session(name=name, attrs=dict(self._file[name].attrs), **arrays)

    def __iter__(self) -> Iterator[Session]:
        return (self.session(s) for s in self.sessions)

    def test_sessions(self) -> list[str]:
        value = self._file.attrs.get("test_sessions", "[]")
        names = json.loads(value) if isinstance(value, str) else list(value)
        return [n for n in names if n in self._file]

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> "Dataset":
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
    ds: Dataset,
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
