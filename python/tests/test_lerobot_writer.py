import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import requires_metaworld
from pearl_sim.common import PearlSimError, decode_png
from pearl_sim.lerobot_writer import LeRobotWriter, read_lerobot_dataset
from pearl_sim.record_metaworld import metaworld_features


def _episode(rng, T, size=16):
    return {
        "observation.images.image": rng.integers(0, 256, (T, size, size, 3), dtype=np.uint8),
        "observation.images.wrist_image": rng.integers(0, 256, (T, size, size, 3), dtype=np.uint8),
        "observation.state": rng.normal(size=(T, 4)).astype(np.float32),
        "action": rng.uniform(-1, 1, size=(T, 4)).astype(np.float32),
    }


def _write(tmp_path, lengths, tasks, **kw):
    rng = np.random.default_rng(0)
    eps = [_episode(rng, T) for T in lengths]
    w = LeRobotWriter(tmp_path / "ds", fps=80, features=metaworld_features(16), robot_type="sawyer", **kw)
    for e, t in zip(eps, tasks):
        w.add_episode(e, t)
    w.finalize()
    return eps


def test_layout_and_contents(tmp_path):
    eps = _write(tmp_path, [5, 7, 3], ["task a", "task b", "task a"])
    root = tmp_path / "ds"
    for rel in ["meta/info.json", "meta/stats.json", "meta/tasks.parquet",
                "meta/episodes/chunk-000/file-000.parquet", "data/chunk-000/file-000.parquet"]:
        assert (root / rel).is_file(), rel
    ds = read_lerobot_dataset(root)
    info = ds["info"]
    assert info["codebase_version"] == "v3.0" and info["fps"] == 80
    assert info["total_episodes"] == 3 and info["total_frames"] == 15 and info["total_tasks"] == 2
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None and info["splits"] == {"train": "0:3"}
    assert list(info["features"]) == ["observation.images.image", "observation.images.wrist_image",
                                      "observation.state", "action", "timestamp", "frame_index",
                                      "episode_index", "index", "task_index"]
    assert info["features"]["observation.images.image"] == {"dtype": "image", "shape": [16, 16, 3],
                                                            "names": ["height", "width", "channels"]}
    assert info["features"]["timestamp"] == {"dtype": "float32", "shape": [1], "names": None}

    data = ds["data"]
    sch = data.schema
    assert sch.field("observation.images.image").type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    assert sch.field("observation.state").type == pa.list_(pa.float32(), 4)
    assert sch.field("timestamp").type == pa.float32()
    for k in ["frame_index", "episode_index", "index", "task_index"]:
        assert sch.field(k).type == pa.int64()
    hf = json.loads(sch.metadata[b"huggingface"])["info"]["features"]
    assert hf["observation.images.image"] == {"_type": "Image"}
    assert hf["action"]["length"] == 4

    assert data.column("index").to_pylist() == list(range(15))
    assert data.column("episode_index").to_pylist() == [0] * 5 + [1] * 7 + [2] * 3
    assert data.column("frame_index").to_pylist() == list(range(5)) + list(range(7)) + list(range(3))
    assert data.column("task_index").to_pylist() == [0] * 5 + [1] * 7 + [0] * 3
    np.testing.assert_allclose(data.column("timestamp").to_numpy()[:5], np.arange(5) / 80, rtol=1e-6)
    img0 = data.column("observation.images.image")[6].as_py()
    assert img0["path"] is None and img0["bytes"][:8] == b"\x89PNG\r\n\x1a\n"
    assert np.array_equal(decode_png(img0["bytes"]), eps[1]["observation.images.image"][1])
    state = np.stack(data.column("observation.state").to_numpy(zero_copy_only=False))
    assert np.array_equal(state, np.concatenate([e["observation.state"] for e in eps]))
    assert pq.ParquetFile(ds["data_files"][0]).metadata.num_row_groups == 3  # one per episode

    epi = ds["episodes"].to_pylist()
    assert [e["episode_index"] for e in epi] == [0, 1, 2]
    assert [e["tasks"] for e in epi] == [["task a"], ["task b"], ["task a"]]
    assert [(e["dataset_from_index"], e["dataset_to_index"], e["length"]) for e in epi] == [(0, 5, 5), (5, 12, 7), (12, 15, 3)]
    assert all(e["data/chunk_index"] == 0 and e["data/file_index"] == 0 for e in epi)
    assert all(e["meta/episodes/chunk_index"] == 0 and e["meta/episodes/file_index"] == 0 for e in epi)
    np.testing.assert_allclose(epi[1]["stats/action/mean"], eps[1]["action"].mean(0), rtol=1e-5)

    tasks = ds["tasks"].to_pylist()
    assert tasks == [{"task_index": 0, "task": "task a"}, {"task_index": 1, "task": "task b"}]


