"""Issue 10, "the CLI: every bad argument is one line and exit 2". The options are found by walking
`follower`'s argparse parser, and the bad values are generated from each option's own type (its
bounds, what kind of path it takes), so a new option is covered the day it is added, and one added
without a checked type fails test_every_option_has_a_checked_type. Each command runs in-process
through follower.cli.main under a SIGALRM guard, so a command that hangs fails instead of waiting."""

from __future__ import annotations

import argparse
import io
import os
import signal
import subprocess
import sys
from contextlib import redirect_stderr, redirect_stdout
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from follower.cli import build_parser, main
from follower.commands import args as A

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ROOT / "policies"
# The thread method: run_cli's own guard uses SIGALRM, which pytest-timeout's signal method shares.
pytestmark = pytest.mark.timeout(120, method="thread")

PARSER = build_parser()
LEAVES = dict(A.leaf_parsers(PARSER))
CHECKED = (A.Number, A.InputFile, A.InputDir, A.InputPath, A.OutputFile, A.OutputDir, A.Endpoint)
# Options that take text on purpose, each checked by its handler (or the daemon) with a one-line error.
FREE_TEXT = {
    ("console", "use"): {"policy"},  # the daemon names an unknown policy
    ("console", "set"): {"param", "value"},  # the daemon checks the parameter and its range
    ("replay",): {"policy"},  # a name under --policies or a folder; load_policy names what is wrong
    ("export",): {"description"},
    ("experiments", "sweep"): {"ray_address"},  # Ray parses it; a failed connection is a one-line error
    ("data", "import-bags"): {"test_sessions"},  # numbers or names; unknown ones are warned about
    ("sim", "vehicle"): {"protocol", "listen", "param", "sdp", "mirror"},  # the protocol parses its own address
    ("sim", "camera"): {"pose_from"},  # parsed as the MAVLink vehicles' addresses, one-line error
    ("bench",): {"args"},  # the benchmark's own arguments: its parser checks them (tests/test_bench_suite.py)
}
SETTINGS = settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


class Hang(BaseException):
    """Raised by SIGALRM in the command: BaseException, so no `except Exception` in it can swallow it."""


def run_cli(argv: list[str], limit: float = 10.0) -> tuple[int, str, str]:
    """main(argv) in-process: (exit code, stdout, stderr); a command still running after `limit`
    seconds is interrupted and fails the test."""
    out, err = io.StringIO(), io.StringIO()

    def on_alarm(signum, frame):
        raise Hang(f"follower {' '.join(argv)} still running after {limit:g} s")

    previous = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, limit)
    try:
        with redirect_stdout(out), redirect_stderr(err):
            try:
                code = main(argv)
            except SystemExit as exc:
                code = exc.code
    except Hang as exc:
        pytest.fail(str(exc))
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    return code, out.getvalue(), err.getvalue()


def assert_refused(argv: list[str], mentions: str | None = None) -> str:
    code, out, err = run_cli(argv)
    assert "Traceback" not in err, err
    assert code == 2, (argv, code, err)
    assert len(err.splitlines()) == 1 and err.strip(), (argv, err)
    assert out == "", (argv, out)
    if mentions:
        assert mentions in err, (argv, err)
    return err


def options(types=CHECKED):
    """(command words, action) for every option and positional whose type is one of `types`."""
    return [(words, a) for words, parser in LEAVES.items() for a in parser._actions if isinstance(a.type, types)]


def label(option) -> str:
    words, action = option
    return " ".join(words) + " " + (action.option_strings[-1] if action.option_strings else action.dest)


def argv_with(option, value: str) -> list[str]:
    """The command with only this option, set to `value` (--opt=value, so '-1' is not taken for a flag).
    A bad value fails while it is parsed, before the missing required options are noticed."""
    words, action = option
    if action.option_strings:
        return [*words, f"{action.option_strings[-1]}={value}"]
    return [*words, "--", value]


def mention(option) -> str:
    _, action = option
    return f"argument {'/'.join(action.option_strings) if action.option_strings else action.metavar or action.dest}"


# -- every option is checked ---------------------------------------------------------------------


def test_every_option_has_a_checked_type():
    unchecked = []
    for words, parser in LEAVES.items():
        for a in parser._actions:
            if isinstance(a, (argparse._HelpAction, argparse._StoreTrueAction, argparse._VersionAction)):
                continue
            if a.choices is not None or isinstance(a.type, CHECKED) or a.type is A.simple_name:
                continue
            if a.dest not in FREE_TEXT.get(words, set()):
                unchecked.append(f"follower {' '.join(words)} {'/'.join(a.option_strings) or a.dest} (type {a.type!r})")
    assert not unchecked, "options without a checked type (follower.commands.args):\n" + "\n".join(unchecked)


