"""Issue 10, "limits that cannot be configured away": every number in the config has a finite range,
nothing is coerced (strings to numbers, booleans to numbers and back, floats to integers), NaN and
infinity are refused everywhere, and the console's `set` follows the same rules with one readable
sentence. The fields are found by walking the pydantic models, so a new unbounded field fails here."""

from __future__ import annotations

import math
import typing
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from follower.config import (
    Config,
    ConfigError,
    ControllerParams,
    _TAG_MODELS,
    config_ranges,
    load_config,
    parse_config,
    ranges_markdown,
    section_models,
)
from follower import testing
from follower.core.fence import Fence

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.timeout(60)

FIELDS = config_ranges()
NUMERIC = [f for f in FIELDS if f[3].kind != "bool"]
_KIND_BASE = {"rtsp": {"kind": "rtsp", "url": "rtsp://127.0.0.1:8554/x"}, "sdp": {"kind": "sdp", "url": "configs/bebop.sdp"},
              "mavlink": {"kind": "mavlink"}, "bebop": {"kind": "bebop"}}


def _numbers_in(annotation) -> bool:
    if annotation in (int, float):
        return True
    return any(_numbers_in(a) for a in typing.get_args(annotation))


def _config_with(section: str, model, key: str, value) -> dict:
    kinds = [k for k, m in _TAG_MODELS.get(section, {}).items() if m is model]
    table = dict(_KIND_BASE[kinds[0]]) if kinds else {}
    table[key] = value
    return {section: table}


def _field_id(f) -> str:
    section, model, key = f[:3]
    return f"{section}.{key}[{model.__name__}]"


# -- the models themselves ---------------------------------------------------------------------


def test_every_number_in_every_model_has_a_finite_range():
    found = {(m, k) for _, m, k, *_ in FIELDS}
    models = {m for _, m in section_models()}
    assert {Fence, ControllerParams} <= models and len(models) >= 10
    for model in models:
        for key, field in model.model_fields.items():
            if _numbers_in(field.annotation):
                assert (model, key) in found, f"{model.__name__}.{key} is a number without a range"
    for section, model, key, r, default, _ in NUMERIC:
        assert r.low is not None and r.high is not None, f"{section}.{key}: open-ended"
        assert math.isfinite(r.low) and math.isfinite(r.high) and r.low < r.high
        defaults = default if isinstance(default, tuple) else (default,)
        assert all(r.contains(d) for d in defaults), f"{section}.{key}: default {default} outside its range"
        if key.endswith("_port"):
            assert r.low >= 1 and r.high <= 65535


def test_every_model_is_strict_and_refuses_nan_and_infinity():
    for _, model in section_models():
        assert model.model_config.get("strict") is True, model.__name__
        assert model.model_config.get("allow_inf_nan") is False, model.__name__


@pytest.mark.parametrize("f", NUMERIC, ids=_field_id)
def test_nan_and_infinities_are_refused_for_every_number(f):
    section, model, key, r, default, _ = f
    for bad in (math.nan, math.inf, -math.inf):
        value = [bad, bad] if isinstance(default, tuple) else bad
        with pytest.raises(ConfigError) as info:
            parse_config(_config_with(section, model, key, value), "x.toml")
        assert f"{section}.{key}" in str(info.value) and "\n" not in str(info.value)


def test_the_reported_examples():
    for data, words in [({"fence": {"margin": math.inf}}, "fence.margin = inf: must be a number between 0 and 5 m"),
                        ({"fence": {"wz_max": math.inf}}, "fence.wz_max = inf"),
                        ({"daemon": {"rate_hz": 1e-300}}, "daemon.rate_hz = 1e-300: must be a number between 1 and 200 Hz"),
                        ({"link": {"kind": "bebop", "d2c_port": 65536}}, "link.d2c_port = 65536: must be an integer between 1 and 65535"),
                        ({"console": {"command": "tcp://127.0.0.1:65536", "unauthenticated_loopback": True}}, "port must be between 1 and 65535"),
                        ({"link": {"kind": "mavlink", "address": "udpin:127.0.0.1:99999"}}, "port must be between 1 and 65535"),
                        ({"link": {"kind": "bebop", "pose_feed": "127.0.0.1:70000"}}, "port must be between 1 and 65535"),
                        ({"log": {"frames": 1}}, "log.frames = 1: must be true or false"),
                        ({"log": {"frames": "yes"}}, "log.frames = 'yes': must be true or false"),
                        ({"daemon": {"rate_hz": "30"}}, "daemon.rate_hz = '30': must be a number"),
                        ({"daemon": {"rate_hz": True}}, "daemon.rate_hz = True: must be a number"),
                        ({"link": {"kind": "bebop", "d2c_port": 43210.0}}, "must be an integer")]:
        with pytest.raises(ConfigError) as info:
            parse_config(data, "x.toml")
        assert words in str(info.value), str(info.value)
    assert parse_config({"console": {"command": "tcp://127.0.0.1:65535", "unauthenticated_loopback": True}}).console.command.endswith("65535")
    assert parse_config({"daemon": {"rate_hz": 30}}).daemon.rate_hz == 30.0  # an integer where a float is asked


