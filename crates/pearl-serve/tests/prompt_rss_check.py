#!/usr/bin/env python3
"""Measure what long prompts cost a normal client, and the server's peak memory per request.

Starts `PEARL serve --random-init --preset small` on a free loopback port and measures:

1. Latency of a normal openpi websocket client (persistent connection, short prompt, images
   of the server's `image_size`) alone, while a second client continuously sends the longest
   prompt the server accepts (found first by growing the prompt until it is refused), and
   while a second client sends a 4 KB prompt (expected: refused; the error text is printed),
   every --kb4-interval s (with_4kb) and back to back (with_4kb_flood: a reconnect + refusal
   flood, which on a small machine measures CPU contention, the Python client's included).
   The phases are interleaved (A B C D A B C D ...) so that a busy machine's noise spreads
   over all of them; the server's and this script's CPU use per phase are printed. Target: the 4 KB client adds at most 20% to the normal client's
   latency, or is refused.
2. Peak RSS (`VmHWM`, /proc/PID/status) of the server after start-up + idle, and for each of:
   the largest msgpack request accepted (just under --max-request-bytes: 1024x1024 images plus
   an ignored padding field), a JSON `POST /act` body just under the limit, the longest
   accepted prompt. The peak is reset before each request (`echo 5 > /proc/PID/clear_refs`)
   so each figure is that request's own peak (the cumulative VmHWM is printed too). Measured
   right after a warm-up of 6 ordinary requests, before the latency phases. Each peak is given
   as a ratio to the idle resident size (model loaded, nothing served yet) and to the warm
   one (after the warm-up: the ordinary forward's working set). Target: within 2x.

Prints a JSON summary at the end. Python stdlib only; Linux only (/proc).

    python3 crates/pearl-serve/tests/prompt_rss_check.py --pearl target/debug/pearl
"""

import argparse
import base64
import http.client
import json
import os
import socket
import statistics
import struct
import subprocess
import sys
import threading
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # wire.py beside this script
from wire import mp_unpack, ndarray, mp_pack_top, ws_recv, ws_send, ws_connect  # noqa: E402

class Refused(Exception):
    pass


def observation(meta, prompt, side=None, pad=0):
    side = side or meta["image_size"]
    obs = {}
    for cam in meta["cameras"]:
        obs[f"observation/{cam}"] = ndarray("|u1", (side, side, 3), bytes(side * side * 3))
    sd = meta["state_dim"]
    obs["observation/state"] = ndarray("<f8", (sd,), struct.pack(f"<{sd}d", *([0.1] * sd)))
    obs["prompt"] = prompt
    if pad:
        obs["padding"] = bytes(pad)  # an unknown key: ignored by the server
    return obs


def ws_request(s, meta, payload):
    """One request on an open websocket; returns seconds. Raises Refused on an error frame."""
    t0 = time.monotonic()
    ws_send(s, payload)
    op, reply = ws_recv(s)
    dt = time.monotonic() - t0
    if op == 1:
        raise Refused(reply.decode(errors="replace"))
    if op != 2:
        raise RuntimeError(f"frame op {op}: {reply[:200]!r}")
    r = mp_unpack(reply)[0]
    if "actions" not in r:
        raise RuntimeError(f"no actions: {list(r)}")
    shape = r["actions"]["shape"]
    if shape != [meta["action_horizon"], meta["action_dim"]]:
        raise RuntimeError(f"actions shape {shape}")
    return dt


def one_shot(port, meta, payload, timeout=300):
    """Fresh connection, one request. Returns (seconds, None) or (None, error text)."""
    s, _ = ws_connect(port, timeout)
    try:
        return ws_request(s, meta, payload), None
    except Refused as e:
        return None, str(e)
    finally:
        s.close()


# ---------- server memory ----------


def proc_status(pid):
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            k, _, v = line.partition(":")
            if k in ("VmHWM", "VmRSS"):
                out[k] = int(v.split()[0]) / 1024.0  # kB -> MiB
    return out


