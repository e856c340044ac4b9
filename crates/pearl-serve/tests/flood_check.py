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

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # wire.py beside this script
from wire import mp_unpack, ndarray, mp_pack_top, ws_recv, ws_send, ws_connect  # noqa: E402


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
