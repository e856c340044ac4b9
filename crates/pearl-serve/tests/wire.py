"""The wire formats the server check scripts speak, Python stdlib only: the msgpack subset
openpi-client sends (with its numpy extension) and a minimal websocket client."""

import base64
import os
import socket
import struct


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
