"""The policy runtime: entry-point discovery, loading the shipped policies, and what each approach computes."""

import shutil
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from follower.core.controller import control
from follower.core.types import IMAGE_SHAPE
from follower.policy.base import PolicyError
from follower.policy.registry import kinds, load_policies, load_policy

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ROOT / "policies"


@pytest.fixture
def plugin_on_path(tmp_path, monkeypatch):
    """A third-party package, installed the way pip would: a module and its .dist-info with an entry point."""

    def install(name: str, target: str, source: str):
        (tmp_path / f"{name}.py").write_text(textwrap.dedent(source))
        info = tmp_path / f"{name}-0.1.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
        (info / "entry_points.txt").write_text(f"[follower.policies]\n{target}\n")
        monkeypatch.syspath_prepend(str(tmp_path))
        return tmp_path

    yield install
    for mod in [m for m in sys.modules if m.startswith("thirdparty")]:
        del sys.modules[mod]


def test_builtin_kinds_are_registered_as_entry_points():
    from importlib.metadata import entry_points

    names = {ep.name for ep in entry_points(group="follower.policies")}
    assert {"a1", "a2", "a3"} <= names
    assert {"a1", "a2", "a3"} <= set(kinds())


def test_a_third_party_kind_is_discovered_and_loads(plugin_on_path, tmp_path):
    plugin_on_path("thirdparty_mirror", "mirror = thirdparty_mirror:Mirror", """
        import numpy as np
        from follower.policy.approaches import A2

        class Mirror(A2):
            '''A2 run on the mirrored image, its output mirrored back.'''
            approach = "MIRROR"

            def infer(self, images, odom):
                out = super().infer(images[:, :, ::-1].copy(), odom * np.array([1, -1], np.float32))
                out.control[:] *= np.array([1, -1, 1, -1])
                return out
    """)
    assert "mirror" in kinds()
    folder = tmp_path / "mirror"
    shutil.copytree(POLICIES / "a2", folder)
    toml = folder / "policy.toml"
    toml.write_text(toml.read_text().replace('approach = "A2"', 'approach = "MIRROR"'))
    policy = load_policy(folder)
    assert type(policy).__name__ == "Mirror"
    out = policy.step(np.full(IMAGE_SHAPE, 100, np.uint8), (0.1, 0.2))
    assert out.control.shape == (4,) and np.all(np.isfinite(out.control))


def test_a_broken_plugin_is_reported_not_crashed(plugin_on_path):
    plugin_on_path("thirdparty_broken", "broken = thirdparty_broken:Nope", "raise ImportError('missing dependency')\n")
    with pytest.raises(PolicyError, match="broken.*cannot be imported"):
        kinds()


def test_unknown_approach_is_refused(tmp_path):
    folder = tmp_path / "x"
    shutil.copytree(POLICIES / "a2", folder)
    toml = folder / "policy.toml"
    toml.write_text(toml.read_text().replace('approach = "A2"', 'approach = "A9"'))
    with pytest.raises(PolicyError, match="A9"):
        load_policy(folder)


@pytest.fixture(scope="module")
def shipped():
    return load_policies(POLICIES, ["a1", "a2", "a3"])


def _frames(n=8, seed=0):
    rng = np.random.default_rng(seed)
    return rng.integers(0, 256, (n, *IMAGE_SHAPE), dtype=np.uint8), rng.uniform(-1, 1, (n, 2)).astype(np.float32)


def test_each_approach_computes_what_the_paper_says(shipped):
    from follower.core.mirror import average_poses, mirror

    from follower.core.view import LastSeenSide, toward_unseen_head

    images, odom = _frames()
    m1 = shipped["a1"].models["m1"]
    out, mirrored = m1.run(image=images), m1.run(image=images[:, :, ::-1].copy())
    m1_pose, view = out["pose"].astype(float), out.get("view")
    if shipped["a1"].manifest.mirror_average:  # the shipped A1 averages M1 with its mirror image
        m1_pose = average_poses(m1_pose, mirror(mirrored["pose"].astype(float), "pose"))
        if view is not None:  # left and right swap in the mirror
            view = (view + mirrored["view"][:, [0, 2, 1]]) / 2
    shipped["a1"].reset()
    a1 = shipped["a1"].infer(images, odom)
    np.testing.assert_allclose(a1.pose, m1_pose, atol=1e-5)
    params = shipped["a1"].manifest.controller.model_dump()
    expected = control(m1_pose, odom.astype(float), **params)
    v = shipped["a1"].manifest.view
    if v is not None:  # the shipped A1 turns towards a head out of view (follower.core.view)
        side = LastSeenSide(v.seen_confidence, v.seen_bearing_deg).update(view, m1_pose)
        expected = toward_unseen_head(expected, view, side, rate=min(v.turn_rate, params["w_max"]), ax_scale=v.ax_scale)
    np.testing.assert_allclose(a1.control, expected, atol=1e-5)
    a2 = shipped["a2"].infer(images, odom)
    m2 = shipped["a2"].models["m2"]
    u2 = m2.run(image=images, odom=odom)["control"].astype(float)
    if shipped["a2"].manifest.mirror_average:  # the shipped A2 averages M2 with its mirror image
        u2 = (u2 + mirror(m2.run(image=images[:, :, ::-1].copy(), odom=mirror(odom, "odom"))["control"], "control")) / 2
    np.testing.assert_allclose(a2.control, u2, atol=1e-5)
    assert a2.pose is None
    a3 = shipped["a3"].infer(images, odom)
    m3 = shipped["a3"].models["m3"].run(pose=shipped["a3"].models["m1"].run(image=images)["pose"], odom=odom)["control"]
    np.testing.assert_allclose(a3.control, m3, rtol=1e-6)