def test_every_output_that_replaces_files_has_force():
    missing = [" ".join(w) for w, p in LEAVES.items()
               if any(isinstance(a.type, A.OutputFile) or getattr(a.type, "writes", ()) for a in A.output_actions(p))
               and not any("--force" in a.option_strings for a in p._actions)]
    assert not missing, missing


def test_the_acquire_minutes_bound_is_the_acquirers():
    from follower.commands.sim import MINUTES
    from follower.sim.acquire import MAX_MINUTES

    assert MINUTES.hi == MAX_MINUTES


# -- numbers: NaN, infinities, out of range, not a number -----------------------------------------


def bad_numbers(t: A.Number):
    words = st.sampled_from(["nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e999", "-1e999", "", " ", "abc",
                             "1,5", "0x10", "--", "1 2", "٣" * 400])
    if t.kind is int:
        outside = st.integers(max_value=int(t.lo) - 1) | st.integers(min_value=int(t.hi) + 1)
        fractions = st.floats(allow_nan=False, allow_infinity=False).filter(lambda v: not v.is_integer()).map(repr)
        return words | outside.map(str) | fractions | st.sampled_from(["1e3", "2.0"])
    low = st.floats(max_value=t.lo, exclude_max=not t.above, allow_nan=False)
    high = st.floats(min_value=t.hi, exclude_min=True, allow_nan=False)
    return words | (low | high).map(repr)


@pytest.mark.parametrize("option", options((A.Number,)), ids=label)
@SETTINGS
@given(data=st.data())
def test_bad_numbers_are_one_line_and_exit_2(option, data):
    value = data.draw(bad_numbers(option[1].type), label="value")
    assert_refused(argv_with(option, value), mentions=mention(option))


def test_a_number_type_accepts_its_range_and_only_it():
    @settings(max_examples=200, deadline=None)
    @given(st.sampled_from([a.type for _, a in options((A.Number,))]), st.floats(allow_nan=False, allow_infinity=False))
    def check(t, x):
        value = int(x) if t.kind is int else x
        inside = t.lo <= value <= t.hi and not (t.above and value == t.lo)
        try:
            got = t(str(value))
        except argparse.ArgumentTypeError:
            assert not inside
        else:
            assert inside and got == value

    check()


# -- paths: missing, the wrong kind, FIFOs, devices, unwritable, in missing folders ---------------


@pytest.fixture(scope="module")
def places(tmp_path_factory):
    root = tmp_path_factory.mktemp("places")
    (root / "file.txt").write_text("x")
    (root / "dir").mkdir()
    os.mkfifo(root / "fifo")
    p = {"missing": str(root / "missing"), "file": str(root / "file.txt"), "dir": str(root / "dir"),
         "fifo": str(root / "fifo"), "null": "/dev/null", "zero": "/dev/zero", "empty": "",
         "under a file": str(root / "file.txt" / "x"), "in a missing folder": str(root / "missing" / "x.out"),
         "dir/": str(root / "dir") + "/"}
    if A._writable(Path("/sys")) is not None:  # root writes almost anywhere; /sys refuses even root
        p["unwritable"] = "/sys/follower-test"
    return p


BAD_PATHS = {
    A.InputFile: ["missing", "dir", "fifo", "null", "zero", "empty", "under a file"],
    A.InputDir: ["missing", "file", "fifo", "null", "empty", "under a file"],
    A.InputPath: ["missing", "fifo", "null", "zero", "empty", "under a file"],
    A.OutputFile: ["dir", "fifo", "null", "empty", "under a file", "in a missing folder", "dir/", "unwritable"],
    A.OutputDir: ["file", "fifo", "null", "empty", "under a file", "unwritable"],
}
PATH_CASES = [(o, kind) for o in options(tuple(BAD_PATHS)) for kind in BAD_PATHS[type(o[1].type)]]


@pytest.mark.parametrize("option,kind", PATH_CASES, ids=[f"{label(o)}-{k}" for o, k in PATH_CASES])
def test_bad_paths_are_one_line_and_exit_2(option, kind, places):
    if kind not in places:
        pytest.skip(f"no {kind} path on this machine")
    assert_refused(argv_with(option, places[kind]), mentions=mention(option))


# -- endpoints and names --------------------------------------------------------------------------

