"""scripts/future_information.py: the policy-residual probe finds the latent that explains the
policy's error, and only that one."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "future_information.py"


def write_case(root: Path, episodes=12, frames=30, cur_dim=6, fut_dim=12, chunk_dim=16, seed=0, held_only=False):
    """A dataset and a latent dump whose policy residual is a linear map of the imagined latent."""
    rng = np.random.default_rng(seed)
    n = episodes * frames
    ep = np.repeat(np.arange(episodes), frames)
    fr = np.tile(np.arange(frames), episodes)
    (root / "ds" / "data" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.table({
        "observation.state": [list(v) for v in rng.normal(size=(n, 4))],
        "action": [list(v) for v in rng.uniform(-1, 1, size=(n, 2))],
        "episode_index": ep,
        "frame_index": fr,
        "task_index": ep % 2,
    }), root / "ds" / "data" / "chunk-000" / "file-000.parquet")
    lat = root / "latents"
    lat.mkdir()
    imagined = rng.normal(size=(n, fut_dim)).astype(np.float32)
    recorded = rng.normal(size=(n, chunk_dim)).astype(np.float32)
    residual = imagined @ rng.normal(size=(fut_dim, chunk_dim)).astype(np.float32)
    arrays = {
        "current_latents": rng.normal(size=(n, cur_dim)),
        "future_latents": rng.normal(size=(n, fut_dim)),
        "imagined_latents": imagined,
        "action_chunks": recorded,
        "policy_chunks": recorded - residual,
        "episode_index": ep,
        "frame_index": fr,
        "index": np.arange(n),
        "held_out": (ep >= episodes // 2).astype(np.float32),
    }
    keep = arrays["held_out"] == 1 if held_only else slice(None)  # `pearl wm-eval --dump-held-out`
    for name, a in arrays.items():
        np.save(lat / f"{name}.npy", np.asarray(a, dtype=np.float32)[keep])
    return root / "ds", lat


def rows(out: str, column: int = 1) -> dict:
    """`| name | mse | change | [train-fit mse | change] |` rows of the residual table."""
    table = out.split("The policy's held-out residual")[1]
    got = {}
    for line in table.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > column and cells[column].replace(".", "", 1).isdigit():
            got[cells[0]] = float(cells[column])
    return got


@pytest.mark.parametrize("held_only", [False, True])
def test_the_residual_probe_credits_the_latent_that_explains_the_policy_error(tmp_path, held_only):
    ds, lat = write_case(tmp_path, held_only=held_only)
    out = subprocess.run([sys.executable, str(SCRIPT), str(ds), "--latents", str(lat), "--residual-only"],
                         check=True, capture_output=True, text=True).stdout
    # Held-out cross-validation; with the training episodes dumped, the fit on their residuals too.
    for column in (1,) if held_only else (1, 3):
        r = rows(out, column)
        base = r["nothing: the policy as it is"]
        assert base > 1.0
        assert r["history + task + imagined future latent"] < 0.05 * base
        assert r["history + task + current + imagined"] < 0.05 * base
        # Latents unrelated to the residual correct nothing (up to the fit's own noise).
        for name in ("history + task + current frame latent", "history + task + recorded future latent",
                     "a constant (the mean residual)"):
            assert r[name] > 0.9 * base, (column, name, r[name], base)
    assert ("fitted on the training episodes" in out) != held_only


def test_a_dump_without_held_out_rows_is_refused(tmp_path):
    ds, lat = write_case(tmp_path)
    np.save(lat / "held_out.npy", np.zeros(12 * 30, dtype=np.float32))
    p = subprocess.run([sys.executable, str(SCRIPT), str(ds), "--latents", str(lat), "--residual-only"],
                       capture_output=True, text=True)
    assert p.returncode != 0 and "no held-out rows" in p.stderr
