"""A tiny openpi-protocol policy server for tests (stands in for the Rust `pearl serve`).

Speaks openpi's websocket wire format (openpi `serving/websocket_policy_server.py` and
`openpi_client/msgpack_numpy.py`; `docs/serving.md`): one binary msgpack metadata frame on connect,
then strictly request -> reply; arrays as openpi_client.msgpack_numpy maps. It returns a
deterministic action chunk computed from the request (so tests can check what was sent).
"""

from __future__ import annotations

import threading
from typing import Any, Callable

import numpy as np
from openpi_client import msgpack_numpy
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import serve


class FakePolicyServer:
    def __init__(self, action_dim: int, horizon: int = 8, metadata: dict | None = None,
                 policy: Callable[[dict], np.ndarray] | None = None):
        self.action_dim, self.horizon = action_dim, horizon
        self.metadata = metadata or {"action_dim": action_dim, "action_horizon": horizon}
        self.policy = policy
        self.requests: list[dict[str, Any]] = []
        self._server = serve(self._handler, "127.0.0.1", 0, compression=None, max_size=None)
        self.port = self._server.socket.getsockname()[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._server.shutdown()
        self._thread.join(timeout=5)

    def _handler(self, ws) -> None:
        try:
            self._serve(ws)
        except ConnectionClosed:
            pass  # a client that goes away without a close frame

    def _serve(self, ws) -> None:
        ws.send(msgpack_numpy.packb(self.metadata))
        for msg in ws:
            if isinstance(msg, str):
                ws.close(1003, "expected binary")
                return
            obs = msgpack_numpy.unpackb(msg)
            self.requests.append(obs)
            if self.policy is not None:
                try:
                    actions = np.asarray(self.policy(obs), dtype=np.float32)
                except Exception as e:  # as openpi's server: a text frame, then close 1011
                    ws.send(f"{type(e).__name__}: {e}")
                    ws.close(1011, "internal error")
                    return
            else:
                actions = np.zeros((self.horizon, self.action_dim), np.float32)
            ws.send(msgpack_numpy.packb({"actions": actions, "policy_timing": {"infer_ms": 0.0}}))
