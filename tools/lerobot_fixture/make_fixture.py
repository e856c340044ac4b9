"""Write a tiny LeRobot v3.0 dataset with the real `lerobot` library (the Rust reader's fixture).

Setup (Python >= 3.12 for lerobot 0.6):
    python3.12 -m venv .venv-fixtures
    .venv-fixtures/bin/pip install 'lerobot[dataset]==0.6.1'
    .venv-fixtures/bin/python tools/lerobot_fixture/make_fixture.py [OUT_DIR]

Features: an image stored in the parquet (`observation.images.image`, PNG bytes), a video
feature (`observation.images.wrist_image`, MP4 encoded by lerobot), an 8-D state and a 7-D action.
Three episodes of 5, 7 and 6 frames, two tasks. Deterministic (numpy seed 0).
"""

import shutil
import sys
from pathlib import Path

import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset

H = W = 32
LENGTHS = [5, 7, 6]
TASKS = ["Pick up the red block", "open the drawer", "Pick up the red block"]


def frame_image(ep: int, t: int, cam: int) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W]
    r = (xx * 8 + t * 20 + ep * 40 + cam * 60) % 256
    g = (yy * 8 + t * 10) % 256
    b = ((xx + yy) * 4 + ep * 30) % 256
    img = np.stack([r, g, b], axis=-1).astype(np.uint8)
    # A bright square that moves with time (so frames differ visibly).
    x0 = (4 + 3 * t) % (W - 8)
    img[8:16, x0 : x0 + 8] = [250, 250, 40]
    return img


def main() -> None:
    out = Path(sys.argv[1] if len(sys.argv) > 1 else Path(__file__).parent / "data" / "tiny")
    if out.exists():
        shutil.rmtree(out)
    features = {
        "observation.images.image": {
            "dtype": "image",
            "shape": (H, W, 3),
            "names": ["height", "width", "channel"],
        },
        "observation.images.wrist_image": {
            "dtype": "video",
            "shape": (H, W, 3),
            "names": ["height", "width", "channel"],
        },
        "observation.state": {"dtype": "float32", "shape": (8,), "names": [f"s{i}" for i in range(8)]},
        "action": {"dtype": "float32", "shape": (7,), "names": [f"a{i}" for i in range(7)]},
    }
    ds = LeRobotDataset.create(
        repo_id="pearl/tiny_fixture",
        fps=10,
        features=features,
        root=out,
        robot_type="panda",
        use_videos=True,
    )
    rng = np.random.default_rng(0)
    for ep, (n, task) in enumerate(zip(LENGTHS, TASKS)):
        for t in range(n):
            state = (rng.normal(size=8) * 0.5 + np.arange(8) * 0.1).astype(np.float32)
            action = rng.uniform(-1, 1, size=7).astype(np.float32)
            action[6] = float(rng.integers(0, 2))
            ds.add_frame(
                {
                    "observation.images.image": frame_image(ep, t, 0),
                    "observation.images.wrist_image": frame_image(ep, t, 1),
                    "observation.state": state,
                    "action": action,
                    "task": task,
                }
            )
        ds.save_episode()
    ds.finalize()
    print("wrote", out)


if __name__ == "__main__":
    main()