hosts = st.sampled_from(["127.0.0.1", "localhost", "drone.local", "[::1]"])
bad_ports = st.integers(max_value=0).map(str) | st.integers(min_value=65536).map(str) | st.sampled_from(
    ["", "x", "55 55", "5555/x", "-1", "1e3"])
bad_endpoints = st.one_of(
    st.builds(lambda h, p: f"tcp://{h}:{p}", hosts, bad_ports),
    st.builds(lambda h: f"tcp://{h}", hosts),  # no port
    st.builds(lambda s, h: f"{s}://{h}:5555", st.sampled_from(["udp", "http", "TCP", "", "tcp:", "ipcx"]), hosts),
    st.builds(lambda h: f"tcp://{h}:5555", st.sampled_from(["", "a b", "host\n", "ho$t", "::", "[zz]"])),
    st.sampled_from(["tcp://", "ipc://", "inproc://", "", "5555", "localhost:5555", "tcp:/127.0.0.1:5555"]),
    st.text(alphabet=st.characters(blacklist_characters=":"), max_size=30),  # no scheme at all
)


@pytest.mark.parametrize("option", options((A.Endpoint,)), ids=label)
@SETTINGS
@given(value=bad_endpoints)
def test_malformed_endpoints_are_one_line_and_exit_2(option, value):
    assert_refused(argv_with(option, value), mentions=mention(option))


def test_a_connecting_endpoint_needs_a_real_port_and_host():
    assert A.Endpoint()("tcp://127.0.0.1:5555") == "tcp://127.0.0.1:5555"
    assert A.Endpoint(bind=True)("tcp://*:*") == "tcp://*:*"
    for value in ("tcp://*:5555", "tcp://127.0.0.1:*"):
        with pytest.raises(argparse.ArgumentTypeError):
            A.Endpoint()(value)


NAME_OPTIONS = [(w, a) for w, p in LEAVES.items() for a in p._actions if a.type is A.simple_name]


@pytest.mark.parametrize("option", NAME_OPTIONS, ids=label)
@SETTINGS
@given(value=st.one_of(st.text(max_size=10).map(lambda s: s + "/x"), st.text(max_size=10).map(lambda s: "." + s),
                       st.just(""), st.text(min_size=65, max_size=80, alphabet="ab")))
def test_names_that_would_be_paths_are_refused(option, value):
    assert_refused(argv_with(option, value), mentions=mention(option))


# -- an existing output is not silently replaced --------------------------------------------------


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    from follower.learn.toydata import write_toy_dataset

    root = tmp_path_factory.mktemp("inputs")
    data = write_toy_dataset(root / "toy.h5", sessions=2, frames=4)
    flight = root / "flight.mcap"
    flight.write_bytes(b"not checked before the outputs are")
    (root / "run").mkdir()
    return {"data": str(data), "flight": str(flight), "run": str(root / "run"), "root": root}


# The rest of a valid command line for each command that writes outputs; `OUT` is replaced by the
# output path under test. A command given a new output type must be added here (test below).
BASE = {
    ("demo",): lambda i: ["--policies", str(POLICIES), "--out", "OUT"],
    ("replay",): lambda i: [i["flight"], "--policy", "a1", "--policies", str(POLICIES), "--csv", "OUT"],
    ("log", "repair"): lambda i: [i["flight"], "--out", "OUT"],
    ("data", "import-bags"): lambda i: [str(i["root"]), "--out", "OUT"],
    ("sim", "acquire"): lambda i: ["--users", "1", "--minutes", "0.01", "--out", "OUT"],
    ("sim", "preview"): lambda i: [i["data"], "--out", "OUT"],
    ("sim", "card"): lambda i: [i["data"], "--out", "OUT"],
    ("export",): lambda i: [i["run"], "--out", "OUT"],
    ("quantize",): lambda i: [str(POLICIES / "a1"), "--calibration", i["data"], "--out", "OUT"],
    ("view-head",): lambda i: [str(POLICIES / "a1"), "--data", i["data"], "--out", "OUT"],
    ("experiments", "r2"): lambda i: ["--data", i["data"], "--policies", str(POLICIES / "a1"), "--out", "OUT"],
    ("experiments", "closed-loop"): lambda i: ["--policies", str(POLICIES / "a1"), "--out", "OUT"],
    ("experiments", "robustness", "evaluate"): lambda i: ["--dir", str(i["root"]), "--policies", str(POLICIES / "a1"), "--baseline-data", i["data"],
                                                          "--out", "OUT"],
    ("experiments", "sweep-plot"): lambda i: [str(i["root"]), "--out", "OUT"],
    ("experiments", "approach"): lambda i: ["--policies", str(POLICIES / "a1"), "--out", "OUT"],
    ("experiments", "report"): lambda i: ["--r2", i["run"], "--out", "OUT"],
    ("mavlink", "keygen"): lambda i: ["OUT"],
}
REPLACING = [(w, a) for w, p in LEAVES.items() for a in A.output_actions(p)
             if isinstance(a.type, A.OutputFile) or a.type.writes]


