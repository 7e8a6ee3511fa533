"""Argument types and the parser every `follower` command uses: one home for what a good argument is.

A bad argument is refused while the command line is parsed, before anything starts: one line on
stderr and exit 2. The types are small callables that carry their bounds, so the tests can read them
(tests/test_hardening_cli.py generates values outside every option's range from them):

    Number(float, 0, 3600, "s", above=True)   a finite number in (0, 3600]
    InputFile()                               an existing, readable regular file (no FIFO, device, folder)
    InputDir(), InputPath()                   an existing folder; a regular file or a folder
    OutputFile()                              a file to write: its folder exists and is writable
    OutputDir("summary.json", ...)            a folder to write (created with its parents) and what goes in it
    Endpoint()                                a ZMQ endpoint: tcp://HOST:PORT, ipc://PATH, inproc://NAME

An output that already exists is not replaced unless the command's --force is given
(check_outputs, called by follower.cli.main once the arguments are parsed).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import stat
import tempfile
from pathlib import Path

MAX_PORT = 65535
MAX_SEED = 2**32 - 1  # non-negative (numpy refuses negative seeds), and 32 bits every seeder we use takes


class Parser(argparse.ArgumentParser):
    """argparse with usage errors on one line (no usage block): `follower demo: error: ...`, exit 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())}\n")

    def add_argument(self, *args, **kwargs):
        # --help states every number's range, from the type that enforces it.
        t = kwargs.get("type")
        if isinstance(t, Number) and kwargs.get("help") != argparse.SUPPRESS:
            kwargs["help"] = "; ".join(filter(None, [kwargs.get("help"), t.range_text()]))
        return super().add_argument(*args, **kwargs)

    def _get_values(self, action, arg_strings):
        # Python < 3.12 drops a value that is exactly '--' (`--seed=--`) and stores [] unchecked.
        if arg_strings == ["--"] and action.option_strings:
            self.error(f"argument {'/'.join(action.option_strings)}: expected a value, got '--'")
        return super()._get_values(action, arg_strings)


def _refuse(message: str):
    raise argparse.ArgumentTypeError(message)


def _shown(text: str) -> str:
    return repr(text if len(text) <= 40 else text[:40] + "...")


class Number:
    """A finite int or float in [lo, hi] (`above`: lo itself excluded); refuses NaN, inf and text."""

    def __init__(self, kind: type, lo: float, hi: float, unit: str = "", *, above: bool = False):
        self.kind, self.lo, self.hi, self.unit, self.above = kind, lo, hi, unit, above
        self.__name__ = kind.__name__  # argparse names the type in some messages

    def range_text(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        what = "an integer" if self.kind is int else "a number"
        lo, hi = (f"{self.lo:g}", f"{self.hi:g}") if self.kind is float else (str(self.lo), str(self.hi))
        return f"{what} {'above' if self.above else 'at least'} {lo} and at most {hi}{unit}"

    def __call__(self, text: str):
        try:
            value = self.kind(text.strip())
        except ValueError:
            _refuse(f"{_shown(text)}: expected {self.range_text()}")
        nan_or_inf = self.kind is float and not math.isfinite(value)
        if nan_or_inf or value < self.lo or value > self.hi or (self.above and value == self.lo):
            _refuse(f"{_shown(text)}: expected {self.range_text()}")
        return value

    def __repr__(self) -> str:
        return f"Number({self.range_text()})"


def seconds(lo: float, hi: float, *, above: bool = True) -> Number:
    return Number(float, lo, hi, "s", above=above)


def count(lo: int = 1, hi: int = 10**9) -> Number:
    return Number(int, lo, hi)


SEED = Number(int, 0, MAX_SEED)
PORT = Number(int, 1, MAX_PORT)
TIMEOUT = seconds(0, 3600)


def _kind_of(st: os.stat_result) -> str:
    mode = st.st_mode
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "a device"
    return "a socket" if stat.S_ISSOCK(mode) else "not a regular file"


def _stat(path: Path) -> os.stat_result | None:
    try:
        return path.stat()
    except (FileNotFoundError, NotADirectoryError):  # x/y where x is a file: y does not exist
        return None
    except OSError as exc:
        _refuse(f"{path}: {exc.strerror}")


class InputFile:
    """An existing regular file we may read. A FIFO or a device would block or never end: refused."""

    __name__ = "file"

    def __call__(self, text: str) -> Path:
        path = Path(text)
        st = _stat(path) if text else None
        if st is None:
            _refuse(f"{text or repr(text)}: no such file")
        if stat.S_ISDIR(st.st_mode):
            _refuse(f"{path}: is a directory, expected a file")
        if not stat.S_ISREG(st.st_mode):
            _refuse(f"{path}: is {_kind_of(st)}, expected a regular file")
        if not os.access(path, os.R_OK):
            _refuse(f"{path}: cannot read: permission denied")
        return path


class InputDir:
    """An existing folder."""

    __name__ = "folder"

    def __call__(self, text: str) -> Path:
        path = Path(text)
        st = _stat(path) if text else None
        if st is None:
            _refuse(f"{text or repr(text)}: no such directory")
        if not stat.S_ISDIR(st.st_mode):
            _refuse(f"{path}: is {'a file' if stat.S_ISREG(st.st_mode) else _kind_of(st)}, expected a directory")
        return path


class InputPath:
    """An existing regular file or folder (e.g. one bag or a folder of bags)."""

    __name__ = "path"

    def __call__(self, text: str) -> Path:
        path = Path(text)
        st = _stat(path) if text else None
        if st is None:
            _refuse(f"{text or repr(text)}: no such file or directory")
        if not (stat.S_ISDIR(st.st_mode) or stat.S_ISREG(st.st_mode)):
            _refuse(f"{path}: is {_kind_of(st)}, expected a file or a directory")
        return path


def _writable(folder: Path) -> str | None:
    """None if a file can be created in `folder`, else why not. Tried for real: os.access says yes to
    root in /sys or /proc, where creating a file fails."""
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".follower-probe-")
    except OSError as exc:
        return exc.strerror or str(exc)
    os.close(fd)
    os.unlink(probe)
    return None


