"""A frame's render time, painted below the picture by a simulated camera and read back by the daemon,
so that glass-to-command latency and frame ages are measured, not estimated.

Geometry: a strip of STRIP_ROWS rows is appended BELOW the picture (a 216x120 render is sent as
216x136). The reader crops exactly those rows away before preprocessing, so the policy gets the very
picture it would get without a time code, resized the same way. (H.264 codes 16-row macroblocks: the
picture's last 8 rows share one with the strip's first 8, where an encoder would otherwise pad; their
compression noise differs slightly, their geometry not at all.)

Code: 2 rows of CELL x CELL cells, black or white (they survive H.264 and 4:2:0 chroma), row-major:
8 sync bits, the render time in whole milliseconds modulo 2**32 (32 bits, least significant first),
and a CRC-8 of those 4 bytes. A cell reads only if its centre is clearly dark or bright; a strip reads
only if every cell does, the sync matches and the CRC checks, so a real camera's pixels (or a
corrupted strip) are never taken for a time; with about 2**-16 of the random-bit patterns passing on
top of the all-cells-clear test. The time is unwrapped next to the reader's clock: the writer and the
reader must share the clock (CLOCK_MONOTONIC, the same on every process of one host).
"""

from __future__ import annotations

import numpy as np

STRIP_ROWS = 16
CELL = 8
SYNC = 0b10110010
_BITS = 8 + 32 + 8
MIN_WIDTH = CELL * -(-_BITS // (STRIP_ROWS // CELL))  # 192: 24 cells per row
_WRAP = 1 << 32
_DARK, _BRIGHT = 64, 191  # a cell's centre must be below or above these to read as 0 or 1


def _crc8(data: bytes) -> int:
    crc = 0
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x07) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def _bits(ms: int) -> list[int]:
    ms %= _WRAP
    word = SYNC | ms << 8 | _crc8(ms.to_bytes(4, "little")) << 40
    return [word >> i & 1 for i in range(_BITS)]


def _cells(width: int) -> list[tuple[int, int]]:
    """(row, column) of the top-left pixel of each bit's cell, inside the strip."""
    per_row = width // CELL
    return [(i // per_row * CELL, i % per_row * CELL) for i in range(_BITS)]


def stamp(picture: np.ndarray, t: float) -> np.ndarray:
    """`picture` (H, W, 3) uint8 with the strip coding time `t` (seconds) appended below: (H+16, W, 3)."""
    height, width = picture.shape[:2]
    if picture.ndim != 3 or picture.dtype != np.uint8 or width < MIN_WIDTH:
        raise ValueError(f"expected an (H, W>={MIN_WIDTH}, 3) uint8 picture, got {picture.shape} {picture.dtype}")
    strip = np.zeros((STRIP_ROWS, width, picture.shape[2]), np.uint8)
    for bit, (row, column) in zip(_bits(round(t * 1000.0)), _cells(width)):
        if bit:
            strip[row : row + CELL, column : column + CELL] = 255
    return np.concatenate([picture, strip])


def split(frame: np.ndarray) -> tuple[np.ndarray, int | None]:
    """(the picture without the strip, the coded milliseconds modulo 2**32 or None if it does not read)."""
    if frame.ndim != 3 or frame.shape[0] <= STRIP_ROWS:
        raise ValueError(f"a time-coded frame has more than {STRIP_ROWS} rows, got {frame.shape}")
    picture, strip = frame[:-STRIP_ROWS], frame[-STRIP_ROWS:]
    if strip.shape[1] < MIN_WIDTH:
        return picture, None
    word = 0
    for i, (row, column) in enumerate(_cells(strip.shape[1])):
        centre = float(strip[row + 2 : row + CELL - 2, column + 2 : column + CELL - 2].mean())
        if _DARK <= centre <= _BRIGHT:
            return picture, None
        word |= (centre > _BRIGHT) << i
    ms = word >> 8 & (_WRAP - 1)
    if word & 0xFF != SYNC or word >> 40 != _crc8(ms.to_bytes(4, "little")):
        return picture, None
    return picture, ms


def unwrap(ms: int, near: float) -> float:
    """The time (seconds) coded as `ms` modulo 2**32 that is nearest to `near` (the reader's clock)."""
    behind = (round(near * 1000.0) - ms) % _WRAP
    if behind >= _WRAP // 2:
        behind -= _WRAP
    return (round(near * 1000.0) - behind) / 1000.0
