"""Rollout excerpts small enough to commit: a contact-sheet PNG and a tiled, downscaled GIF.

`pearl eval --video-dir` writes one full-resolution GIF per episode (several MB each). A reader of
docs/results.md wants to *see* a few episodes, not download them: `pearl-sim filmstrip` picks evenly
spaced frames of each video into one row of a PNG, and optionally tiles the videos side by side into
one small animated GIF (every `stride`-th frame, `size` px per tile, the shorter videos holding their
last frame). Pillow only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from .common import PearlSimError

LABEL_H = 14  # px of the label strip above each row


def read_frames(path: Path) -> list[np.ndarray]:
    """All frames of a GIF (or a single image) as RGB uint8 arrays."""
    from PIL import Image, ImageSequence

    try:
        with Image.open(path) as im:
            frames = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]
    except (OSError, ValueError) as e:
        raise PearlSimError(f"cannot read video {path}: {e}") from e
    if not frames:
        raise PearlSimError(f"video {path} has no frames")
    return frames


def pick_evenly(n: int, k: int) -> list[int]:
    """k frame indices spread evenly over [0, n), first and last included (fewer when n < k)."""
    if n <= 0 or k <= 0:
        return []
    if k == 1 or n == 1:
        return [n - 1]
    return sorted({round(i * (n - 1) / (k - 1)) for i in range(k)})


def _resize(frame: np.ndarray, size: int) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.fromarray(frame).resize((size, size), Image.BILINEAR))


def _label(width: int, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    im = Image.new("RGB", (width, LABEL_H), (255, 255, 255))
    ImageDraw.Draw(im).text((2, 1), text, fill=(0, 0, 0))
    return np.asarray(im)


def contact_sheet(videos: Sequence[Path], frames: int, size: int) -> np.ndarray:
    """One row per video: its label, then `frames` evenly spaced frames at size x size px."""
    if not videos:
        raise PearlSimError("filmstrip needs at least one video")
    if frames <= 0 or size <= 0:
        raise PearlSimError(f"--frames and --size must be positive (got {frames}, {size})")
    rows = []
    width = frames * size
    for v in videos:
        fr = read_frames(v)
        tiles = [_resize(fr[i], size) for i in pick_evenly(len(fr), frames)]
        row = np.full((size, width, 3), 255, np.uint8)
        for j, t in enumerate(tiles):
            row[:, j * size:(j + 1) * size] = t
        rows.append(_label(width, f"{v.stem} ({len(fr)} frames)"))
        rows.append(row)
    return np.concatenate(rows, axis=0)


def tiled_animation(videos: Sequence[Path], size: int, stride: int) -> list[np.ndarray]:
    """The videos side by side, every `stride`-th frame, each tile size x size px."""
    if not videos:
        raise PearlSimError("filmstrip needs at least one video")
    if stride <= 0 or size <= 0:
        raise PearlSimError(f"--gif-stride and --gif-size must be positive (got {stride}, {size})")
    clips = [[_resize(f, size) for f in read_frames(v)[::stride]] for v in videos]
    n = max(len(c) for c in clips)
    return [np.concatenate([c[min(i, len(c) - 1)] for c in clips], axis=1) for i in range(n)]


def filmstrip(videos: Sequence[Path], out: Path, frames: int = 8, size: int = 96, gif: Path | None = None,
              gif_size: int = 128, gif_stride: int = 4, fps: int = 10) -> dict:
    """Write the contact sheet to `out` (PNG) and, with `gif`, the tiled animation; returns a summary."""
    from PIL import Image

    sheet = contact_sheet(videos, frames, size)
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(sheet).save(out, optimize=True)
    rep = {"png": str(out), "png_bytes": out.stat().st_size, "videos": [str(v) for v in videos]}
    if gif is not None:
        anim = tiled_animation(videos, gif_size, gif_stride)
        ims = [Image.fromarray(a).quantize(colors=128, method=Image.Quantize.MEDIANCUT) for a in anim]
        gif.parent.mkdir(parents=True, exist_ok=True)
        ims[0].save(gif, save_all=True, append_images=ims[1:], duration=int(1000 / fps), loop=0, optimize=True)
        rep.update(gif=str(gif), gif_bytes=gif.stat().st_size, gif_frames=len(ims))
    return rep
