import json

import numpy as np
import pytest

from pearl_sim.common import (
    PearlSimError,
    actions_from_reply,
    json_numpy_dumps,
    json_numpy_loads,
    oft_gripper_to_env,
    parse_host_port,
    resize_image,
    rotate180,
    wilson_interval,
)
from pearl_sim.eval_libero import _resolve_resize, quat2axisangle


def test_wilson_known_values():
    # Reference values from the closed form (e.g. statsmodels proportion_confint(method="wilson")).
    lo, hi = wilson_interval(0, 10)
    assert lo == pytest.approx(0.0, abs=1e-12) and hi == pytest.approx(0.27753, abs=1e-4)
    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.23659, abs=1e-4) and hi == pytest.approx(0.76341, abs=1e-4)
    lo, hi = wilson_interval(10, 10)
    assert lo == pytest.approx(0.72247, abs=1e-4) and hi == pytest.approx(1.0)
    lo, hi = wilson_interval(45, 50)
    assert lo < 0.9 < hi
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_wilson_shrinks_with_n():
    w = [np.subtract(*wilson_interval(n // 2, n)[::-1]) for n in (10, 100, 1000)]
    assert w[0] > w[1] > w[2] > 0


def test_rotate180():
    img = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    r = rotate180(img)
    assert r.flags.c_contiguous
    assert np.array_equal(r[0, 0], img[1, 2]) and np.array_equal(r[1, 2], img[0, 0])
    assert np.array_equal(rotate180(r), img)
    assert np.array_equal(r, np.rot90(img, 2))


def test_oft_gripper_conversion():
    # policy: 1 = open, 0 = close (RLDS); env: -1 = open, +1 = close
    a = np.array([[0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0],
                  [0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 0.0],
                  [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.8],
                  [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3]])
    out = oft_gripper_to_env(a)
    assert out[:, -1].tolist() == [-1.0, 1.0, -1.0, 1.0]
    assert np.array_equal(out[:, :6], a[:, :6])
    assert a[0, -1] == 1.0  # input untouched
    assert oft_gripper_to_env(np.array([0, 0, 0, 0, 0, 0, 0.5]))[-1] == 0.0  # np.sign(0) = 0, as OFT


def test_msgpack_roundtrip_openpi():
    from openpi_client import msgpack_numpy

    obs = {
        "observation/image": np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8),
        "observation/state": np.arange(4, dtype=np.float32),
        "prompt": "reach the red target",
        "reset": True,
        "scalar": np.float32(1.5),
    }
    back = msgpack_numpy.unpackb(msgpack_numpy.packb(obs))
    assert back["prompt"] == obs["prompt"] and back["reset"] is True
    assert back["observation/image"].dtype == np.uint8 and np.array_equal(back["observation/image"], obs["observation/image"])
    assert back["observation/state"].dtype == np.float32 and np.array_equal(back["observation/state"], obs["observation/state"])
    assert back["scalar"] == np.float32(1.5)
    # wire format: ndarray keys are msgpack bin, dtype strings as numpy writes them
    import msgpack

    raw = msgpack.unpackb(msgpack_numpy.packb({"a": np.zeros((2, 3), "<f4")}), raw=True)
    inner = raw[b"a"]
    assert set(inner) == {b"__ndarray__", b"data", b"dtype", b"shape"}
    assert inner[b"dtype"] == b"<f4" and list(inner[b"shape"]) == [2, 3] and len(inner[b"data"]) == 24


def test_json_numpy_by_hand_matches_package():
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    s = json_numpy_dumps({"state": a, "instruction": "x"})
    d = json.loads(s)
    assert d["state"]["dtype"] == "<f4" and d["state"]["shape"] == [3, 4]
    back = json_numpy_loads(s)
    assert np.array_equal(back["state"], a) and back["state"].dtype == np.float32
    json_numpy = pytest.importorskip("json_numpy")
    assert np.array_equal(json_numpy.loads(s)["state"], a)
    assert np.array_equal(json_numpy_loads(json_numpy.dumps({"s": a}))["s"], a)


def test_resize_image():
    img = np.zeros((256, 256, 3), np.uint8)
    img[:, 128:] = 255
    out = resize_image(img, 224)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    assert out[:, :100].mean() < 5 and out[:, 124:].mean() > 250
    with pytest.raises(ValueError):
        resize_image(img.astype(np.float32), 224)


def test_quat2axisangle_matches_scipy():
    Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        if q[3] < 0:
            q = -q  # same rotation; robosuite's formula assumes w >= 0 for the short angle
        np.testing.assert_allclose(quat2axisangle(q), Rotation.from_quat(q).as_rotvec(), atol=1e-6)
    assert np.array_equal(quat2axisangle(np.array([0.0, 0.0, 0.0, 1.0])), np.zeros(3))


def test_actions_from_reply_validates():
    a = actions_from_reply({"actions": np.zeros((8, 7), np.float32)}, 7)
    assert a.shape == (8, 7)
    assert actions_from_reply({"actions": np.zeros(4)}, 4).shape == (1, 4)
    for bad in ({}, {"actions": np.zeros((8, 3))}, {"actions": np.full((2, 4), np.nan)}, [1, 2]):
        with pytest.raises(PearlSimError):
            actions_from_reply(bad, 4)


def test_parse_host_port_and_resize_metadata():
    assert parse_host_port("localhost:8000") == ("localhost", 8000)
    assert parse_host_port("ws://10.0.0.1:9/") == ("10.0.0.1", 9)
    with pytest.raises(ValueError):
        parse_host_port("nohost")
    assert _resolve_resize({}, 0) == 224
    assert _resolve_resize({"image_size": 128}, 0) == 128
    assert _resolve_resize({"image_size": [96, 96]}, 0) == 96
    assert _resolve_resize({"image_size": 128}, 64) == 64


def test_libero_config_written_for_prompting_packaging(tmp_path, monkeypatch):
    import sys

    from pearl_sim.eval_libero import ensure_libero_config

    pkg = tmp_path / "site" / "libero" / "libero"
    pkg.mkdir(parents=True)
    (pkg.parent / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text('answer = input("Do you want to specify a custom path? (Y/N): ")\n')
    monkeypatch.syspath_prepend(str(tmp_path / "site"))
    for m in [m for m in sys.modules if m == "libero" or m.startswith("libero.")]:
        monkeypatch.delitem(sys.modules, m)
    monkeypatch.setenv("LIBERO_CONFIG_PATH", str(tmp_path / "cfg"))
    ensure_libero_config()
    cfg = (tmp_path / "cfg" / "config.yaml").read_text()
    for key in ("benchmark_root", "bddl_files", "init_states", "datasets", "assets"):
        assert f"{key}: " in cfg
    assert str(pkg / "bddl_files") in cfg
    # a non-prompting packaging gets no config file
    (pkg / "__init__.py").write_text("x = 1\n")
    monkeypatch.setenv("LIBERO_CONFIG_PATH", str(tmp_path / "cfg2"))
    ensure_libero_config()
    assert not (tmp_path / "cfg2").exists()


def test_state_window_pads_with_the_first_state_and_keeps_the_last():
    from pearl_sim.common import history_len_of, state_window

    s = [np.full(2, i, np.float32) for i in range(5)]
    assert state_window(s, 0) is None and state_window([], 3) is None
    w = state_window(s[:2], 4)
    assert [int(x[0]) for x in w] == [0, 0, 0, 1]
    assert [int(x[0]) for x in state_window(s, 3)] == [2, 3, 4]
    assert history_len_of({"history": 8}) == 8
    assert history_len_of({}) == 0 and history_len_of(None) == 0 and history_len_of({"history": "x"}) == 0


def test_libero_request_sends_the_per_step_history():
    from pearl_sim.eval_libero import libero_request

    obs = {
        "agentview_image": np.zeros((16, 16, 3), np.uint8),
        "robot0_eye_in_hand_image": np.zeros((16, 16, 3), np.uint8),
        "robot0_eef_pos": np.array([0.1, 0.2, 0.3]),
        "robot0_eef_quat": np.array([0.0, 0.0, 0.0, 1.0]),
        "robot0_gripper_qpos": np.array([0.04, -0.04]),
    }
    hist = [np.full(8, i, np.float32) for i in range(3)]
    req, _ = libero_request(obs, "pick", 8, reset=True, history=hist)
    assert req["observation/state_history"].shape == (3, 8)
    assert req["observation/state_history"].dtype == np.float32
    assert req["observation/state"].shape == (8,)
    req, _ = libero_request(obs, "pick", 8, reset=False)
    assert "observation/state_history" not in req and "reset" not in req