class OutputFile:
    """A file to write: its folder must exist and be writable; an existing one must be a regular file
    (writing into a FIFO blocks). Replacing an existing file needs --force (check_outputs)."""

    __name__ = "output file"

    def __call__(self, text: str) -> Path:
        path = Path(text)
        if not text or text.endswith("/"):
            _refuse(f"{text!r}: expected a file name")
        st = _stat(path)
        if st is not None and not stat.S_ISREG(st.st_mode):
            _refuse(f"{path}: is {'a directory' if stat.S_ISDIR(st.st_mode) else _kind_of(st)}, expected a file to write")
        parent = path.parent
        pst = _stat(parent)
        if pst is None or not stat.S_ISDIR(pst.st_mode):
            _refuse(f"{path}: cannot write: directory {parent} does not exist")
        why = _writable(parent)
        if why:
            _refuse(f"{path}: cannot write in {parent}: {why}")
        return path

    def existing(self, path: Path) -> list[Path]:
        return [path] if path.exists() else []


class OutputDir:
    """A folder to write (created with any missing parents). `writes` names the files the command puts
    in it, which --force must be given to replace; "*" means the folder is replaced whole, so any
    existing non-empty folder needs --force."""

    __name__ = "output folder"

    def __init__(self, *writes: str):
        self.writes = writes

    def __call__(self, text: str) -> Path:
        path = Path(text)
        if not text:
            _refuse("'': expected a directory name")
        probe = path
        while (st := _stat(probe)) is None:  # the nearest ancestor that exists
            probe = probe.parent
        if not stat.S_ISDIR(st.st_mode):
            what = "a file" if stat.S_ISREG(st.st_mode) else _kind_of(st)
            _refuse(f"{path}: cannot create the directory: {probe} is {what}" if probe != path
                    else f"{path}: is {what}, expected a directory")
        why = _writable(probe)
        if why:
            _refuse(f"{path}: cannot write in {probe}: {why}")
        return path

    def existing(self, path: Path) -> list[Path]:
        if self.writes == ("*",):
            return [path] if path.is_dir() and any(path.iterdir()) else []
        return [path / name for name in self.writes if (path / name).exists()]


_HOST = re.compile(r"^(\*|[A-Za-z0-9_](?:[A-Za-z0-9_.-]{0,252})|\[[0-9A-Fa-f:.]+\])$")


class Endpoint:
    """A ZMQ endpoint: tcp://HOST:PORT (PORT 1-65535; `bind`: also * for any free port),
    ipc://PATH or inproc://NAME. zmq itself raises an untranslated error on anything else."""

    __name__ = "endpoint"

    def __init__(self, bind: bool = False):
        self.bind = bind

    def __call__(self, text: str) -> str:
        usage = "expected tcp://HOST:PORT, ipc://PATH or inproc://NAME"
        scheme, sep, rest = text.partition("://")
        if not sep or not rest or any(c.isspace() or not c.isprintable() for c in text):
            _refuse(f"{text!r}: {usage}")
        if scheme in ("ipc", "inproc"):
            return text
        if scheme != "tcp":
            _refuse(f"{text!r}: unknown transport {scheme!r}; {usage}")
        host, colon, port = rest.rpartition(":")
        if not colon or not _HOST.match(host) or (host == "*" and not self.bind):
            _refuse(f"{text!r}: {usage}")
        if port == "*" and self.bind:
            return text
        if not (port.isascii() and port.isdigit() and 0 < int(port) <= MAX_PORT):
            _refuse(f"{text!r}: the port must be between 1 and {MAX_PORT}")
        return text


NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")


def simple_name(text: str) -> str:
    """A name that becomes part of a file name (a key's, a policy's): no folders, no leading dot."""
    if not NAME.match(text):
        _refuse(f"{text!r}: expected a name of letters, digits, '_', '.' and '-'")
    return text


simple_name.__name__ = "name"


def add_force(parser: argparse.ArgumentParser, what: str = "outputs") -> None:
    parser.add_argument("--force", action="store_true", help=f"replace existing {what}")


def output_actions(parser: argparse.ArgumentParser) -> list[argparse.Action]:
    return [a for a in parser._actions if isinstance(a.type, (OutputFile, OutputDir))]


def check_outputs(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str | None:
    """None, or one line naming the existing outputs the command would replace without --force."""
    if getattr(args, "force", False):
        return None
    leaf = leaf_parser(parser, args)
    for action in output_actions(leaf):
        value = getattr(args, action.dest, None)
        if value is None:
            continue
        found = action.type.existing(value)
        if found:
            listed = ", ".join(str(p) for p in found[:3]) + (", ..." if len(found) > 3 else "")
            option = action.option_strings[0] if action.option_strings else action.dest
            return f"{leaf.prog}: error: {listed}: already there; give --force to replace, or choose another {option}"
    return None


def subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def leaf_parser(parser: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.ArgumentParser:
    """The sub-command's parser that parsed `args` (follows the dest of each sub-parsers level)."""
    while True:
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                parser = action.choices[getattr(args, action.dest)]
                break
        else:
            return parser


def leaf_parsers(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """(command words, parser) for every runnable sub-command, for the tests and the docs."""
    subs = subparsers(parser)
    if not subs:
        yield path, parser
    for word, sub in subs.items():
        yield from leaf_parsers(sub, (*path, word))
