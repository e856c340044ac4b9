"""Small pieces shared by the recorder and the evaluation drivers.

Everything here is pure numpy / stdlib so it can be unit-tested without a simulator.
"""

from __future__ import annotations

import base64
import io
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Iterable, Iterator, Sequence

import numpy as np


class PearlSimError(RuntimeError):
    """A user-facing error: the CLI prints its message and exits with status 2 (no traceback)."""


# --------------------------------------------------------------------------------------
# Statistics
# --------------------------------------------------------------------------------------


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (default: 95 %).

    Returns (low, high). For zero trials the interval is the uninformative (0, 1).
    """
    if trials < 0 or successes < 0 or successes > trials:
        raise ValueError(f"need 0 <= successes <= trials, got {successes}/{trials}")
    if trials == 0:
        return 0.0, 1.0
    n = float(trials)
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2.0 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z2 / (4.0 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def success_summary(successes: int, trials: int) -> dict[str, Any]:
    lo, hi = wilson_interval(successes, trials)
    return {
        "successes": int(successes),
        "trials": int(trials),
        "success_rate": (successes / trials) if trials else None,
        "wilson95": [lo, hi],
    }


def runs_summary(runs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """`success_summary` of a task's episodes / trials (dicts with a boolean `success`)."""
    return success_summary(sum(x["success"] for x in runs), len(runs))


def eval_summary(tasks: dict[str, Any], seconds: float, **first: Any) -> dict[str, Any]:
    """The `summary` of an eval results JSON from its per-task entries (`success_summary`
    fields): the keys of `first`, the mean per-task success, the pooled success over every
    trial, each task's rate and the wall time."""
    rates = [v["success_rate"] for v in tasks.values()]
    return {
        **first,
        "mean_task_success": float(np.mean(rates)) if rates else None,
        "overall": success_summary(sum(v["successes"] for v in tasks.values()),
                                   sum(v["trials"] for v in tasks.values())),
        "per_task": {k: v["success_rate"] for k, v in tasks.items()},
        "seconds": seconds,
    }


# --------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------


def episode_arrays(images: Sequence[np.ndarray], wrists: Sequence[np.ndarray], states: Sequence[np.ndarray],
                   actions: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
    """One recorded episode as the recorders' LeRobot feature arrays (both cameras, state, action)."""
    return {
        "observation.images.image": np.stack(images),
        "observation.images.wrist_image": np.stack(wrists),
        "observation.state": np.stack(states).astype(np.float32),
        "action": np.stack(actions).astype(np.float32),
    }


def rotate180(img: np.ndarray) -> np.ndarray:
    """Rotate an HxWxC image by 180 degrees (flip both axes), returned C-contiguous."""
    if img.ndim < 2:
        raise ValueError(f"expected an image with at least 2 dims, got shape {img.shape}")
    return np.ascontiguousarray(img[::-1, ::-1])


def resize_image(img: np.ndarray, size: int | tuple[int, int], jpeg_roundtrip: bool = True) -> np.ndarray:
    """Resize a uint8 HxWx3 image to (h, w) with Lanczos, optionally after a JPEG round trip.

    This mirrors OFT's `resize_image_for_policy` (JPEG encode/decode, then Lanczos-3 with
    anti-aliasing) using Pillow instead of TensorFlow; the result is close but not bit-identical.
    """
    from PIL import Image

    if isinstance(size, int):
        size = (size, size)
    h, w = int(size[0]), int(size[1])
    if h <= 0 or w <= 0:
        raise ValueError(f"resize target must be positive, got {size}")
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"expected uint8 HxWx3, got {img.dtype} {img.shape}")
    pil = Image.fromarray(img)
    if jpeg_roundtrip:
        buf = io.BytesIO()
        pil.save(buf, format="JPEG", quality=95)  # tf.image.encode_jpeg's default quality
        buf.seek(0)
        pil = Image.open(buf).convert("RGB")
    if pil.size != (w, h):
        pil = pil.resize((w, h), resample=Image.LANCZOS)
    return np.asarray(pil, dtype=np.uint8)


def encode_png(img: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def decode_png(data: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), dtype=np.uint8)