def test_a_mirror_averaged_a2_answers_a_mirrored_world_mirrored(tmp_path):
    """With mirror_average, A2's control is the mean of M2 on the frame and of M2 on the mirrored frame
    (vy negated) with ay and wz negated back; so a mirrored frame gets exactly the mirrored command,
    which M2 alone does not give."""
    import tomllib

    from follower.core.mirror import mirror
    from follower.policy.manifest import parse_manifest, write_manifest

    policies = {}
    for flag in (False, True):
        folder = tmp_path / f"a2-{flag}"
        shutil.copytree(POLICIES / "a2", folder)
        data = tomllib.loads((folder / "policy.toml").read_text())
        write_manifest(parse_manifest({**data, "mirror_average": flag}, str(folder / "policy.toml")), folder)
        policies[flag] = load_policy(folder)
    images, odom = _frames()
    flipped, flipped_odom = images[:, :, ::-1].copy(), mirror(odom, "odom")
    plain, averaged = policies[False], policies[True]
    here, there = plain.infer(images, odom).control, plain.infer(flipped, flipped_odom).control
    np.testing.assert_allclose(averaged.infer(images, odom).control, (here + mirror(there, "control")) / 2, atol=1e-6)
    assert np.abs(mirror(there, "control") - here).max() > 1e-2  # M2 alone is not mirror-symmetric: the test can tell
    np.testing.assert_allclose(averaged.infer(flipped, flipped_odom).control,
                               mirror(averaged.infer(images, odom).control, "control"), atol=1e-6)
    np.testing.assert_allclose(averaged.step(images[0], odom[0]).control, averaged.infer(images, odom).control[0], atol=1e-6)


def test_step_equals_batch_and_checks_its_input(shipped):
    images, odom = _frames(3)
    for policy in shipped.values():
        policy.reset()  # A1 remembers where it last saw the head: both runs start from nothing
        batch = policy.infer(images, odom).control
        policy.reset()
        for i in range(3):
            np.testing.assert_allclose(policy.step(images[i], odom[i]).control, batch[i], rtol=1e-5, atol=1e-6)
        with pytest.raises(ValueError, match="uint8"):
            policy.step(images[0].astype(np.float32), odom[0])
        with pytest.raises(ValueError):
            policy.step(images[0][:, :100], odom[0])


def test_the_nchwc_layout_is_kept_except_on_intel_avx512():
    from follower.policy.onnx import DISABLED_OPTIMIZERS, cpu_flags, cpu_vendor, nchwc_pays

    # the three CPUs measured (follower.policy.onnx's docstring) and one not measured, kept on
    assert not nchwc_pays("GenuineIntel", frozenset({"avx2", "avx512f", "amx_tile"}))
    assert nchwc_pays("AuthenticAMD", frozenset({"avx2", "avx512f", "avx512_vnni"}))
    assert nchwc_pays("AuthenticAMD", frozenset({"avx2", "fma"}))
    assert nchwc_pays("GenuineIntel", frozenset({"avx2"}))
    assert ("NchwcTransformer" in DISABLED_OPTIMIZERS) == (not nchwc_pays(cpu_vendor(), cpu_flags()))


# -- a graph that never ends ----------------------------------------------------------------------