def test_tasks_parquet_reads_as_pandas_index(tmp_path):
    pd = pytest.importorskip("pandas")
    _write(tmp_path, [2, 2], ["t0", "t1"])
    df = pd.read_parquet(tmp_path / "ds/meta/tasks.parquet")
    assert df.index.name == "task" and list(df.index) == ["t0", "t1"]
    assert df.loc["t1"].task_index == 1


def test_stats_exact(tmp_path):
    eps = _write(tmp_path, [6, 9], ["a", "b"])
    stats = json.loads((tmp_path / "ds/meta/stats.json").read_text())
    act = np.concatenate([e["action"] for e in eps]).astype(np.float64)
    np.testing.assert_allclose(stats["action"]["mean"], act.mean(0), rtol=1e-6)
    np.testing.assert_allclose(stats["action"]["std"], act.std(0), rtol=1e-6)
    np.testing.assert_allclose(stats["action"]["q01"], np.quantile(act, 0.01, axis=0), rtol=1e-6)
    np.testing.assert_allclose(stats["action"]["q99"], np.quantile(act, 0.99, axis=0), rtol=1e-6)
    assert stats["action"]["count"] == [15]
    img = np.concatenate([e["observation.images.image"] for e in eps]).astype(np.float64) / 255.0
    s = stats["observation.images.image"]
    assert np.asarray(s["mean"]).shape == (3, 1, 1) and s["count"] == [15]
    np.testing.assert_allclose(np.asarray(s["mean"]).ravel(), img.mean((0, 1, 2)), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(s["std"]).ravel(), img.std((0, 1, 2)), rtol=1e-9)
    for q in (0.01, 0.1, 0.5, 0.9, 0.99):
        k = f"q{int(round(q * 100)):02d}"
        np.testing.assert_allclose(np.asarray(s[k]).ravel(),
                                   [np.quantile(img[..., c], q) for c in range(3)], atol=1e-12)
    assert stats["index"]["max"] == [14] and stats["frame_index"]["min"] == [0]


def test_file_rollover(tmp_path):
    # a 1 MB limit makes every ~400 kB episode beyond the second open a new file
    rng = np.random.default_rng(0)
    feats = metaworld_features(64)
    w = LeRobotWriter(tmp_path / "ds", fps=80, features=feats, data_files_size_in_mb=1, chunks_size=2)
    for _ in range(5):
        e = {k: (rng.integers(0, 256, (40, 64, 64, 3), dtype=np.uint8) if "images" in k
                 else rng.normal(size=(40, 4)).astype(np.float32)) for k in feats}
        w.add_episode(e, "t")
    w.finalize()
    ds = read_lerobot_dataset(tmp_path / "ds")
    locs = [(e["data/chunk_index"], e["data/file_index"]) for e in ds["episodes"].to_pylist()]
    assert len(set(locs)) > 1 and locs == sorted(locs)
    assert any(c == 1 for c, _ in locs)  # chunks_size=2 forces a second chunk
    for e in ds["episodes"].to_pylist():
        p = tmp_path / "ds" / ds["info"]["data_path"].format(chunk_index=e["data/chunk_index"], file_index=e["data/file_index"])
        t = pq.read_table(p)
        idx = t.column("index").to_pylist()
        assert e["dataset_from_index"] in idx and e["dataset_to_index"] - 1 in idx
    assert ds["data"].num_rows == 200


def test_bad_input_is_refused(tmp_path):
    feats = metaworld_features(16)
    w = LeRobotWriter(tmp_path / "ds", fps=80, features=feats)
    rng = np.random.default_rng(0)
    e = _episode(rng, 4)
    with pytest.raises(PearlSimError, match="missing"):
        w.add_episode({k: v for k, v in e.items() if k != "action"}, "t")
    bad = dict(e, action=np.zeros((4, 3), np.float32))
    with pytest.raises(PearlSimError, match="action"):
        w.add_episode(bad, "t")
    with pytest.raises(PearlSimError, match="non-finite"):
        w.add_episode(dict(e, action=np.full((4, 4), np.nan, np.float32)), "t")
    with pytest.raises(PearlSimError, match="no episodes"):
        w.finalize()
    with pytest.raises(PearlSimError, match="not empty"):
        LeRobotWriter(tmp_path / "ds", fps=80, features=feats)


