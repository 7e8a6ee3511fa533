"""End to end: the demo, `follower run` under SIGTERM, replay of its log, and the R² experiment,
all with the shipped policies."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from follower.cli import main

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ROOT / "policies"


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    assert main(["demo", "--duration", "18", "--out", str(out), "--policies", str(POLICIES)]) == 0
    return out


def test_demo_flies_all_three_approaches_and_writes_its_outputs(demo):
    summary = json.loads((demo / "summary.json").read_text())
    assert summary["ticks"] == 18 * 30
    assert set(summary["approaches"]) == {"a1", "a2", "a3"}
    for name, a in summary["approaches"].items():
        assert a["seconds"] > 3.0, name
        assert a["distance_error_median"] >= 0 and a["angle_error_median"] >= 0
    # The operator's requests went through the real console and were accepted.
    replies = {r["request"]["cmd"] + r["request"].get("policy", ""): r["reply"] for r in summary["operator"]}
    assert replies["usea2"] == "using a2" and replies["usea3"] == "using a3"
    assert (demo / "camera.mp4").stat().st_size > 10_000
    assert (demo / "flight.mcap").stat().st_size > 10_000


def test_replay_of_the_demo_log(demo, capsys):
    assert main(["replay", str(demo / "flight.mcap"), "--policy", "a2", "--policies", str(POLICIES),
                 "--csv", str(demo / "replay.csv")]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line.split() for line in out.splitlines() if line.split() and line.split()[0] in ("a1", "a2", "a3")}
    assert set(rows) == {"a1", "a2", "a3"}
    # Replaying the policy that flew reproduces its commands up to the noise of the JPEG-logged frames,
    # well below how much another policy's commands differ on the same frames.
    own = [float(x) for x in rows["a2"][2::2]]
    others = [min(float(rows[n][2 + 2 * i]) for n in ("a1", "a3")) for i in range(4)]
    assert all(o < 0.6 * d for o, d in zip(own, others)), (own, others)
    lines = (demo / "replay.csv").read_text().splitlines()
    assert lines[0].startswith("tick,flying,flown_ax") and len(lines) > 100


def test_replay_refuses_a_missing_flight(tmp_path, capsys):
    assert main(["replay", str(tmp_path / "nope.mcap"), "--policy", "a1", "--policies", str(POLICIES)]) == 2
    assert "no such file" in capsys.readouterr().err


def test_run_starts_passive_and_exits_0_on_sigterm(tmp_path):
    config = tmp_path / "sim.toml"
    config.write_text(
        f'[policies]\ndir = "{POLICIES}"\nload = ["a1"]\nactive = "a1"\n'
        f'[console]\ncommand = "tcp://127.0.0.1:*"\nstatus = "tcp://127.0.0.1:*"\nunauthenticated_loopback = true\n'
        f'[log]\ndir = "{tmp_path / "logs"}"\n'
    )
    notify = tmp_path / "notify.sock"
    import socket

    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(notify))
    sock.settimeout(60)
    env = {**os.environ, "NOTIFY_SOCKET": str(notify)}
    proc = subprocess.Popen([sys.executable, "-m", "follower.cli", "run", "--config", str(config)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        messages = []
        while not any("READY=1" in m for m in messages):
            messages.append(sock.recv(4096).decode())
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        sock.close()
    assert proc.returncode == 0, err
    assert "stopped after" in err
    from follower.daemon.flightlog import FlightReader

    (log,) = (tmp_path / "logs").glob("flight-*.mcap")
    reader = FlightReader(log)
    ticks = [v for topic, _, v in reader if topic == "/tick"]
    assert reader.complete and len(ticks) >= 20
    assert {t["state"] for t in ticks} == {"passive"} and all(t["command"] is None for t in ticks)


def test_r2_experiment_through_the_policy_runtime(tmp_path):
    data = tmp_path / "small.h5"
    assert main(["sim", "acquire", "--users", "4", "--minutes", "0.1", "--seed", "3", "--workers", "1",
                 "--out", str(data)]) == 0
    out = tmp_path / "r2"
    assert main(["experiments", "r2", "--data", str(data), "--policies", *(str(POLICIES / n) for n in ("a1", "a2", "a3")),
                 "--out", str(out)]) == 0
    r2 = json.loads((out / "r2.json").read_text())
    assert set(r2) == {"A1", "A2", "A3", "mean"}
    assert all(set(v) == {"ax", "ay", "vz", "wz"} for v in r2.values())
    assert (out / "r2.md").read_text().count("|") > 20 and (out / "r2.png").stat().st_size > 5000
    # R² of A1 recomputed by hand from the same runtime.
    import numpy as np

    from follower.dataset import Dataset
    from follower.policy.registry import load_policy

    policy = load_policy(POLICIES / "a1")
    with Dataset(data) as ds:
        (s,) = ds.test_sessions()[:1] or ds.sessions[:1]
        sessions = ds.test_sessions()
        y = np.concatenate([ds.read(s, "control") for s in sessions]).astype(float)
        u = np.concatenate([policy.infer(ds.read(s, "image"), ds.read(s, "odom")).control for s in sessions])
    expected = 1 - ((y - u) ** 2).sum(0) / ((y - y.mean(0)) ** 2).sum(0)
    np.testing.assert_allclose([r2["A1"][v] for v in ("ax", "ay", "vz", "wz")], expected, rtol=1e-6, atol=1e-9)
    # The spread over users: each session's R² on its own rows, in the details and the table.
    details = json.loads((out / "r2-details.json").read_text())
    by_session = details["per_session"]["A1"]
    assert set(by_session) == set(sessions)
    first = sessions[0]
    n = len(y) // len(sessions)  # sessions of equal length, in order
    y0, u0 = y[:n], u[:n]
    expected0 = 1 - ((y0 - u0) ** 2).sum(0) / ((y0 - y0.mean(0)) ** 2).sum(0)
    np.testing.assert_allclose([by_session[first][v] for v in ("ax", "ay", "vz", "wz")], expected0, rtol=1e-6, atol=1e-9)
    assert len(sessions) == 2 and "Spread over the 2 sessions" in (out / "r2.md").read_text()


def test_r2_refuses_a_file_without_test_sessions_unless_split_all(tmp_path, capsys):
    assert main(["experiments", "r2", "--data", str(tmp_path / "none.h5"), "--policies", str(POLICIES / "a1"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "none.h5" in capsys.readouterr().err


def test_r2_refuses_two_policies_of_one_approach_before_reading_any_frame(tmp_path, capsys):
    from follower.learn.toydata import write_toy_dataset

    data = write_toy_dataset(tmp_path / "toy.h5", sessions=2, frames=4)
    argv = ["experiments", "r2", "--data", str(data), "--split", "all", "--policies",
            str(POLICIES / "a1"), str(POLICIES / "a1-int8"), "--out", str(tmp_path / "o")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "both A1" in err and "one policy per approach" in err


def test_demo_holds_the_user_as_well_as_the_closed_loop_experiment_says(demo, tmp_path):
    """Each approach's demo segment keeps its median errors within what the closed-loop experiment
    measures for the same policy flying the same scripted user (its 90th percentile)."""
    from follower.experiments.closed_loop import run

    results = run([POLICIES / n for n in ("a1", "a2", "a3")], seeds=[0], seconds=24.0, out=tmp_path, progress=False)
    summary = json.loads((demo / "summary.json").read_text())
    for name in ("a1", "a2", "a3"):
        flown, expected = summary["approaches"][name], results["approaches"][name]
        assert flown["distance_error_median"] <= expected["distance_error_p90"], name
        assert flown["angle_error_median"] <= expected["angle_error_p90"], name
    assert (tmp_path / "trajectories.png").stat().st_size > 10_000
    # One seed: its per-person figures are the pooled ones, and it is the worst person.
    for a in results["approaches"].values():
        assert a["per_seed"]["0"]["distance_error_median"] == a["distance_error_median"] and a["worst_seed"] == 0
    assert "worst person" in (tmp_path / "closed_loop.md").read_text()


def test_closed_loop_flights_start_at_a_standoff_drawn_per_seed(tmp_path):
    """--standoff starts each seed's flight at its own distance from the user (the same for every
    approach), and the reference closes it to controller C's 1.5 m."""
    import numpy as np

    from follower.experiments.closed_loop import fly, start_standoff

    assert start_standoff(3, None) is None
    drawn = [start_standoff(s, (0.8, 3.5)) for s in range(40)]
    assert all(0.8 <= d <= 3.5 for d in drawn) and np.ptp(drawn) > 2.0
    assert start_standoff(3, (0.8, 3.5)) == drawn[3]  # one seed, one distance
    track = fly(None, 3, 12.0, standoff=3.2)
    d, h = np.array(track.drone), np.array(track.head)
    start = np.hypot(*(d[0, :2] - h[0, :2]))
    assert abs(start - 3.2) < 0.05
    assert abs(np.hypot(*(d[-1, :2] - h[-1, :2])) - 1.5) < 0.3