# --------------------------------------------------------------------------------------
# Actions
# --------------------------------------------------------------------------------------


def state_window(states: Sequence[np.ndarray], history_len: int) -> list[np.ndarray] | None:
    """The last `history_len` per-step states, oldest first, the first repeated while fewer were
    seen (as the training samples pad an episode's start); None when the server wants none."""
    if history_len <= 0 or not states:
        return None
    window = list(states[-history_len:])
    return [window[0]] * (history_len - len(window)) + window


def history_len_of(metadata: Any) -> int:
    """The proprio history length a Pearl server announces in its metadata (0: none)."""
    try:
        return int((metadata or {}).get("history", 0) or 0)
    except (AttributeError, TypeError, ValueError):
        return 0


def oft_gripper_to_env(actions: np.ndarray) -> np.ndarray:
    """OFT's LIBERO gripper conversion on the last dimension.

    The policy outputs the gripper in [0, 1] with 1 = open (the RLDS/OpenVLA convention);
    LIBERO/robosuite wants -1 = open, +1 = close. OFT does `normalize_gripper_action`
    (2x - 1, binarised with sign) then `invert_gripper_action` (negate). Works on (D,) or (H, D).
    Note: sign(0) = 0, exactly as OFT's np.sign (x = 0.5 gives a zero gripper command).
    """
    a = np.array(actions, dtype=np.float64, copy=True)
    if a.ndim == 0 or a.shape[-1] < 1:
        raise ValueError(f"action must have a last dimension, got shape {a.shape}")
    g = 2.0 * a[..., -1] - 1.0
    a[..., -1] = -np.sign(g)
    return a


# --------------------------------------------------------------------------------------
# Server replies
# --------------------------------------------------------------------------------------


def actions_from_reply(reply: Any, action_dim: int) -> np.ndarray:
    """Validate an openpi-style reply and return its action chunk as float64 (H, action_dim)."""
    if not isinstance(reply, dict) or "actions" not in reply:
        keys = list(reply.keys()) if isinstance(reply, dict) else type(reply).__name__
        raise PearlSimError(f"server reply has no 'actions' (got {keys})")
    a = np.asarray(reply["actions"], dtype=np.float64)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] < action_dim:
        raise PearlSimError(
            f"server returned actions of shape {a.shape}; expected (H >= 1, {action_dim})"
        )
    if not np.all(np.isfinite(a)):
        raise PearlSimError("server returned non-finite actions")
    return a[:, :action_dim]


def parse_host_port(url: str) -> tuple[str, int]:
    """'host:port' or 'ws://host:port' -> (host, port)."""
    u = url.strip()
    for prefix in ("ws://", "http://", "wss://", "https://"):
        if u.startswith(prefix):
            u = u[len(prefix):]
    u = u.rstrip("/")
    if ":" not in u:
        raise ValueError(f"expected host:port, got {url!r}")
    host, port = u.rsplit(":", 1)
    try:
        p = int(port)
    except ValueError as e:
        raise ValueError(f"bad port in {url!r}") from e
    return host or "127.0.0.1", p


def connect_policy(host: str, port: int, timeout_s: float | None = None):
    """Connect an unmodified openpi_client WebsocketClientPolicy, failing clearly if unreachable.

    openpi_client retries forever while the server is down, so probe the TCP port first.
    """
    import socket

    if timeout_s is None:
        timeout_s = float(os.environ.get("PEARL_CONNECT_TIMEOUT", "60"))
    deadline = time.time() + timeout_s
    last_err: Exception | None = None
    while time.time() < deadline:
        try:
            with socket.create_connection((host, port), timeout=5.0):
                last_err = None
                break
        except OSError as e:
            last_err = e
            time.sleep(1.0)
    if last_err is not None:
        raise PearlSimError(f"cannot reach the policy server at {host}:{port}: {last_err}")
    try:
        from openpi_client import websocket_client_policy
    except ImportError as e:  # pragma: no cover - dependency of the package
        raise PearlSimError("openpi-client is not installed: pip install openpi-client") from e
    return websocket_client_policy.WebsocketClientPolicy(host=host, port=port)


