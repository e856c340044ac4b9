"""Evaluation drivers against an in-process fake openpi server (no Rust server needed)."""

import json
import os

import numpy as np
import pytest

from conftest import requires_libero, requires_metaworld
from fake_policy_server import FakePolicyServer
from pearl_sim.common import PearlSimError


@requires_metaworld
def test_eval_metaworld_protocol(tmp_path):
    from pearl_sim.eval_metaworld import evaluate
    from pearl_sim.metaworld_env import MetaWorldSim

    with FakePolicyServer(action_dim=4, horizon=8) as srv:
        res = evaluate("127.0.0.1", srv.port, ["reach-v3"], 2, 1000, 32, 4, tmp_path / "r.json", max_steps=12)
    reqs = srv.requests
    assert len(reqs) == 2 * 3  # 12 steps / 4 executed actions per chunk, 2 episodes
    assert [bool(r.get("reset", False)) for r in reqs] == [True, False, False, True, False, False]
    for r in reqs:
        assert r["observation/image"].shape == (32, 32, 3) and r["observation/image"].dtype == np.uint8
        assert r["observation/wrist_image"].shape == (32, 32, 3)
        assert r["observation/state"].shape == (4,) and r["observation/state"].dtype == np.float32
        assert r["prompt"] == "reach the red target"
    # zero actions: the hand does not move between queries (state is the real proprio)
    np.testing.assert_allclose(reqs[0]["observation/state"][:3], reqs[1]["observation/state"][:3], atol=2e-3)
    # the evaluator sees exactly what the recorder would record for the same episode
    sim = MetaWorldSim("reach-v3", 1000, image_size=32)
    sim.reset(0)
    f = sim.observe()
    sim.close()
    assert np.array_equal(f.image, reqs[0]["observation/image"]) and np.array_equal(f.state, reqs[0]["observation/state"])
    out = json.loads((tmp_path / "r.json").read_text())
    t = out["tasks"]["reach-v3"]
    assert t["trials"] == 2 and t["successes"] == 0 and t["wilson95"][0] == 0.0
    assert out["summary"]["overall"]["trials"] == 2
    assert out["server"]["metadata"]["action_dim"] == 4
    assert res["tasks"]["reach-v3"]["episodes"][0]["steps"] == 12
    # zero actions: the hand stays where it started, far from the goal (reach's tolerance: 5 cm)
    for ep in t["episodes"]:
        assert ep["min_obj_to_target"] > 0.05
        assert ep["expert_action_mse"] > 0.01  # zeros, where the expert moves toward the goal


@requires_metaworld
def test_goal_marker_is_visible_and_shared_by_recorder_and_evaluator(tmp_path):
    """The goal site renders at GOAL_MARKER_RADIUS by default (more goal pixels than
    Meta-World's 0.02 m in the same episode), the evaluator's JSON says which radius it
    rendered, and a radius out of range is refused."""
    import mujoco

    from pearl_sim.eval_metaworld import evaluate
    from pearl_sim.metaworld_env import GOAL_MARKER_RADIUS, MetaWorldSim

    def goal_pixels(radius):
        sim = MetaWorldSim("reach-v3", 1000, image_size=64, goal_marker=radius)
        m = sim.env.model
        g = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "goal")
        assert m.site_size[g][0] == radius
        sim.reset(0)
        m.site_rgba[g] = [0, 0, 1, 1]  # pure blue: nothing else in the scene is
        img = sim.render(sim.camera).astype(int)
        sim.close()
        return int(((img[..., 2] > 150) & (img[..., 0] < 60) & (img[..., 1] < 60)).sum())

    assert goal_pixels(GOAL_MARKER_RADIUS) > 2 * goal_pixels(0.02) > 0
    with pytest.raises(PearlSimError, match="goal marker"):
        MetaWorldSim("reach-v3", 1000, goal_marker=0.0)
    with FakePolicyServer(action_dim=4, horizon=8) as srv:
        evaluate("127.0.0.1", srv.port, ["reach-v3"], 1, 1000, 32, 0, tmp_path / "r.json", max_steps=8,
                 goal_marker=0.03)
    assert json.loads((tmp_path / "r.json").read_text())["config"]["goal_marker"] == 0.03


@requires_metaworld
def test_green_goal_colour_changes_the_goal_pixels_and_the_instruction(tmp_path):
    """`goal_color="green"` draws reach's red goal in the other tasks' green: the same episode
    renders the same image except for green pixels where the goal is; the prompt names the
    colour, the results JSON records it, and an unknown colour is refused."""
    from pearl_sim.eval_metaworld import evaluate
    from pearl_sim.metaworld_env import MetaWorldSim, instruction_for

    def frame(color):
        sim = MetaWorldSim("reach-v3", 1000, image_size=64, goal_color=color)
        sim.reset(0)
        img = sim.render(sim.camera).astype(int)
        sim.close()
        return img

    native, green = frame("native"), frame("green")
    changed = np.abs(native - green).sum(-1) > 0
    assert 0 < changed.sum() < 40  # the goal marker only
    assert (green[changed][:, 1] > green[changed][:, 0]).all()  # now green where it was red
    assert (native[changed][:, 0] > native[changed][:, 1]).all()
    assert instruction_for("reach-v3") == "reach the red target"
    assert instruction_for("reach-v3", "green") == "reach the green target"
    assert instruction_for("push-v3", "green") == instruction_for("push-v3")
    with pytest.raises(PearlSimError, match="goal colour"):
        MetaWorldSim("reach-v3", 1000, goal_color="purple")
    with FakePolicyServer(action_dim=4, horizon=8) as srv:
        evaluate("127.0.0.1", srv.port, ["reach-v3"], 1, 1000, 32, 0, tmp_path / "r.json", max_steps=8,
                 goal_color="green")
    assert json.loads((tmp_path / "r.json").read_text())["config"]["goal_color"] == "green"
    assert srv.requests[0]["prompt"] == "reach the green target"


