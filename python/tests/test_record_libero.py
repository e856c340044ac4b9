"""`pearl-sim record-libero`: pure helpers without the simulator, one short real episode with it."""

import json

import numpy as np
import pytest

from conftest import requires_libero
from pearl_sim.common import PearlSimError, decode_png, oft_gripper_to_env, resize_image, rotate180
from pearl_sim.eval_libero import libero_state
from pearl_sim.record_libero import (
    ACTION_NAMES,
    HAND_MARGIN,
    MAX_GRIP_WIDTH,
    STATE_NAMES,
    Obstacle,
    PickPlaceExpert,
    hand_clearance,
    hand_yaw_of,
    plan_grasp,
    env_gripper_to_dataset,
    libero_features,
    libero_frame,
    parse_task_ids,
    pick_place_targets,
    record,
)

GOAL = [["in", "alphabet_soup_1", "basket_1_contain_region"]]


def test_parse_task_ids():
    assert parse_task_ids("0-9", 10) == list(range(10))
    assert parse_task_ids("0,3,5", 10) == [0, 3, 5]
    assert parse_task_ids("0-2, 7", 10) == [0, 1, 2, 7]
    assert parse_task_ids("4", 10) == [4]
    assert parse_task_ids(None, 3) == [0, 1, 2]
    assert parse_task_ids("all", 3) == [0, 1, 2]
    for bad, msg in [("10", "out of range"), ("0-10", "out of range"), ("-1", "out of range"),
                     ("3-1", "end before start"), ("a", "bad task id"), ("1-", "bad task id"),
                     ("1,1", "more than once"), (",", "no task ids")]:
        with pytest.raises(PearlSimError, match=msg):
            parse_task_ids(bad, 10)


def test_pick_place_targets():
    assert pick_place_targets(GOAL) == ("alphabet_soup_1", "basket_1", "in")
    assert pick_place_targets([["On", "akita_black_bowl_1", "plate_1"]]) == ("akita_black_bowl_1", "plate_1", "on")
    for bad in ([["on", "a_1", "wooden_cabinet_1_top_side"]], [["on", "a_1", "table_plate_left_region"]],
                [["in", "a_1", "b_1_contain_region"], ["in", "c_1", "b_1_contain_region"]],
                [["open", "wooden_cabinet_1_top_region"]], [["in", "a_1", "b_1_top_region"]], []):
        with pytest.raises(PearlSimError, match="no scripted expert"):
            pick_place_targets(bad)


def test_gripper_convention_round_trips_through_eval_libero():
    # env: -1 open, +1 close -> dataset (policy output): 1 open, 0 close (OFT's LIBERO RLDS)
    np.testing.assert_array_equal(env_gripper_to_dataset(np.array([-1.0, 1.0])), [1.0, 0.0])
    # eval-libero turns what the policy outputs back into the env's command
    chunk = np.zeros((2, 7))
    chunk[:, 6] = env_gripper_to_dataset(np.array([-1.0, 1.0]))
    np.testing.assert_array_equal(oft_gripper_to_env(chunk)[:, 6], [-1.0, 1.0])


def test_features_schema():
    f = libero_features(48)
    assert list(f) == ["observation.images.image", "observation.images.wrist_image", "observation.state", "action"]
    assert f["observation.images.image"]["shape"] == [48, 48, 3] and f["observation.images.wrist_image"]["dtype"] == "image"
    assert f["observation.state"] == {"dtype": "float32", "shape": [8], "names": STATE_NAMES}
    assert f["action"] == {"dtype": "float32", "shape": [7], "names": ACTION_NAMES}


def _synthetic_obs(rng):
    return {
        "agentview_image": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
        "robot0_eye_in_hand_image": rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
        "robot0_eef_pos": np.array([0.1, -0.2, 0.3]),
        "robot0_eef_quat": np.array([1.0, 0.0, 0.0, 0.0]),
        "robot0_gripper_qpos": np.array([0.04, -0.04]),
    }


