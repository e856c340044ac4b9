#!/usr/bin/env python3
"""Functional check: idle and slowloris connections must not lock out a normal client.

Opens IDLE idle TCP connections (reopened when the server closes them) and SLOW slowloris
clients (one header byte per second, reconnecting when closed) against a running
`pearl serve`, then times `curl /healthz` and one openpi-style websocket request (msgpack
observation, as openpi-client sends it) every second. Prints what it measured and exits 1
when a probe was not answered within --limit seconds. Python stdlib only (plus `curl` when
it is installed; urllib otherwise).

    pearl serve --random-init --port 8765 &
    python3 crates/pearl-serve/tests/flood_check.py --port 8765

or let it start the server:  --pearl target/debug/pearl  (a free port is picked).
`--attacker-ips N` spreads the attack over 127.0.1.1..N (default: from 127.0.0.1, the same
address as the normal client, the harder case for per-address limits).
"""

import argparse
import base64
import json
import os
import random
import resource
import selectors
import shutil
import socket
import struct
import subprocess
import sys
import threading
import time
import urllib.request

# ---------- msgpack (the subset openpi uses) ----------


def mp_pack(v, out):
    if v is None:
        out.append(0xC0)
    elif v is True or v is False:
        out.append(0xC3 if v else 0xC2)
    elif isinstance(v, int):
        if 0 <= v < 128:
            out.append(v)
        else:
            out += b"\xcf" + struct.pack(">Q", v)
    elif isinstance(v, float):
        out += b"\xcb" + struct.pack(">d", v)
    elif isinstance(v, str):
        b = v.encode()
        if len(b) < 32:
            out.append(0xA0 | len(b))
        else:
            out += b"\xdb" + struct.pack(">I", len(b))
        out += b
    elif isinstance(v, (bytes, bytearray)):
        out += b"\xc6" + struct.pack(">I", len(v)) + v
    elif isinstance(v, (list, tuple)):
        out += b"\xdd" + struct.pack(">I", len(v))
        for x in v:
            mp_pack(x, out)
    elif isinstance(v, dict):
        out += b"\xdf" + struct.pack(">I", len(v))
        for k, x in v.items():
            mp_pack(k, out)
            mp_pack(x, out)
    else:
        raise TypeError(type(v))
    return out


def mp_unpack(b, i=0):
    t = b[i]
    i += 1
    if t < 0x80:
        return t, i
    if t >= 0xE0:
        return t - 256, i
    if 0x80 <= t <= 0x8F:
        return mp_map(b, i, t & 0x0F)
    if 0x90 <= t <= 0x9F:
        return mp_arr(b, i, t & 0x0F)
    if 0xA0 <= t <= 0xBF:
        n = t & 0x1F
        return b[i : i + n].decode(), i + n
    fixed = {0xC0: None, 0xC2: False, 0xC3: True}
    if t in fixed:
        return fixed[t], i
    ints = {0xCC: ">B", 0xCD: ">H", 0xCE: ">I", 0xCF: ">Q", 0xD0: ">b", 0xD1: ">h", 0xD2: ">i", 0xD3: ">q", 0xCA: ">f", 0xCB: ">d"}
    if t in ints:
        f = ints[t]
        n = struct.calcsize(f)
        return struct.unpack(f, b[i : i + n])[0], i + n
    lens = {0xC4: ">B", 0xC5: ">H", 0xC6: ">I", 0xD9: ">B", 0xDA: ">H", 0xDB: ">I"}
    if t in lens:
        f = lens[t]
        k = struct.calcsize(f)
        n = struct.unpack(f, b[i : i + k])[0]
        i += k
        raw = b[i : i + n]
        return (raw if t in (0xC4, 0xC5, 0xC6) else raw.decode()), i + n
    if t in (0xDC, 0xDD, 0xDE, 0xDF):
        f = ">H" if t in (0xDC, 0xDE) else ">I"
        k = struct.calcsize(f)
        n = struct.unpack(f, b[i : i + k])[0]
        return (mp_arr if t in (0xDC, 0xDD) else mp_map)(b, i + k, n)
    raise ValueError(f"msgpack type 0x{t:02x}")


def mp_map(b, i, n):
    d = {}
    for _ in range(n):
        k, i = mp_unpack(b, i)
        v, i = mp_unpack(b, i)
        d[k.decode() if isinstance(k, bytes) else k] = v
    return d, i


def mp_arr(b, i, n):
    a = []
    for _ in range(n):
        v, i = mp_unpack(b, i)
        a.append(v)
    return a, i


def ndarray(dtype, shape, data):
    # msgpack_numpy.pack_array: bin keys.
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": list(shape)}


def mp_pack_top(v):
    # dict keys may be bytes (bin) here
    out = bytearray()

    def pack(x):
        if isinstance(x, dict):
            out.extend(b"\xdf" + struct.pack(">I", len(x)))
            for k, y in x.items():
                if isinstance(k, bytes):
                    out.extend(b"\xc4" + bytes([len(k)]) + k)
                else:
                    mp_pack(k, out)
                pack(y)
        else:
            mp_pack(x, out)

    pack(v)
    return bytes(out)