def spinning_m2(path: Path) -> None:
    """An M2 with A2's inputs and outputs whose control waits on a Loop of 2^62 iterations."""
    import onnx
    from onnx import TensorProto as T
    from onnx import helper as h

    body = h.make_graph(
        [h.make_node("Identity", ["cond"], ["cond_out"]), h.make_node("Add", ["x", "one"], ["x_out"])], "body",
        [h.make_tensor_value_info("i", T.INT64, []), h.make_tensor_value_info("cond", T.BOOL, []),
         h.make_tensor_value_info("x", T.FLOAT, [])],
        [h.make_tensor_value_info("cond_out", T.BOOL, []), h.make_tensor_value_info("x_out", T.FLOAT, [])],
        [h.make_tensor("one", T.FLOAT, [], [1.0])])
    graph = h.make_graph(
        [h.make_node("Loop", ["trips", "keep", "zero"], ["spun"], body=body),
         h.make_node("Concat", ["odom", "odom"], ["both"], axis=1),
         h.make_node("Add", ["both", "spun"], ["control"])], "spin",
        [h.make_tensor_value_info("image", T.UINT8, ["N", *IMAGE_SHAPE]), h.make_tensor_value_info("odom", T.FLOAT, ["N", 2])],
        [h.make_tensor_value_info("control", T.FLOAT, ["N", 4])],
        [h.make_tensor("trips", T.INT64, [], [2**62]), h.make_tensor("keep", T.BOOL, [], [True]),
         h.make_tensor("zero", T.FLOAT, [], [0.0])])
    model = h.make_model(graph, opset_imports=[h.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


@pytest.fixture
def spinning_policies(tmp_path):
    """A policies folder whose a2 is the shipped manifest over a spinning M2 (its sha256 updated)."""
    import re

    from follower.files import sha256_file

    folder = tmp_path / "policies" / "a2"
    shutil.copytree(POLICIES / "a2", folder)
    spinning_m2(folder / "m2.onnx")
    manifest = folder / "policy.toml"
    text = manifest.read_text()
    manifest.write_text(re.sub(r'(\[models\.m2\]\nfile = "m2.onnx"\nsha256 = ")[0-9a-f]{64}', r"\g<1>" + sha256_file(folder / "m2.onnx"), text))
    return folder.parent


def test_a_warm_up_that_does_not_end_refuses_the_policy_in_bounded_time(spinning_policies):
    import time

    start = time.monotonic()
    with pytest.raises(PolicyError) as exc:
        load_policies(spinning_policies, ["a2"], warmup_timeout_s=0.5)
    took = time.monotonic() - start
    assert took < 0.5 + 5.0, f"refused after {took:.1f} s"
    message = str(exc.value)
    assert "a2" in message and "warm-up did not finish within 0.5 s" in message and "\n" not in message


def test_follower_run_refuses_a_spinning_policy_before_ready(spinning_policies, tmp_path):
    """Under systemd (NOTIFY_SOCKET): exit 2 with one line, and READY=1 never sent."""
    import os
    import socket
    import subprocess
    import time

    config = tmp_path / "run.toml"
    config.write_text(f'[policies]\ndir = "{spinning_policies}"\nload = ["a2"]\nactive = "a2"\nwarmup_timeout_s = 1.0\n'
                      f'[log]\ndir = "{tmp_path / "logs"}"\n')
    notify = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(notify))
        sock.setblocking(False)
        env = {**os.environ, "NOTIFY_SOCKET": str(notify), "RUNTIME_DIRECTORY": str(tmp_path)}
        start = time.monotonic()
        proc = subprocess.run([sys.executable, "-m", "follower.cli", "run", "--config", str(config), "--duration", "10"],
                              env=env, capture_output=True, text=True, timeout=60)
        took = time.monotonic() - start
        messages = []
        while True:
            try:
                messages.append(sock.recv(4096).decode())
            except BlockingIOError:
                break
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "warm-up did not finish within 1 s" in proc.stderr, proc.stderr
    assert not any("READY=1" in m for m in messages), messages
    assert took < 30, f"took {took:.1f} s"


# -- every file a manifest names lies inside its folder ---------------------------------------------


@pytest.mark.parametrize("named", ["../a2/m2.onnx", "ABSOLUTE", "/etc/shadow", "sub/../../a2/m2.onnx", "link.onnx"])
def test_a_manifest_naming_a_file_outside_its_folder_is_refused(tmp_path, named):
    shutil.copytree(POLICIES / "a2", tmp_path / "a2")
    other = tmp_path / "other"  # a2's manifest, naming a2's own (valid, hash-matching) model from elsewhere
    other.mkdir()
    if named == "ABSOLUTE":
        named = str(tmp_path / "a2" / "m2.onnx")
    if named == "link.onnx":
        (other / "link.onnx").symlink_to(tmp_path / "a2" / "m2.onnx")
    text = (tmp_path / "a2" / "policy.toml").read_text().replace('file = "m2.onnx"', f'file = "{named}"')
    (other / "policy.toml").write_text(text)
    with pytest.raises(PolicyError) as exc:
        load_policy(other)
    message = str(exc.value)
    assert "models.m2.file" in message and "inside the policy folder" in message, message
    assert "sha256 is" not in message  # nothing outside is read, let alone hashed