def test_every_replacing_output_has_a_base_command_line():
    assert {w for w, _ in REPLACING} <= set(BASE), sorted({w for w, _ in REPLACING} - set(BASE))


@pytest.mark.parametrize("option", REPLACING, ids=label)
def test_an_existing_output_is_refused_without_force(option, inputs, tmp_path):
    words, action = option
    out = tmp_path / "out"
    if isinstance(action.type, A.OutputFile):
        out.write_text("precious")
        victims = [out]
    else:
        names = action.type.writes if action.type.writes != ("*",) else ("policy.toml",)
        victims = [out / names[-1]]
        victims[0].parent.mkdir(parents=True)
        victims[0].write_text("precious")
    argv = [*words, *(str(out) if a == "OUT" else a for a in BASE[words](inputs))]
    err = assert_refused(argv, mentions="--force")
    assert str(victims[0]) in err or str(out) in err
    assert victims[0].read_text() == "precious"


def test_force_replaces(inputs, tmp_path):
    png = tmp_path / "preview.png"
    png.write_text("old")
    code, out, err = run_cli(["sim", "preview", inputs["data"], "--out", str(png), "--frames", "2", "--force"], limit=60)
    assert code == 0, err
    assert png.read_bytes()[:4] == b"\x89PNG"


# -- the hangs of the issue, the guard, a real process --------------------------------------------


def test_the_known_hangs_are_refused_at_once():
    assert_refused(["demo", "--duration", "nan"], mentions="--duration")
    assert_refused(["console", "status", "--timeout", "-1"], mentions="--timeout")
    assert_refused(["experiments", "closed-loop", "--policies", str(POLICIES / "a1"), "--seconds", "0.4",
                    "--out", "x"], mentions="--seconds")


def test_a_flight_shorter_than_the_engage_delay_is_refused_by_the_library_too():
    from follower.experiments.closed_loop import ENGAGE_AT, fly

    with pytest.raises(ValueError, match="engage delay"):
        fly(None, 0, ENGAGE_AT)


def test_an_unexpected_failure_is_one_line_not_a_traceback(tmp_path):
    # Real: stdout is a full disk, so the command's own print fails with ENOSPC.
    full, err = open("/dev/full", "w", buffering=1), io.StringIO()
    try:
        with redirect_stdout(full), redirect_stderr(err):
            code = main(["config", "check", "--no-ports", str(ROOT / "configs" / "sim.toml")])  # 5555 may be held
    finally:
        try:
            full.close()
        except OSError:  # what it still holds cannot be written either
            pass
    assert code == 1
    assert len(err.getvalue().splitlines()) == 1 and "Traceback" not in err.getvalue()
    assert "No space left" in err.getvalue()


@pytest.mark.parametrize("argv", [["demo", "--duration", "nan"], ["console", "watch", "--count", "0"],
                                  ["config", "check", "/dev/zero"]])
def test_a_real_process_exits_2_with_one_line(argv):
    proc = subprocess.run([sys.executable, "-m", "follower.cli", *argv], capture_output=True, text=True, timeout=60,
                          cwd=ROOT)
    assert proc.returncode == 2, proc.stderr
    assert len(proc.stderr.splitlines()) == 1 and proc.stdout == ""


def test_ctrl_c_inside_a_ctypes_call_still_counts_as_an_interrupt():
    import ctypes

    from follower.cli import _is_interrupt

    class Interrupted:
        @classmethod
        def from_param(cls, value):
            raise KeyboardInterrupt  # what a signal handler does while ctypes converts an argument

    labs = ctypes.CDLL(None).labs
    labs.argtypes = [Interrupted]
    with pytest.raises(ctypes.ArgumentError) as caught:
        labs(1)
    assert _is_interrupt(caught.value)
    assert not _is_interrupt(ctypes.ArgumentError("argument 1: TypeError: wrong type"))
    assert not _is_interrupt(ValueError("KeyboardInterrupt"))