@requires_metaworld
def test_record_one_episode_and_reread(tmp_path):
    from pearl_sim.record_metaworld import record

    rep = record(["reach-v3"], 1, 0, 32, tmp_path / "a")
    assert rep["total_episodes"] == 1 and rep["fps"] == 80
    ds = read_lerobot_dataset(tmp_path / "a")
    n = ds["info"]["total_frames"]
    assert 10 < n < 500 and ds["data"].num_rows == n
    assert ds["tasks"].to_pylist() == [{"task_index": 0, "task": "reach the red target"}]
    img = decode_png(ds["data"].column("observation.images.image")[0].as_py()["bytes"])
    assert img.shape == (32, 32, 3) and img.std() > 5  # a real render, not a blank frame
    state = np.stack(ds["data"].column("observation.state").to_numpy(zero_copy_only=False))
    act = np.stack(ds["data"].column("action").to_numpy(zero_copy_only=False))
    assert state.shape == (n, 4) and act.shape == (n, 4) and np.abs(act).max() <= 1.0
    assert np.all((state[:, 3] >= 0) & (state[:, 3] <= 1))  # gripper opening is normalised
    # the hand moves where the actions point: displacement correlates with the commanded delta
    disp = np.diff(state[:, :3], axis=0)
    assert np.corrcoef(disp[:, 0], act[:-1, 0])[0, 1] > 0.5
    # same seed -> same dataset (bit-identical parquet contents)
    record(["reach-v3"], 1, 0, 32, tmp_path / "b")
    ta, tb = read_lerobot_dataset(tmp_path / "a")["data"], read_lerobot_dataset(tmp_path / "b")["data"]
    assert ta.equals(tb)
    # a different seed gives a different goal, hence a different trajectory
    record(["reach-v3"], 1, 5, 32, tmp_path / "c")
    tc = read_lerobot_dataset(tmp_path / "c")["data"]
    assert not np.array_equal(np.stack(tc.column("action").to_numpy(zero_copy_only=False))[:5], act[:5])


@requires_metaworld
def test_start_noise_moves_the_hand_start_within_bounds_and_is_seeded(tmp_path):
    from pearl_sim.common import PearlSimError
    from pearl_sim.record_metaworld import record

    def starts(ds_dir):
        ds = read_lerobot_dataset(ds_dir)
        state = np.stack(ds["data"].column("observation.state").to_numpy(zero_copy_only=False))
        first = ds["data"].column("frame_index").to_numpy() == 0
        return state[first, :3]

    record(["reach-v3"], 2, 0, 32, tmp_path / "plain")
    rep = record(["reach-v3"], 2, 0, 32, tmp_path / "a", start_noise=0.05)
    assert rep["start_noise"] == 0.05
    plain, a = starts(tmp_path / "plain"), starts(tmp_path / "a")
    np.testing.assert_allclose(plain[0], plain[1], atol=1e-6)  # Meta-World's own fixed start
    off = a - plain
    assert np.all(np.abs(off) <= 0.05 + 0.01)  # within the noise (the mocap settles to ~mm)
    assert np.linalg.norm(off[0]) > 0.005 and np.linalg.norm(off[0] - off[1]) > 0.005
    record(["reach-v3"], 2, 0, 32, tmp_path / "b", start_noise=0.05)
    np.testing.assert_array_equal(starts(tmp_path / "b"), a)  # same seed, same starts
    with pytest.raises(PearlSimError, match="start-noise"):
        record(["reach-v3"], 1, 0, 32, tmp_path / "bad", start_noise=0.5)


@requires_metaworld
def test_expert_labels_keep_the_noisy_path_and_label_it_with_the_expert(tmp_path):
    from pearl_sim.common import PearlSimError
    from pearl_sim.record_metaworld import record

    def arrays(ds_dir):
        t = read_lerobot_dataset(ds_dir)["data"]
        col = lambda k: np.stack(t.column(k).to_numpy(zero_copy_only=False))
        return col("observation.state"), col("action")

    record(["reach-v3"], 1, 0, 32, tmp_path / "noisy", action_noise=0.3)
    rep = record(["reach-v3"], 1, 0, 32, tmp_path / "dart", action_noise=0.3, expert_labels=True)
    assert rep["expert_labels"] is True and rep["action_noise"] == 0.3
    s_noisy, a_noisy = arrays(tmp_path / "noisy")
    s_dart, a_dart = arrays(tmp_path / "dart")
    np.testing.assert_array_equal(s_dart, s_noisy)  # same noise stream: the same executed path
    assert np.abs(a_dart - a_noisy)[:, :3].mean() > 0.1  # the labels are not the executed actions
    # the expert's labels are smooth along the path; the executed actions carry the noise
    assert np.abs(np.diff(a_dart[:, :3], axis=0)).mean() < 0.5 * np.abs(np.diff(a_noisy[:, :3], axis=0)).mean()
    with pytest.raises(PearlSimError, match="expert-labels"):
        record(["reach-v3"], 1, 0, 32, tmp_path / "bad", expert_labels=True)