def infer(policy, request: dict, action_dim: int) -> np.ndarray:
    """One query; any transport or server-side error is fatal (a PearlSimError), never a sim failure."""
    try:
        reply = policy.infer(request)
    except Exception as e:  # RuntimeError (server text frame), websockets.ConnectionClosed, ...
        raise PearlSimError(f"policy server error: {type(e).__name__}: {e}") from e
    return actions_from_reply(reply, action_dim)


def close_policy(policy) -> None:
    """Close the client's websocket cleanly (openpi_client has no public close)."""
    ws = getattr(policy, "_ws", None)
    if ws is not None:
        try:
            ws.close()
        except Exception:
            pass


# --------------------------------------------------------------------------------------
# json_numpy (OFT deploy.py format), by hand so tests do not depend on the package
# --------------------------------------------------------------------------------------


def json_numpy_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        return {"__numpy__": base64.b64encode(a.tobytes()).decode("ascii"), "dtype": a.dtype.str, "shape": list(a.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot JSON-encode {type(obj).__name__}")


def json_numpy_object_hook(d: dict) -> Any:
    if "__numpy__" in d:
        raw = base64.b64decode(d["__numpy__"])
        return np.frombuffer(raw, dtype=np.dtype(d["dtype"])).reshape(d["shape"]).copy()
    return d


def json_numpy_dumps(obj: Any) -> str:
    return json.dumps(obj, default=json_numpy_default)


def json_numpy_loads(s: str | bytes) -> Any:
    return json.loads(s, object_hook=json_numpy_object_hook)


# --------------------------------------------------------------------------------------
# Progress and videos
# --------------------------------------------------------------------------------------


class Progress:
    """tqdm if installed, else a line every `every` updates on stderr."""

    def __init__(self, total: int, desc: str, every: int = 1):
        self.total, self.desc, self.every, self.n = total, desc, max(1, every), 0
        self._t0 = time.time()
        self._bar = None
        try:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, dynamic_ncols=True)
        except ImportError:
            print(f"{desc}: 0/{total}", file=sys.stderr, flush=True)

    def update(self, n: int = 1, **postfix: Any) -> None:
        self.n += n
        if self._bar is not None:
            if postfix:
                self._bar.set_postfix(postfix, refresh=False)
            self._bar.update(n)
        elif self.n % self.every == 0 or self.n == self.total:
            extra = " ".join(f"{k}={v}" for k, v in postfix.items())
            print(f"{self.desc}: {self.n}/{self.total} ({time.time() - self._t0:.0f}s) {extra}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def save_video(frames: Sequence[np.ndarray], path_stem: Path, fps: int) -> Path | None:
    """Write an MP4 (imageio + ffmpeg) or, failing that, a GIF (imageio + Pillow).

    Returns the written path, or None (with a message) when imageio is unavailable.
    """
    if not frames:
        return None
    try:
        import imageio
    except ImportError:
        print("imageio is not installed: skipping rollout videos (pip install imageio)", file=sys.stderr)
        return None
    path_stem.parent.mkdir(parents=True, exist_ok=True)
    mp4 = path_stem.with_suffix(".mp4")
    try:
        with imageio.get_writer(str(mp4), fps=fps, macro_block_size=1) as w:
            for f in frames:
                w.append_data(f)
        return mp4
    except Exception:  # no ffmpeg backend (imageio-ffmpeg missing): fall back to GIF
        if mp4.exists():
            mp4.unlink()
    gif = path_stem.with_suffix(".gif")
    try:
        imageio.mimsave(str(gif), list(frames), duration=1000.0 / fps, loop=0)
        return gif
    except Exception as e:
        print(f"could not write a rollout video ({e}); skipping", file=sys.stderr)
        return None


def parse_list(s: str | None) -> list[str]:
    if s is None:
        return []
    return [x.strip() for x in s.split(",") if x.strip()]


def write_json(obj: Any, path: Path) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2)
    os.replace(tmp, path)


def chunks(it: Iterable[Any], n: int) -> Iterator[list[Any]]:
    buf: list[Any] = []
    for x in it:
        buf.append(x)
        if len(buf) == n:
            yield buf
            buf = []
    if buf:
        yield buf