def test_toml_inf_and_nan_literals_are_refused(tmp_path):
    for line in ("[fence]\nmargin = inf", "[fence]\nwz_max = +inf", "[fence]\nx = [-2.0, nan]", "[daemon]\nrate_hz = -inf",
                 "[supervisor]\nholdoff_ms = nan", '[controller]\ndistance = "1.5"', "[log]\nframes = 1"):
        path = tmp_path / "c.toml"
        path.write_text(line + "\n")
        with pytest.raises(ConfigError) as info:
            load_config(path)
        assert str(info.value).startswith(str(path)) and "\n" not in str(info.value)


# -- generated values for every field ------------------------------------------------------------


anything = (st.floats(allow_nan=True, allow_infinity=True) | st.integers() | st.booleans() | st.none()
            | st.text(max_size=8) | st.floats(-1e3, 1e3).map(str) | st.lists(st.floats(), max_size=3)
            | st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))


def _in_range(f):
    r = f[3]
    if r.kind == "bool":
        return st.booleans()
    if r.kind == "int":
        return st.integers(int(math.ceil(r.low)), int(math.floor(r.high)))
    return st.floats(r.low, r.high, exclude_min=r.low_open, exclude_max=r.high_open)


def _check(f, value):
    section, model, key, r, default, _ = f
    if isinstance(default, tuple):
        pair = list(default)
        pair[0 if isinstance(value, float) and value < 0 else 1] = value
        valid, value = r.contains(value), pair
    else:
        valid = r.contains(value)
    data = _config_with(section, model, key, value)
    try:
        config = parse_config(data, "x.toml")
    except ConfigError as exc:
        text = str(exc)
        assert text.startswith("x.toml: ") and "\n" not in text and "pydantic" not in text and "{'type'" not in text
        assert not valid or "must not exceed" in text or "exceeds" in text or "low < high" in text or "PX4" in text, text
        if not valid:
            assert f"{section}.{key}" in text, text
        return
    assert valid, f"{section}.{key} = {value!r} was accepted"
    section_obj = getattr(config, section)
    got = getattr(section_obj, key)
    for item in (got if isinstance(got, tuple) else (got,)):
        assert r.contains(item) and (r.kind != "float" or type(item) is float), (key, item)


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.data())
def test_any_value_for_any_number_is_in_range_or_refused(data):
    f = data.draw(st.sampled_from(FIELDS), label="field")
    value = data.draw(anything | _in_range(f), label="value")
    _check(f, value)


@settings(max_examples=400, deadline=None)
@given(st.data())
def test_values_in_range_are_accepted_as_given(data):
    f = data.draw(st.sampled_from([f for f in FIELDS if f[1] is not Fence or f[2] not in ("a_max", "a_brake")]))
    value = data.draw(_in_range(f))
    _check(f, value)


DEEP = 2000  # beyond the interpreter's recursion limit, in the parser or in any repr()
HUGE = "9" * 5000  # beyond Python's 4300 digits of int(str)