def test_stored_frame_is_the_rotated_resized_render():
    obs = _synthetic_obs(np.random.default_rng(0))
    obs["agentview_image"][:128] = 0  # top half dark: the rotation moves it to the bottom
    img, wrist, state = libero_frame(obs, 32)
    assert img.shape == wrist.shape == (32, 32, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(img, resize_image(rotate180(obs["agentview_image"]), 32))
    np.testing.assert_array_equal(wrist, resize_image(rotate180(obs["robot0_eye_in_hand_image"]), 32))
    assert img[:16].mean() > 60 and img[16:].mean() < 10
    assert state.shape == (8,) and state.dtype == np.float32
    np.testing.assert_array_equal(state, libero_state(obs))
    np.testing.assert_allclose(state[3:6], [np.pi, 0, 0], atol=1e-6)


def test_expert_phases_on_a_point_mass():
    """The phase machine on a kinematic stand-in (eef moves 0.05 m per unit action, as OSC_POSE's
    output_max; a closed gripper near the object carries it)."""
    eef, objp, basket = np.array([-0.15, 0.0, 0.26]), np.array([-0.12, -0.24, 0.015]), np.array([0.0, 0.26, 0.035])
    ex = PickPlaceExpert("alphabet_soup_1", "basket_1")
    grips, carried = [], False
    for _ in range(400):
        obs = {"robot0_eef_pos": eef.copy(), "alphabet_soup_1_pos": objp.copy(), "basket_1_pos": basket}
        a = ex.act(obs)
        assert a.shape == (7,) and np.all(np.abs(a) <= 1) and np.all(a[3:6] == 0)
        grips.append(a[6])
        eef = eef + 0.05 * a[:3]
        carried = a[6] > 0 and (carried or np.linalg.norm(eef - objp - [0, 0, 0.03]) < 0.02)
        if carried:
            objp = eef - [0, 0, 0.03]
    g = np.array(grips)
    assert g[0] == -1 and g[-1] == -1 and (g == 1).sum() > 12  # open, close while carrying, open
    assert ex.phase == 6
    assert np.linalg.norm(objp[:2] - basket[:2]) < 0.02 and abs(eef[2] - (basket[2] + 0.15)) < 0.02


def _box(half_x: float, half_y: float) -> np.ndarray:
    return np.array([[sx * half_x, sy * half_y] for sx in (-1, 1) for sy in (-1, 1)])


def test_hand_yaw_of_reads_the_eef_y_axis():
    """LIBERO's start pose (eef quat ~ (1, 0, 0, 0)) has the wide axis along -y; a quarter turn
    about z moves it to +x."""
    assert abs(abs(hand_yaw_of(np.array([1.0, 0.0, 0.0, 0.0]))) - np.pi / 2) < 1e-9
    q = np.array([np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0])  # (1, 0, 0, 0) turned 90 deg about z
    assert abs(hand_yaw_of(q)) < 1e-9 or abs(abs(hand_yaw_of(q)) - np.pi) < 1e-9


def test_grasp_plan_keeps_a_clear_grasp_and_moves_off_a_neighbour():
    """Cream cheese on LIBERO-Object (an 8.2 x 4.2 cm box, gripped across its width) with the
    tomato-sauce can 10 cm away along the opening axis: the hand centred on the box would sit on
    the can, so the grasp point moves along the box; far neighbours change nothing."""
    box, can = _box(0.041, 0.021), Obstacle(xy=np.array([0.047, -0.096]), radius=0.031, top=0.076)
    yaw = -np.pi / 2  # wide axis along y
    assert plan_grasp(box, [], yaw)[0] is None and not plan_grasp(box, [], yaw)[1].any()
    far = Obstacle(xy=np.array([0.0, 0.3]), radius=0.03, top=0.1)
    assert plan_grasp(box, [far], yaw)[0] is None and not plan_grasp(box, [far], yaw)[1].any()
    assert hand_clearance(np.zeros(2), [can], yaw) < 0
    turn, offset = plan_grasp(box, [can], yaw)
    assert turn is None  # moving along the box is the smaller change
    assert offset[0] < 0 and abs(offset[1]) < 1e-9 and abs(offset[0]) <= 0.041 - 0.012
    assert hand_clearance(offset, [can], yaw) >= HAND_MARGIN


def test_grasp_plan_turns_the_hand_when_moving_is_not_enough():
    """A can between two neighbours on the opening axis: no grasp point along a 3 cm can clears
    them, a turn does, and the planned yaw grips the box across at most MAX_GRIP_WIDTH."""
    can = _box(0.015, 0.015)
    sides = [Obstacle(xy=np.array([0.0, y]), radius=0.03, top=0.1) for y in (-0.1, 0.1)]
    yaw = -np.pi / 2
    assert hand_clearance(np.zeros(2), sides, yaw) < 0
    turn, offset = plan_grasp(can, sides, yaw)
    assert turn is not None and hand_clearance(offset, sides, turn) >= HAND_MARGIN
    # A 9 cm box along x: a quarter turn would close the fingers on 9 cm, so whatever yaw the
    # plan keeps or picks, the box is at most MAX_GRIP_WIDTH wide along the opening axis.
    long_box = _box(0.045, 0.015)
    turn, _ = plan_grasp(long_box, sides, yaw)
    kept = yaw if turn is None else turn
    assert 2 * 0.045 * abs(np.cos(kept)) + 2 * 0.015 * abs(np.sin(kept)) <= MAX_GRIP_WIDTH + 1e-9


@pytest.mark.parametrize("kw, msg", [
    ({"suite_name": "libero_nope"}, "unknown suite"),
    ({"episodes": 0}, "--episodes must be >= 1"),
    ({"image_size": 0}, "--image-size"),
    ({"max_steps": 0}, "--max-steps"),
])
def test_bad_input_is_a_pearlsim_error(tmp_path, kw, msg):
    args = {"suite_name": "libero_object", "tasks": "0", "episodes": 1, "seed": 0, "image_size": 32,
            "out": tmp_path / "ds", **kw}
    with pytest.raises(PearlSimError, match=msg):
        record(**args)
    assert not (tmp_path / "ds").exists()


def test_cli_reports_user_errors_without_traceback(tmp_path, capsys):
    from pearl_sim.cli import main

    assert main(["record-libero", "--suite", "libero_nope", "--out", str(tmp_path / "a")]) == 2
    assert main(["record-libero", "--episodes", "0", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "pearl-sim: error: unknown suite 'libero_nope'" in err and "--episodes must be >= 1" in err
    assert "Traceback" not in err


@requires_libero
def test_tasks_without_a_pick_and_place_goal_are_refused_up_front(tmp_path):
    # libero_90 task 0: "close the top drawer of the cabinet"; 46: alphabet soup into the basket
    with pytest.raises(PearlSimError, match=r"task 0 \('close the top drawer of the cabinet'\): no scripted expert"):
        record("libero_90", "46,0", 1, 0, 32, tmp_path / "ds")
    assert not (tmp_path / "ds").exists()


@requires_libero
def test_task_index_out_of_range(tmp_path):
    with pytest.raises(PearlSimError, match="out of range"):
        record("libero_object", "3,10", 1, 0, 32, tmp_path / "ds")


@requires_libero
def test_record_one_capped_episode(tmp_path, monkeypatch):
    """One capped (so failed, kept with `keep_failures`) episode of libero_object task 0: schema,
    shapes, gripper convention, the stored frames against the raw renders of the same steps, and
    that the same env seed replays the same episode."""
    import pearl_sim.record_libero as rl
    from pearl_sim.lerobot_writer import read_lerobot_dataset

    raw: list[dict] = []
    original = rl.run_expert_episode

    def run_twice(*args, **kwargs):
        data, ok = original(*args, **kwargs, on_obs=lambda o: raw.append({k: np.array(v) for k, v in o.items()}))
        again, ok2 = original(*args, **kwargs)  # same env seed -> same episode
        assert ok == ok2
        for k in data:
            np.testing.assert_array_equal(data[k], again[k], err_msg=k)
        return data, ok

    monkeypatch.setattr(rl, "run_expert_episode", run_twice)
    T, size = 12, 32
    rep = record("libero_object", "0", 1, 0, size, tmp_path / "ds", max_steps=T, keep_failures=True)

    t = rep["tasks"]["0"]
    assert t["attempts"] == 1 and t["successes"] == 0 and t["kept"] == 1 and t["failed_env_seeds"] == [0]
    assert t["object"] == "alphabet_soup_1" and t["container"] == "basket_1"
    assert json.loads((tmp_path / "ds" / "record_report.json").read_text())["tasks"]["0"]["attempts"] == 1

    ds = read_lerobot_dataset(tmp_path / "ds")
    info = ds["info"]
    assert info["fps"] == 20 and info["robot_type"] == "panda" and info["total_episodes"] == 1
    assert info["total_frames"] == T == len(raw)
    feats = info["features"]
    assert feats["observation.images.image"]["shape"] == [size, size, 3]
    assert feats["observation.images.wrist_image"]["shape"] == [size, size, 3]
    assert feats["observation.state"]["shape"] == [8] and feats["action"]["shape"] == [7]
    assert ds["tasks"].column("task").to_pylist() == ["pick up the alphabet soup and place it in the basket"]

    data = ds["data"]
    state = np.stack(data.column("observation.state").to_numpy(zero_copy_only=False))
    action = np.stack(data.column("action").to_numpy(zero_copy_only=False))
    assert state.shape == (T, 8) and action.shape == (T, 7)
    assert np.all(np.abs(action[:, :3]) <= 1) and np.all(action[:, 3:6] == 0)
    assert set(np.unique(action[:, 6])) <= {0.0, 1.0} and action[0, 6] == 1.0  # approach with the gripper open
    assert np.all(state[:, 6] > 0.03)  # and it is open: policy 1 = open
    for i in (0, T - 1):
        np.testing.assert_array_equal(state[i], libero_state(raw[i]))
        img = decode_png(data.column("observation.images.image")[i].as_py()["bytes"])
        wrist = decode_png(data.column("observation.images.wrist_image")[i].as_py()["bytes"])
        assert img.shape == wrist.shape == (size, size, 3)
        assert raw[i]["agentview_image"].shape == (256, 256, 3)
        np.testing.assert_array_equal(img, resize_image(rotate180(raw[i]["agentview_image"]), size))
        np.testing.assert_array_equal(wrist, resize_image(rotate180(raw[i]["robot0_eye_in_hand_image"]), size))
        assert not np.array_equal(img, resize_image(raw[i]["agentview_image"], size))
    assert not np.array_equal(state[0], state[-1])  # the expert moved the arm


class _FakeTask:
    def __init__(self, tid):
        self.name, self.language = f"task_{tid}", f"put object {tid} in the basket"


class _FakeSuite:
    n_tasks = 3

    def get_task(self, tid):
        return _FakeTask(tid)


class _FakeEnv:
    class env:  # noqa: N801 (mirrors OffScreenRenderEnv.env)
        control_freq = 20

    def close(self):
        pass


def _fake_recorder(monkeypatch, calls, fail_at=None):
    """record() without LIBERO: three pick-and-place tasks whose episodes depend only on
    (task, env seed); `fail_at` = a task id whose first episode raises KeyboardInterrupt."""
    import pearl_sim.record_libero as rl

    monkeypatch.setattr(rl, "libero_suite", lambda name: _FakeSuite())
    monkeypatch.setattr(rl, "task_goal", lambda suite, tid: (f"obj_{tid}", "basket_1", "in"))
    monkeypatch.setattr(rl, "make_env", lambda suite, tid: _FakeEnv())

    def episode(env, expert, env_seed, image_size, *args, **kwargs):
        tid = int(expert.obj.split("_")[1])
        calls.append((tid, env_seed))
        if tid == fail_at:
            raise KeyboardInterrupt
        g = np.random.default_rng([tid, env_seed])
        T = 3 + tid
        img = g.integers(0, 256, (T, image_size, image_size, 3), dtype=np.uint8)
        data = {"observation.images.image": img, "observation.images.wrist_image": img[:, ::-1].copy(),
                "observation.state": g.normal(size=(T, 8)).astype(np.float32),
                "action": g.uniform(-1, 1, (T, 7)).astype(np.float32)}
        return data, env_seed % 3 != 1  # attempt 1 of every task fails

    monkeypatch.setattr(rl, "run_expert_episode", episode)


def test_an_interrupted_recording_resumes_to_the_same_dataset(tmp_path, monkeypatch):
    from pearl_sim.lerobot_writer import read_episodes
    from pearl_sim.record_libero import parts_dir

    calls: list = []
    _fake_recorder(monkeypatch, calls)
    full = record("libero_object", "0-2", 2, 0, 8, tmp_path / "full")
    assert not parts_dir(tmp_path / "full").exists()  # merged, then removed
    assert [(t["kept"], t["attempts"]) for t in full["tasks"].values()] == [(2, 3)] * 3

    calls.clear()
    _fake_recorder(monkeypatch, calls, fail_at=2)
    with pytest.raises(KeyboardInterrupt):
        record("libero_object", "0-2", 2, 0, 8, tmp_path / "ds")
    assert (parts_dir(tmp_path / "ds") / "task_001" / "task_report.json").is_file()
    assert not (tmp_path / "ds" / "meta").exists()
    with pytest.raises(PearlSimError, match="--resume continues it"):
        record("libero_object", "0-2", 2, 0, 8, tmp_path / "ds")
    with pytest.raises(PearlSimError, match="other settings"):
        record("libero_object", "0-2", 2, 0, 16, tmp_path / "ds", resume=True)

    # a merge that was cut short leaves an incomplete `out` beside the parts: resume redoes it
    (tmp_path / "ds" / "meta").mkdir(parents=True)
    (tmp_path / "ds" / "meta" / "info.json").write_text("{}")
    calls.clear()
    _fake_recorder(monkeypatch, calls)
    resumed = record("libero_object", "0-2", 2, 0, 8, tmp_path / "ds", resume=True)
    assert {t for t, _ in calls} == {2}  # only the unfinished task ran again
    assert resumed["tasks"] == {k: {**v, "seconds": resumed["tasks"][k]["seconds"],
                                    "steps_per_s": resumed["tasks"][k]["steps_per_s"]}
                                for k, v in full["tasks"].items()}
    a, b = list(read_episodes(tmp_path / "full")), list(read_episodes(tmp_path / "ds"))
    assert len(a) == len(b) == 6 and [t for _, t in a] == [t for _, t in b]
    for (fa, _), (fb, _) in zip(a, b):
        for k in fa:
            np.testing.assert_array_equal(fa[k], fb[k], err_msg=k)