@requires_metaworld
def test_eval_metaworld_bad_reply_is_a_clear_error(tmp_path):
    from pearl_sim.eval_metaworld import evaluate

    with FakePolicyServer(action_dim=4, policy=lambda obs: np.zeros((8, 2))) as srv:
        with pytest.raises(PearlSimError, match="shape"):
            evaluate("127.0.0.1", srv.port, ["reach-v3"], 1, 1000, 32, 0, tmp_path / "r.json", max_steps=8)


@requires_metaworld
def test_replaying_a_recording_through_the_evaluator_succeeds(tmp_path):
    """End to end: record an expert episode, serve its actions back chunk by chunk, and the
    evaluator (same seed, same episode) reproduces the success. Checks determinism of the task
    path, chunk execution and success detection together."""
    from pearl_sim.eval_metaworld import evaluate
    from pearl_sim.lerobot_writer import read_lerobot_dataset
    from pearl_sim.record_metaworld import record

    record(["push-v3"], 1, 0, 32, tmp_path / "ds")
    ds = read_lerobot_dataset(tmp_path / "ds")
    actions = np.stack(ds["data"].column("action").to_numpy(zero_copy_only=False))
    cursor = {"t": 0}

    def replay(obs):
        if obs.get("reset"):
            cursor["t"] = 0
        t = cursor["t"]
        chunk = actions[t:t + 8]
        if len(chunk) < 8:
            chunk = np.concatenate([chunk, np.zeros((8 - len(chunk), 4), np.float32)])
        cursor["t"] += 8
        return chunk

    with FakePolicyServer(action_dim=4, horizon=8, policy=replay) as srv:
        res = evaluate("127.0.0.1", srv.port, ["push-v3"], 1, 0, 32, 0, tmp_path / "r.json")
    ep = res["tasks"]["push-v3"]["episodes"][0]
    assert ep["success"] is True
    assert ep["steps"] <= len(actions) - 10 + 1  # success at the same step as in the recording
    assert ep["min_obj_to_target"] <= 0.05  # the puck reached push-v3's 5 cm tolerance
    # replaying the expert's own actions in its own states: on-policy error ~0 (float32 storage)
    assert ep["expert_action_mse"] < 1e-6


@requires_metaworld
def test_eval_metaworld_server_error_is_fatal(tmp_path):
    from pearl_sim.eval_metaworld import evaluate

    def broken(obs):
        raise ValueError("model exploded")

    with FakePolicyServer(action_dim=4, policy=broken) as srv:
        with pytest.raises(PearlSimError, match="(?s)policy server error.*model exploded"):
            evaluate("127.0.0.1", srv.port, ["reach-v3"], 1, 1000, 32, 0, tmp_path / "r.json", max_steps=8)


def test_unreachable_server_is_a_clear_error():
    from pearl_sim.common import connect_policy

    with pytest.raises(PearlSimError, match="cannot reach"):
        connect_policy("127.0.0.1", 9, timeout_s=1.0)


@requires_libero
@pytest.mark.skipif(not os.environ.get("PEARL_SLOW_TESTS"), reason="LIBERO smoke test is slow; set PEARL_SLOW_TESTS=1")
def test_eval_libero_protocol(tmp_path):
    from pearl_sim.eval_libero import NUM_STEPS_WAIT, evaluate

    def policy(obs):  # hold still and close the gripper (policy convention: 0 = close, 1 = open)
        return np.zeros((8, 7), np.float32)

    with FakePolicyServer(action_dim=7, horizon=8, metadata={"image_size": 96}, policy=policy) as srv:
        res = evaluate("127.0.0.1", srv.port, "libero_object", [0], 1, tmp_path / "l.json", max_steps=16)
    reqs = srv.requests
    assert len(reqs) == 2
    assert reqs[0]["reset"] is True and "reset" not in reqs[1]
    assert reqs[0]["observation/image"].shape == (96, 96, 3)  # size from server metadata
    assert reqs[0]["observation/state"].shape == (8,)
    assert reqs[0]["prompt"] == "pick up the alphabet soup and place it in the basket"
    # the wait steps open the gripper; the policy's 0 must become the env's +1 (close)
    g0, g1 = np.abs(reqs[0]["observation/state"][6:8]), np.abs(reqs[1]["observation/state"][6:8])
    assert np.all(g0 > 0.03) and np.all(g1 < g0 - 0.005), (g0, g1)
    task = res["tasks"]["0"]
    assert task["trials"] == 1 and res["summary"]["overall"]["trials"] == 1
    tr = task["episodes"][0]
    assert tr["steps"] == 16 and tr["error"] is None and tr["success"] is False
    assert res["config"]["num_steps_wait"] == NUM_STEPS_WAIT and res["config"]["max_steps_is_oft"] is False


def test_goal_colours_match_the_rust_cli():
    """`pearl eval --goal-color` validates against `pearl_train::eval::GOAL_COLORS`; it must list
    exactly the colours the driver draws."""
    import re
    from pathlib import Path

    from pearl_sim.metaworld_env import GOAL_COLORS

    src = (Path(__file__).resolve().parents[2] / "crates/pearl-train/src/eval.rs").read_text()
    m = re.search(r"pub const GOAL_COLORS: \[&str; \d+\] = \[([^\]]*)\];", src)
    assert m, "GOAL_COLORS not found in crates/pearl-train/src/eval.rs"
    assert re.findall(r'"([a-z]+)"', m.group(1)) == list(GOAL_COLORS)