@pytest.mark.parametrize("text, where", [
    ("[daemon]\nrate_hz = " + "[" * DEEP + "]" * DEEP + "\n", "line 2 (daemon.rate_hz)"),
    ("[daemon]\nrate_hz = " + "{a = " * DEEP + "1" + "}" * DEEP + "\n", "line 2 (daemon.rate_hz)"),
    ("[" + ".".join(["a"] * 3000) + "]\n", "unknown key 'a'"),
    ("[daemon]\nrate_hz = " + HUGE + "\n", "line 2 (daemon.rate_hz)"),
    ("[daemon]\nrate_hz = 30\n\n[fence]\nx = [-1, " + HUGE + "]\n", "line 5 (fence.x)"),
    ("[daemon]\nxx = " + "9" * 4000 + "\n", "unknown key 'daemon.xx'"),
], ids=["deep-array", "deep-table", "deep-headers", "5000-digits", "5000-digits-in-a-list", "4000-digits-unknown"])
def test_a_file_that_fails_to_parse_or_convert_is_one_line_naming_file_and_key(tmp_path, capsys, text, where):
    from follower.cli import main

    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main(["config", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {path}: ") and err.count("\n") == 1 and len(err) < 300, err
    assert where in err, err


def test_shipped_configs_still_load():
    for path in sorted((ROOT / "configs").glob("*.toml")):
        assert isinstance(load_config(path), Config)


def test_the_docs_table_is_generated_from_the_models():
    docs = (ROOT / "docs" / "operations.md").read_text()
    assert ranges_markdown() in docs, "docs/operations.md: regenerate the ranges table with follower.config.ranges_markdown()"
    for section, model, key, *_ in FIELDS:
        assert f"`{section}.{key}" in docs


# -- the console's `set` -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def daemon():
    return testing.build_daemon(30.0)[0]


CONTROLLER = [f for f in FIELDS if f[1] is ControllerParams]


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_set_refuses_in_one_sentence_what_the_config_would(daemon, data):
    f = data.draw(st.sampled_from(CONTROLLER))
    # What a console request can carry after parse_request: bool, int, finite float, short string.
    value = data.draw(st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False)
                      | st.text(max_size=20) | _in_range(f))
    key = f[2]
    before = daemon.controller
    ok, message = daemon.set_param(f"controller.{key}", value)
    assert "\n" not in message
    if f[3].contains(value):
        assert ok, message
        assert getattr(daemon.controller, key) == value
    else:
        assert not ok
        assert message.startswith(f"controller.{key} = ") and ": must be " in message, message
        reason = message[message.rindex(": must be "):]  # after the value, which may hold anything
        assert reason == ": " + f[3].sentence(), message  # no dict repr, no pydantic URL
        assert daemon.controller == before  # nothing changed


def test_set_sentence_reads_like_the_issue(daemon):
    ok, message = daemon.set_param("controller.distance", 20.0)
    assert not ok and message == "controller.distance = 20.0: must be a number between 0.3 and 10 m"
    ok, message = daemon.set_param("controller.distance", "2")
    assert not ok and message == "controller.distance = '2': must be a number between 0.3 and 10 m"
    ok, message = daemon.set_param("controller.tau", True)
    assert not ok and "must be a number" in message
    assert daemon.set_param("controller.distance", 2) == (True, "controller.distance = 2.0")


def test_follower_console_prints_the_set_refusal_as_one_sentence(capsys):
    """End to end: the CLI against a running daemon's console prints the sentence, not a dict."""
    import asyncio
    import threading

    from follower.cli import main
    from follower.daemon.app import Services, run_daemon
    from follower.daemon.console import ConsoleServer

    d, config, _, _ = testing.build_daemon(30.0)
    services = Services(d, None)
    ready = threading.Event()
    box = {}

    def serve():
        async def go():
            box["console"] = console = ConsoleServer(config.console, services.handle)
            box["loop"] = asyncio.get_running_loop()
            ready.set()
            try:
                await run_daemon(d, config, console=console, services=services, handle_signals=False)
            finally:
                console.close()
        asyncio.run(go())

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    assert ready.wait(10)
    ep = box["console"].command_endpoint
    try:
        assert main(["console", "set", "controller.distance", "20", "--endpoint", ep]) == 1
        assert capsys.readouterr().err.strip() == "error: controller.distance = 20: must be a number between 0.3 and 10 m"
        assert main(["console", "set", "controller.v_max", "nan", "--endpoint", ep]) == 1
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err and "{" not in err, err
        assert main(["console", "set", "controller.distance", "2.5", "--endpoint", ep]) == 0
        assert d.controller.distance == 2.5
    finally:
        box["loop"].call_soon_threadsafe(d.stop)
        thread.join(15)