# ---------- websocket client ----------


def recv_exact(s, n):
    buf = bytearray()
    while len(buf) < n:
        c = s.recv(n - len(buf))
        if not c:
            raise ConnectionError("closed")
        buf += c
    return bytes(buf)


def ws_recv(s):
    h = recv_exact(s, 2)
    op, n = h[0] & 0x0F, h[1] & 0x7F
    if n == 126:
        n = struct.unpack(">H", recv_exact(s, 2))[0]
    elif n == 127:
        n = struct.unpack(">Q", recv_exact(s, 8))[0]
    return op, recv_exact(s, n)


def ws_send(s, payload, op=2):
    mask = os.urandom(4)
    head = bytes([0x80 | op, 0x80 | 127]) + struct.pack(">Q", len(payload)) + mask
    body = bytes(b ^ mask[i % 4] for i, b in enumerate(payload)) if len(payload) < 4096 else xor(payload, mask)
    s.sendall(head + body)


def xor(payload, mask):
    m = int.from_bytes(mask * (len(payload) // 4 + 1), "little")
    p = int.from_bytes(payload, "little")
    return (p ^ (m & ((1 << (8 * len(payload))) - 1))).to_bytes(len(payload), "little")


def ws_connect(port, timeout):
    s = socket.create_connection(("127.0.0.1", port), timeout=timeout)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall(
        (
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        c = s.recv(1)
        if not c:
            raise ConnectionError("closed during the handshake")
        head += c
    if not head.startswith(b"HTTP/1.1 101"):
        raise ConnectionError(head.split(b"\r\n")[0].decode())
    op, meta = ws_recv(s)
    return s, mp_unpack(meta)[0]


def openpi_request(port, timeout):
    """One openpi-style round trip on a fresh websocket; returns seconds (connect included)."""
    t0 = time.monotonic()
    s, meta = ws_connect(port, timeout)
    try:
        side = 224
        obs = {}
        for cam in meta["cameras"]:
            obs[f"observation/{cam}"] = ndarray("|u1", (side, side, 3), bytes(side * side * 3))
        obs["observation/state"] = ndarray("<f8", (meta["state_dim"],), struct.pack(f"<{meta['state_dim']}d", *([0.1] * meta["state_dim"])))
        obs["prompt"] = "pick up the object and place it in the basket"
        ws_send(s, mp_pack_top(obs))
        op, reply = ws_recv(s)
        if op != 2:
            raise RuntimeError(f"error frame: {reply[:200]!r}")
        r = mp_unpack(reply)[0]
        shape = r["actions"]["shape"]
        if shape != [meta["action_horizon"], meta["action_dim"]]:
            raise RuntimeError(f"actions shape {shape}")
        return time.monotonic() - t0
    finally:
        s.close()


def healthz(port, timeout):
    t0 = time.monotonic()
    url = f"http://127.0.0.1:{port}/healthz"
    if shutil.which("curl"):
        r = subprocess.run(["curl", "-s", "--max-time", str(timeout), url], capture_output=True, text=True)
        ok = r.returncode == 0 and r.stdout == "OK\n"
        if not ok:
            raise RuntimeError(f"curl rc {r.returncode} {r.stdout!r}")
    else:
        with urllib.request.urlopen(url, timeout=timeout) as resp:
            if resp.read() != b"OK\n":
                raise RuntimeError("bad body")
    return time.monotonic() - t0


def stats(port):
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/stats", timeout=5) as r:
        return json.loads(r.read())


# ---------- attackers ----------


class Flood:
    def __init__(self, port, idle, slow, ips):
        self.port, self.idle_n, self.slow_n, self.ips = port, idle, slow, ips
        self.stop = threading.Event()
        self.opened = 0
        self.closed_by_server = 0
        self.connect_errors = 0
        self.lock = threading.Lock()

    def src(self, i):
        if self.ips <= 0:
            return None
        k = i % self.ips + 1
        return (f"127.0.1.{k}", 0)

    def connect(self, i):
        try:
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            if self.src(i):
                s.bind(self.src(i))
            s.settimeout(2)
            s.connect(("127.0.0.1", self.port))
            s.setblocking(False)
            with self.lock:
                self.opened += 1
            return s
        except OSError:
            with self.lock:
                self.connect_errors += 1
            return None

    def idle_loop(self):
        sel = selectors.DefaultSelector()
        for i in range(self.idle_n):
            s = self.connect(i)
            if s:
                sel.register(s, selectors.EVENT_READ, i)
        while not self.stop.is_set():
            for key, _ in sel.select(timeout=0.2):
                s, i = key.fileobj, key.data
                try:
                    data = s.recv(4096)
                except OSError:
                    data = b""
                if not data:
                    sel.unregister(s)
                    s.close()
                    with self.lock:
                        self.closed_by_server += 1
                    n = self.connect(i)  # keep the count up
                    if n:
                        sel.register(n, selectors.EVENT_READ, i)
        for key in list(sel.get_map().values()):
            key.fileobj.close()

    def slow_loop(self, i):
        req = b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Pad: " + b"a" * 10_000
        s, pos = None, 0
        while not self.stop.is_set():
            if s is None:
                s, pos = self.connect(10_000 + i), 0
                if s is None:
                    time.sleep(1)
                    continue
            try:
                s.send(req[pos : pos + 1])
                pos = (pos + 1) % len(req)
            except OSError:
                with self.lock:
                    self.closed_by_server += 1
                s.close()
                s = None
                continue
            self.stop.wait(1.0)
        if s:
            s.close()

    def start(self):
        self.threads = [threading.Thread(target=self.idle_loop, daemon=True)]
        self.threads += [threading.Thread(target=self.slow_loop, args=(i,), daemon=True) for i in range(self.slow_n)]
        for t in self.threads:
            t.start()

    def finish(self):
        self.stop.set()
        for t in self.threads:
            t.join(timeout=5)


def probe(port, limit, label, rows):
    for name, f in (("healthz", healthz), ("openpi", openpi_request)):
        try:
            dt = f(port, max(limit * 5, 5))
            rows.append((label, name, dt, None))
        except Exception as e:  # noqa: BLE001 - report every failure
            rows.append((label, name, None, f"{type(e).__name__}: {e}"))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--port", type=int)
    ap.add_argument("--pearl", help="start `PEARL serve --random-init` on a free port")
    ap.add_argument("--idle", type=int, default=1000)
    ap.add_argument("--slow", type=int, default=50)
    ap.add_argument("--attacker-ips", type=int, default=0)
    ap.add_argument("--seconds", type=int, default=12, help="probing time under attack")
    ap.add_argument("--limit", type=float, default=1.0, help="seconds a probe may take")
    a = ap.parse_args()

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = a.idle + a.slow + 256
    if soft < want:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(want, hard), hard))
    print(f"RLIMIT_NOFILE {resource.getrlimit(resource.RLIMIT_NOFILE)[0]}")

    server = None
    port = a.port
    if a.pearl:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        # The server's own descriptor limit: raise it in the child too.
        server = subprocess.Popen([a.pearl, "serve", "--random-init", "--port", str(port)], stderr=subprocess.PIPE, text=True)
        for line in server.stderr:
            sys.stderr.write(line)
            if "listening on" in line:
                break
        threading.Thread(target=lambda: [None for _ in server.stderr], daemon=True).start()
    if not port:
        ap.error("give --port or --pearl")

    rows = []
    try:
        probe(port, a.limit, "baseline", rows)
        probe(port, a.limit, "baseline", rows)
        flood = Flood(port, a.idle, a.slow, a.attacker_ips)
        t0 = time.monotonic()
        flood.start()
        time.sleep(2.0)
        print(f"attack up: {flood.opened} connections opened in {time.monotonic() - t0:.1f}s")
        end = time.monotonic() + a.seconds
        while time.monotonic() < end:
            t = time.monotonic()
            probe(port, a.limit, f"attack+{t - t0:4.1f}s", rows)
            time.sleep(max(0.0, 1.0 - (time.monotonic() - t)))
        st = stats(port)
        flood.finish()
        print(
            f"attack: {flood.opened} connections opened, {flood.closed_by_server} closed by the "
            f"server (and reopened), {flood.connect_errors} connect errors"
        )
        print("server /stats:", json.dumps({k: st.get(k) for k in ("http_connections", "idle_evictions", "buffer_refusals", "buffered_bytes", "requests", "batches", "bad_requests")}))
    finally:
        if server:
            server.terminate()
            server.wait(timeout=10)

    print(f"{'when':<14} {'probe':<8} {'seconds':>8}  result")
    bad = 0
    for label, name, dt, err in rows:
        ok = err is None and dt <= a.limit
        bad += (not ok) and not label.startswith("baseline")
        print(f"{label:<14} {name:<8} {dt if dt is not None else float('nan'):8.3f}  {'ok' if ok else 'SLOW/FAILED ' + (err or '')}")
    under = [r for r in rows if not r[0].startswith("baseline")]
    for name in ("healthz", "openpi"):
        ts = [r[2] for r in under if r[1] == name and r[2] is not None]
        fails = sum(1 for r in under if r[1] == name and r[2] is None)
        if ts:
            print(f"under attack, {name}: {len(ts)} answered, max {max(ts):.3f}s, median {sorted(ts)[len(ts) // 2]:.3f}s, {fails} failed")
        else:
            print(f"under attack, {name}: none answered, {fails} failed")
    print("PASS" if bad == 0 else f"FAIL: {bad} probes over {a.limit}s or failed")
    sys.exit(0 if bad == 0 else 1)


if __name__ == "__main__":
    main()
