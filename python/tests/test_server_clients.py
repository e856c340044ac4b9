"""Tests against a running Rust policy server (`pearl serve`).

Skipped unless PEARL_SERVER_URL=host:port is set. Optional:
  PEARL_ACT_URL   full URL of the OFT-style JSON endpoint (default http://<PEARL_SERVER_URL>/act)
  PEARL_IMAGE_SIZE, PEARL_STATE_DIM  override what is sent (default: from server metadata, else 224 / 8)

Checks, with unmodified clients:
  1. openpi_client.WebsocketClientPolicy: metadata on connect; infer -> `actions` of shape (H, action_dim);
  2. the same connection serves several requests (a `reset: True` first, then plain ones);
  3. a malformed request gets an error, not a crash: the server stays up for a new connection;
  4. GET /healthz answers 200;
  5. POST /act with a json_numpy body in OFT's format -> a list of H arrays of action_dim floats.
"""

from __future__ import annotations

import json
import os
import urllib.error
import urllib.request

import numpy as np
import pytest

from pearl_sim.common import json_numpy_dumps, json_numpy_loads, parse_host_port

URL = os.environ.get("PEARL_SERVER_URL")
pytestmark = pytest.mark.skipif(not URL, reason="set PEARL_SERVER_URL=host:port to test a running server")


def _meta_int(meta: dict, keys: tuple[str, ...], default: int) -> int:
    for k in keys:
        v = meta.get(k) if isinstance(meta, dict) else None
        if isinstance(v, (int, np.integer)) and v > 0:
            return int(v)
        if isinstance(v, (list, tuple)) and v and isinstance(v[0], (int, np.integer)):
            return int(v[0])
    return default


@pytest.fixture(scope="module")
def client():
    from openpi_client import websocket_client_policy

    host, port = parse_host_port(URL)
    c = websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
    yield c
    try:
        c._ws.close()
    except Exception:
        pass


@pytest.fixture(scope="module")
def shapes(client):
    meta = client.get_server_metadata()
    size = int(os.environ.get("PEARL_IMAGE_SIZE", 0)) or _meta_int(meta, ("image_size", "image_resolution"), 224)
    state_dim = int(os.environ.get("PEARL_STATE_DIM", 0)) or _meta_int(meta, ("state_dim", "proprio_dim"), 8)
    action_dim = _meta_int(meta, ("action_dim",), 0)
    horizon = _meta_int(meta, ("action_horizon", "horizon", "chunk_size"), 0)
    return {"size": size, "state_dim": state_dim, "action_dim": action_dim, "horizon": horizon}


def _obs(shapes, seed=0, reset=False):
    rng = np.random.default_rng(seed)
    s = shapes["size"]
    obs = {
        "observation/image": rng.integers(0, 256, (s, s, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (s, s, 3), dtype=np.uint8),
        "observation/state": rng.normal(size=shapes["state_dim"]).astype(np.float32),
        "prompt": "pick up the alphabet soup and place it in the basket",
    }
    if reset:
        obs["reset"] = True
    return obs


def _check_chunk(actions, shapes):
    a = np.asarray(actions)
    assert a.ndim == 2 and a.shape[0] >= 1, a.shape
    if shapes["action_dim"]:
        assert a.shape[1] == shapes["action_dim"]
    if shapes["horizon"]:
        assert a.shape[0] == shapes["horizon"]
    assert np.all(np.isfinite(a))
    return a


def test_metadata(client):
    meta = client.get_server_metadata()
    assert isinstance(meta, dict)


def test_openpi_infer_chunk(client, shapes):
    out = client.infer(_obs(shapes, reset=True))
    assert isinstance(out, dict) and "actions" in out
    a = _check_chunk(out["actions"], shapes)
    print("openpi chunk", a.shape, {k: v for k, v in out.items() if k != "actions"})


def test_openpi_several_requests_one_connection(client, shapes):
    a1 = _check_chunk(client.infer(_obs(shapes, seed=1, reset=True))["actions"], shapes)
    a2 = _check_chunk(client.infer(_obs(shapes, seed=2))["actions"], shapes)
    assert a1.shape == a2.shape


def test_bad_request_is_an_error_not_a_crash(shapes):
    from openpi_client import websocket_client_policy

    host, port = parse_host_port(URL)
    c = websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
    bad = {"observation/image": np.zeros((3,), np.uint8), "prompt": 5}
    with pytest.raises(Exception):
        c.infer(bad)
    # the server is still alive and serves a fresh connection
    c2 = websocket_client_policy.WebsocketClientPolicy(host=host, port=port)
    _check_chunk(c2.infer(_obs(shapes, reset=True))["actions"], shapes)


def test_healthz():
    host, port = parse_host_port(URL)
    with urllib.request.urlopen(f"http://{host}:{port}/healthz", timeout=30) as r:
        assert r.status == 200


def _post_act(body: str):
    host, port = parse_host_port(URL)
    url = os.environ.get("PEARL_ACT_URL", f"http://{host}:{port}/act")
    req = urllib.request.Request(url, data=body.encode(), headers={"Content-Type": "application/json"}, method="POST")
    with urllib.request.urlopen(req, timeout=120) as r:
        return r.status, r.read()


def test_oft_act_json_numpy(shapes):
    o = _obs(shapes, seed=3)
    payload = {
        "full_image": o["observation/image"],
        "wrist_image": o["observation/wrist_image"],
        "state": o["observation/state"],
        "instruction": o["prompt"],
    }
    try:  # encode with the json-numpy package when present (what OFT clients use), else by hand
        import json_numpy

        body = json_numpy.dumps(payload)
    except ImportError:
        body = json_numpy_dumps(payload)
    status, raw = _post_act(body)
    assert status == 200
    reply = json_numpy_loads(raw)
    assert isinstance(reply, list) and len(reply) >= 1, type(reply)
    a = _check_chunk(np.stack([np.asarray(x, dtype=np.float64).reshape(-1) for x in reply]), shapes)
    print("OFT /act chunk", a.shape)


def test_oft_act_bad_body_is_a_client_error():
    try:
        status, _ = _post_act(json.dumps({"instruction": 3}))
    except urllib.error.HTTPError as e:
        status = e.code
    assert 400 <= status < 500