def cpu_seconds(pid):
    """utime + stime of a process, seconds."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def reset_peak(pid):
    try:
        with open(f"/proc/{pid}/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


# ---------- phases ----------

WORDS = ["pick", "up", "the", "cup"]
SHORT = "pick up the cup"


def words_prompt(n):
    return " ".join(WORDS[i % len(WORDS)] for i in range(n))


def find_longest(port, meta):
    """Grow the prompt (in words) until refused, then bisect. Returns a dict."""
    def ok(n):
        dt, err = one_shot(port, meta, mp_pack_top(observation(meta, words_prompt(n))))
        return err is None, err

    lo, hi, n = 0, None, 16
    while hi is None:
        good, err = ok(n)
        if good:
            lo, n = n, n * 2
        else:
            hi, hi_err = n, err
    while hi - lo > 1:
        mid = (lo + hi) // 2
        good, err = ok(mid)
        if good:
            lo = mid
        else:
            hi, hi_err = mid, err
    _, err2 = ok(hi + 1)

    def toks(e):
        try:
            return int(e.split("prompt is ")[1].split()[0])
        except (IndexError, ValueError):
            return None

    t1, t2 = toks(hi_err), toks(err2)
    per_word = (t2 - t1) if (t1 is not None and t2 is not None) else None
    return {
        "max_words": lo,
        "max_bytes": len(words_prompt(lo).encode()),
        "max_tokens": (t1 - per_word) if per_word else None,
        "refused_words": hi,
        "refused_bytes": len(words_prompt(hi).encode()),
        "refused_tokens": t1,
        "refused_error": hi_err,
    }


def byte_cap_probe(port, meta):
    """Prompts of few, long (out-of-vocabulary) words: the 4096-byte cap, not tokens."""
    word = "x" * 63
    out = {}
    for nbytes in (4096, 4097):
        p = " ".join([word] * (nbytes // 64 + 1))[:nbytes]
        dt, err = one_shot(port, meta, mp_pack_top(observation(meta, p)))
        out[str(nbytes)] = "accepted" if err is None else err
    return out


class Background:
    """A second client sending `prompt` back to back (reconnecting after a refusal)."""

    def __init__(self, port, meta, prompt, interval=0.0):
        self.port, self.meta, self.interval = port, meta, interval
        self.payload = mp_pack_top(observation(meta, prompt))
        self.stop = threading.Event()
        self.ok, self.refused, self.errors, self.times = 0, 0, 0, []
        self.last_error = None
        self.t = threading.Thread(target=self.loop, daemon=True)

    def loop(self):
        s = None
        while not self.stop.is_set():
            t0 = time.monotonic()
            try:
                if s is None:
                    s, _ = ws_connect(self.port, 300)
                self.times.append(ws_request(s, self.meta, self.payload))
                self.ok += 1
            except Refused as e:
                self.refused += 1
                self.last_error = str(e)
                s.close()
                s = None
            except Exception as e:  # noqa: BLE001
                self.errors += 1
                self.last_error = f"{type(e).__name__}: {e}"
                if s:
                    s.close()
                s = None
                time.sleep(0.05)
            if self.interval:
                self.stop.wait(max(0.0, t0 + self.interval - time.monotonic()))
        if s:
            s.close()

    def __enter__(self):
        self.t.start()
        time.sleep(0.5)  # let it get going
        return self

    def __exit__(self, *a):
        self.stop.set()
        self.t.join(timeout=120)


def normal_client(port, meta, n):
    s, _ = ws_connect(port, 300)
    try:
        payload = mp_pack_top(observation(meta, SHORT))
        return [ws_request(s, meta, payload) for _ in range(n)]
    finally:
        s.close()


def summary(ts):
    ts = sorted(ts)
    if not ts:
        return {"n": 0}
    p90 = ts[min(len(ts) - 1, int(round(0.9 * (len(ts) - 1))))]
    return {"n": len(ts), "median_ms": round(statistics.median(ts) * 1e3, 1), "p90_ms": round(p90 * 1e3, 1)}


def http_act(port, body, timeout=300):
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        c.request("POST", "/act", body=body, headers={"Content-Type": "application/json"})
        r = c.getresponse()
        return r.status, r.read()
    finally:
        c.close()


def json_act_body(meta, limit):
    side = 1024
    cams = {}
    for j, cam in enumerate(meta["cameras"]):
        s = side if j == 0 else 768
        cams[f"observation/{cam}"] = {"__numpy__": base64.b64encode(bytes(s * s * 3)).decode(), "dtype": "|u1", "shape": [s, s, 3]}
    body = {**cams, "state": [0.1] * meta["state_dim"], "instruction": SHORT, "padding": ""}
    base = len(json.dumps(body).encode())
    body["padding"] = "p" * max(0, limit - 1024 - base)
    return json.dumps(body).encode()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pearl", required=True, help="the pearl binary (e.g. target/debug/pearl)")
    ap.add_argument("--preset", default="small")
    ap.add_argument("--requests", type=int, default=16, help="normal-client requests per condition")
    ap.add_argument("--rounds", type=int, default=4, help="interleaved A B C rounds")
    ap.add_argument("--kb4-interval", type=float, default=0.1, help="seconds between the 4 KB client's requests (with_4kb)")
    ap.add_argument("--max-request-bytes", type=int, default=8 * 1024 * 1024)
    ap.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more `pearl serve` flags")
    a = ap.parse_args()

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [a.pearl, "serve", "--random-init", "--preset", a.preset, "--port", str(port), "--max-request-bytes", str(a.max_request_bytes)] + a.extra
    print("server:", " ".join(cmd), flush=True)
    server = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
    for line in server.stderr:
        sys.stderr.write(line)
        if "listening on" in line:
            break
    else:
        sys.exit("server did not start")
    threading.Thread(target=lambda: [None for _ in server.stderr], daemon=True).start()
    pid = server.pid
    res = {"server": " ".join(cmd), "build": os.path.basename(os.path.dirname(os.path.abspath(a.pearl))), "cpus": os.cpu_count(), "loadavg_start": os.getloadavg()[0]}
    try:
        s, meta = ws_connect(port, 30)
        s.close()
        res["meta"] = {k: meta.get(k) for k in ("model", "image_size", "cameras", "max_prompt_tokens", "max_request_bytes", "max_batch")}
        time.sleep(2.0)
        mem = {"idle": proc_status(pid)}
        # warm-up (allocator pools, first forward), then the steady resident size
        normal_client(port, meta, 6)
        time.sleep(1.0)
        mem["after_warmup"] = proc_status(pid)
        idle_rss = mem["idle"]["VmRSS"]
        warm_rss = mem["after_warmup"]["VmRSS"]
        print(f"idle: {mem['idle']}  after warm-up: {mem['after_warmup']}", flush=True)

        # --- the longest accepted prompt ---
        longest = find_longest(port, meta)
        res["longest_prompt"] = longest
        res["byte_cap"] = byte_cap_probe(port, meta)
        print("longest accepted prompt:", json.dumps(longest), flush=True)
        print("4096/4097-byte prompts of long words:", json.dumps(res["byte_cap"]), flush=True)
        long_prompt = words_prompt(longest["max_words"])
        kb4 = words_prompt(2000).encode()[:4096].decode().rstrip()
        dt, err = one_shot(port, meta, mp_pack_top(observation(meta, kb4)))
        res["prompt_4kb"] = {"bytes": len(kb4.encode()), "result": "accepted" if err is None else "refused", "error": err}
        print(f"4 KB prompt ({len(kb4.encode())} bytes):", err or "accepted", flush=True)
        # one request alone, fresh connection each (connect excluded), short / longest interleaved
        single = {"short": [], "longest": []}
        for _ in range(5):
            for k, p in (("short", SHORT), ("longest", long_prompt)):
                dt, err = one_shot(port, meta, mp_pack_top(observation(meta, p)))
                if dt:
                    single[k].append(dt)
        res["single_request"] = {k: summary(v) for k, v in single.items()}
        print("single requests alone:", json.dumps(res["single_request"]), flush=True)

        # --- peak RSS per large request ---
        limit = meta.get("max_request_bytes") or a.max_request_bytes

        def measure(name, fn):
            reset_ok = reset_peak(pid)
            time.sleep(0.2)
            before = proc_status(pid)
            outcome = fn()
            time.sleep(0.5)
            after = proc_status(pid)
            peak = after["VmHWM"] if reset_ok else max(after["VmHWM"], before["VmHWM"])
            mem[name] = {"outcome": outcome, "peak_mb": round(peak, 1), "ratio_to_idle": round(peak / idle_rss, 2), "ratio_to_warm": round(peak / warm_rss, 2), "rss_before_mb": round(before["VmRSS"], 1), "delta_mb": round(peak - before["VmRSS"], 1), "rss_after_mb": round(after["VmRSS"], 1), "peak_reset": reset_ok}
            print(f"{name}: {mem[name]}", flush=True)

        def big_msgpack():
            base = len(mp_pack_top(observation(meta, SHORT, side=1024)))
            pad = limit - base - 64
            payload = mp_pack_top(observation(meta, SHORT, side=1024, pad=max(0, pad)))
            dt, err = one_shot(port, meta, payload)
            return {"bytes": len(payload), "images": "1024x1024x3 x%d" % len(meta["cameras"]), "result": "accepted" if err is None else err, "seconds": round(dt, 2) if dt else None}

        def big_json():
            body = json_act_body(meta, limit)
            st, reply = http_act(port, body)
            return {"bytes": len(body), "status": st, "reply": reply[:120].decode(errors="replace") if st != 200 else "ok"}

        def longest_req():
            dt, err = one_shot(port, meta, mp_pack_top(observation(meta, long_prompt)))
            return {"tokens": longest["max_tokens"], "result": "accepted" if err is None else err}

        def over_limit():
            base = len(mp_pack_top(observation(meta, SHORT, side=1024)))
            payload = mp_pack_top(observation(meta, SHORT, side=1024, pad=limit - base + 16))
            try:
                dt, err = one_shot(port, meta, payload)
                return {"bytes": len(payload), "result": "accepted" if err is None else err}
            except Exception as e:  # noqa: BLE001
                return {"bytes": len(payload), "result": f"{type(e).__name__}: {e}"}

        measure("normal_request", lambda: normal_client(port, meta, 1) and "ok")
        measure("largest_msgpack", big_msgpack)
        measure("largest_json_act", big_json)
        measure("longest_prompt", longest_req)
        measure("msgpack_over_limit", over_limit)
        mem["cumulative_VmHWM_mb"] = round(proc_status(pid)["VmHWM"], 1)
        res["memory"] = mem
        worst = max(mem[k]["ratio_to_idle"] for k in ("normal_request", "largest_msgpack", "largest_json_act", "longest_prompt", "msgpack_over_limit"))
        worst_warm = max(mem[k]["ratio_to_warm"] for k in ("largest_msgpack", "largest_json_act", "longest_prompt", "msgpack_over_limit"))
        res["target_rss_2x"] = {"met_vs_idle": worst <= 2.0, "worst_ratio_to_idle": worst, "idle_rss_mb": round(idle_rss, 1), "met_vs_warm": worst_warm <= 2.0, "worst_ratio_to_warm": worst_warm, "warm_rss_mb": round(warm_rss, 1)}
        # --- latency, interleaved A (alone) B (with longest) C (with 4 KB) ---
        # with_4kb: the 4 KB client resends every --kb4-interval s (a control loop's rate);
        # with_4kb_flood: back to back, i.e. reconnect + refusal as fast as it can (hundreds/s,
        # the Python client itself then takes a core of this machine).
        bg_cfg = {"with_longest": (long_prompt, 0.0), "with_4kb": (kb4, a.kb4_interval), "with_4kb_flood": (kb4, 0.0)}
        lat = {"alone": [], **{k: [] for k in bg_cfg}}
        bg = {k: {"ok": 0, "refused": 0, "errors": 0, "times": []} for k in bg_cfg}
        cpu = {k: [0.0, 0.0, 0.0] for k in lat}  # server cpu s, this script's cpu s, wall s
        for r in range(a.rounds):
            for cond in lat:
                c0, p0, w0 = cpu_seconds(pid), time.process_time(), time.monotonic()
                if cond == "alone":
                    ts = normal_client(port, meta, a.requests // a.rounds)
                else:
                    with Background(port, meta, *bg_cfg[cond]) as b:
                        ts = normal_client(port, meta, a.requests // a.rounds)
                    for k in ("ok", "refused", "errors"):
                        bg[cond][k] += getattr(b, k)
                    bg[cond]["times"] += b.times
                    bg[cond]["last_error"] = b.last_error
                lat[cond] += ts
                for i, v in enumerate((cpu_seconds(pid) - c0, time.process_time() - p0, time.monotonic() - w0)):
                    cpu[cond][i] += v
                print(f"round {r + 1} {cond:<13} {summary(ts)}", flush=True)
        res["latency"] = {k: summary(v) for k, v in lat.items()}
        for k, (cs, ps, ws) in cpu.items():
            # cores used on average during the phase (0.5 s background start-up included)
            res["latency"][k]["server_cores"] = round(cs / ws, 2)
            res["latency"][k]["script_cores"] = round(ps / ws, 2)
        for cond in bg_cfg:
            b = bg[cond]
            res["latency"][cond]["second_client"] = {"ok": b["ok"], "refused": b["refused"], "errors": b["errors"], "ok_median_ms": summary(b["times"]).get("median_ms"), "last_error": b.get("last_error")}
            res["latency"][cond]["ratio_median"] = round(res["latency"][cond]["median_ms"] / res["latency"]["alone"]["median_ms"], 2)
            res["latency"][cond]["ratio_p90"] = round(res["latency"][cond]["p90_ms"] / res["latency"]["alone"]["p90_ms"], 2)
        r4 = res["latency"]["with_4kb"]
        rf = res["latency"]["with_4kb_flood"]
        refused = all(x["second_client"]["ok"] == 0 and x["second_client"]["refused"] > 0 for x in (r4, rf))
        res["target_4kb"] = {"met": refused or r4["ratio_median"] <= 1.2, "refused": refused, "ratio_median_paced": r4["ratio_median"], "ratio_median_flood": rf["ratio_median"]}

        res["loadavg_end"] = os.getloadavg()[0]
    finally:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()

    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
