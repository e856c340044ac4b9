"""`pearl-sim record-libero`: scripted LIBERO pick-and-place episodes -> LeRobot v3.0 dataset.

Demonstrations for LIBERO-Object (every goal is `(In <object> basket_1_contain_region)`), and
world-model video from other suites' pick-and-place tasks (LIBERO-90's living-room and plate
scenes: `(In <object> <container>_contain_region)` or `(On <object> <object>)` goals), which
`--keep-failures` keeps whether the expert succeeds or not.

Conventions are OpenVLA-OFT's (the ones `eval-libero` serves), so a policy trained on the
dataset sees at training time exactly what `eval-libero` sends it:
  * `OffScreenRenderEnv(bddl, camera_heights=256, camera_widths=256)`; after `env.reset()`
    the 10 no-op steps `[0, 0, 0, 0, 0, 0, -1]` of OFT's eval are executed and *not* recorded
    (OFT's eval never shows them to the policy; OFT's "no_noops" RLDS data drops no-ops);
  * images `agentview_image` -> `observation.images.image`, `robot0_eye_in_hand_image` ->
    `observation.images.wrist_image`, rotated 180 degrees and resized (JPEG round trip +
    Lanczos) to `--image-size`: built by `eval_libero.libero_request`, the evaluator's own code;
  * `observation.state` = eef pos (3) + axis-angle of the eef quat (3) + gripper qpos (2);
  * `action` = 7-D `[dx, dy, dz, drx, dry, drz, gripper]`: the executed OSC_POSE delta (in
    [-1, 1]; rotation 0 except a turn about z when the grasp plan needs one) and the gripper
    in the *policy* convention of OFT's LIBERO RLDS data, 1 = open / 0 = close (openvla `libero_dataset_transform`: `1 - clip(a, 0, 1)`
    of LIBERO's -1 = open / +1 = close). `eval-libero` maps it back with
    `oft_gripper_to_env` (`-sign(2x - 1)`), so the dataset stores what the policy must output;
  * task string = the task's `language`; fps 20 (LIBERO's `control_freq`).

Initial states: LIBERO's fixed `get_task_init_states(t)` are the evaluation's and are never
used here. Attempt `a` of a run with seed `S` calls `env.seed(S * 100003 + a)` (LIBERO's seed
is `np.random.seed`) and `env.reset()`, which samples the object placements from the BDDL
regions and the robot's joints with robosuite's "default" initialisation noise (Gaussian,
std 0.02 rad): the same distribution LIBERO's fixed init states were drawn from (their joint
spread is std ~0.02). Same seed, same dataset.

The expert is state based: it reads `<object>_pos` and `<container>_pos` from the observation,
the pair named by the task's BDDL goal `(In <object> <container>_contain_region)`, and picks
its grasp height from the object's MuJoCo collision geometry (flat boxes are gripped low) and
its grasp point and hand yaw from the geometry of the object and its neighbours (`plan_grasp`:
the hand must not land on a tall neighbour).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .common import PearlSimError, Progress, episode_arrays, write_json
from .eval_libero import (
    DUMMY_ACTION,
    NUM_STEPS_WAIT,
    RENDER_RESOLUTION,
    TASK_MAX_STEPS,
    apply_fast_render,
    libero_suite,
    libero_request,
)
from .lerobot_writer import LeRobotWriter, read_episodes

# Release height over the target's body position: into a container from above its rim, onto an
# object (a plate) from just over it.
PLACE_DZ = {"in": 0.15, "on": 0.10}
STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_axis_angle_x", "eef_axis_angle_y", "eef_axis_angle_z",
               "gripper_qpos_left", "gripper_qpos_right"]
ACTION_NAMES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]
GRIPPER_CONVENTION = "1 = open, 0 = close (OFT/OpenVLA LIBERO RLDS policy convention; env -1 = open, +1 = close)"
INIT_STATES = ("env.seed(seed * 100003 + attempt); env.reset() (BDDL region sampling + robosuite default "
               "joint noise 0.02); LIBERO's fixed init states are not used")
SEED_STRIDE = 100003
FPS = 20  # LIBERO's control_freq


# --------------------------------------------------------------------------------------
# Pure helpers (tested without the simulator)
# --------------------------------------------------------------------------------------


def parse_task_ids(spec: str | None, n_tasks: int) -> list[int]:
    """'0-9', '0,3,5', '0-2,7' or None / 'all' (every task) -> task ids, in the given order."""
    if spec is None or spec.strip().lower() in ("", "all"):
        return list(range(n_tasks))
    ids: list[int] = []
    for part in (p.strip() for p in spec.split(",")):
        if not part:
            continue
        m = re.fullmatch(r"(\d+)\s*-\s*(\d+)", part)
        if m:
            lo, hi = int(m.group(1)), int(m.group(2))
            if hi < lo:
                raise PearlSimError(f"bad task range {part!r} in --tasks: end before start")
            ids.extend(range(lo, hi + 1))
        elif re.fullmatch(r"-?\d+", part):
            ids.append(int(part))
        else:
            raise PearlSimError(f"bad task id or range {part!r} in --tasks {spec!r} (use e.g. 0-9 or 0,3,5)")
    if not ids:
        raise PearlSimError(f"no task ids in --tasks {spec!r}")
    bad = sorted({i for i in ids if not 0 <= i < n_tasks})
    if bad:
        raise PearlSimError(f"task ids {bad} out of range: the suite has {n_tasks} tasks (0-{n_tasks - 1})")
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise PearlSimError(f"task ids {dup} given more than once")
    return ids


def pick_place_targets(goal_state: list) -> tuple[str, str, str]:
    """A BDDL goal with one pick-and-place predicate -> (object, target, kind).

    `[['in', obj, '<container>_contain_region']]` -> (obj, container, "in");
    `[['on', obj, '<object>']]` (a movable object such as a plate, not a region) -> (obj, object, "on").
    """
    preds = [g for g in goal_state if isinstance(g, (list, tuple))]
    if len(preds) == 1 and len(preds[0]) == 3:
        kind, obj, target = (str(x) for x in preds[0])
        kind = kind.lower()
        suffix = "_contain_region"
        if kind == "in" and target.endswith(suffix):
            return obj, target[: -len(suffix)], "in"
        if kind == "on" and not target.endswith(("_region", "_side")):
            return obj, target, "on"
    raise PearlSimError(f"no scripted expert for goal {goal_state!r}: expected a single (In object "
                        "<container>_contain_region) or (On object <object>)")


def task_goal(suite, task_id: int) -> tuple[str, str, str]:
    """`pick_place_targets` of a task's BDDL goal, read without building the env."""
    from libero.libero import get_libero_path
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    task = suite.get_task(task_id)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    try:
        return pick_place_targets(robosuite_parse_problem(bddl)["goal_state"])
    except PearlSimError as e:
        raise PearlSimError(f"task {task_id} ({task.language!r}): {e}") from None


def env_gripper_to_dataset(g: np.ndarray | float) -> np.ndarray:
    """LIBERO gripper command (-1 = open, +1 = close) -> dataset/policy value (1 = open, 0 = close).

    openvla `libero_dataset_transform`: `1 - clip(a, 0, 1)`; the inverse of `oft_gripper_to_env`
    on {-1, +1}.
    """
    return 1.0 - np.clip(np.asarray(g, dtype=np.float64), 0.0, 1.0)


def libero_features(image_size: int) -> dict[str, dict]:
    img = {"dtype": "image", "shape": [image_size, image_size, 3], "names": ["height", "width", "channels"]}
    return {
        "observation.images.image": dict(img),
        "observation.images.wrist_image": dict(img),
        "observation.state": {"dtype": "float32", "shape": [8], "names": list(STATE_NAMES)},
        "action": {"dtype": "float32", "shape": [7], "names": list(ACTION_NAMES)},
    }


def libero_frame(obs: dict, image_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Raw LIBERO observation -> (image, wrist_image, state) as stored: what `eval-libero` sends."""
    req, _ = libero_request(obs, "", image_size, reset=False)
    return req["observation/image"], req["observation/wrist_image"], req["observation/state"]


@dataclass
class PickPlaceExpert:
    """Scripted pick-and-place on privileged object positions, proportional control.

    Phases (heights in metres, relative to the object / container body position):
    above the object (+0.12), descend to the grasp height (+0.03, but at most 0.01 under the
    object's top and at least 0.01 over its bottom: flat boxes are gripped low), close
    (`grasp_steps`), lift (+0.25 over the grasp point), above the container (+0.25, never lower
    than the lift: a tall bottle clears the rim), lower (`place_dz`: +0.15 into a container,
    +0.10 onto an object, `PLACE_DZ`), open (until the end).
    A phase ends when the eef is within `tol` (descent: `tol / 2`) of its target or after
    `phase_timeout` steps. Returns LIBERO env actions (gripper -1 = open, +1 = close).

    Grasp plan: the hand is a box 0.206 m long along the fingers' opening axis (`HAND_HALF`), so
    a tall neighbour beside the object along that axis stops the descent (the hand rests on it).
    When `reset` gets the object's `footprint` and the `obstacles`, and the hand centred on the
    object would come closer than `HAND_MARGIN` to one of them, `plan_grasp` moves the grasp
    point along the object and, if that is not enough, turns the hand about z (only to yaws at
    which the object fits between the fingers, `MAX_GRIP_WIDTH`). The turn happens in the first
    phase, which ends only once the yaw is reached; without a plan the rotation actions stay 0.
    """

    obj: str
    container: str
    place_dz: float = PLACE_DZ["in"]
    gain: float = 12.0
    tol: float = 0.01
    grasp_steps: int = 12
    phase_timeout: int = 80
    yaw_gain: float = 5.0  # per radian; one unit of rotation action turns ~0.09 rad per step
    yaw_tol: float = 0.05

    def __post_init__(self) -> None:
        self.reset()

    def reset(self, obj_z: float | None = None, extent_z: tuple[float, float] | None = None,
              footprint: np.ndarray | None = None, obstacles: list[Obstacle] | None = None,
              hand_yaw: float | None = None) -> None:
        """`extent_z` = (bottom, top) of the object and `obj_z` its body height (same time), if known;
        for the grasp plan, `footprint` = the object's collision-box corners in world xy relative to
        its body position (`object_footprint`), `obstacles` the other objects relative to the same
        position (`table_obstacles`) and `hand_yaw` the hand's (`hand_yaw_of`), all at one time."""
        self.phase, self.count = 0, 0
        self.hold: np.ndarray | None = None
        self.grasp_dz = 0.03
        if obj_z is not None and extent_z is not None:
            bottom, top = extent_z
            self.grasp_dz = max(min(obj_z + 0.03, top - 0.01), bottom + 0.01) - obj_z
        self.yaw: float | None = None
        self.offset = np.zeros(3)
        if footprint is not None and obstacles and hand_yaw is not None and obj_z is not None:
            tall = [o for o in obstacles if o.top > obj_z + self.grasp_dz + HAND_BOTTOM_OVER_EEF]
            self.yaw, self.offset[:2] = plan_grasp(footprint, tall, hand_yaw)

    def _target(self, obs: dict) -> tuple[np.ndarray, float]:
        o = np.asarray(obs[f"{self.obj}_pos"], dtype=np.float64)
        c = np.asarray(obs[f"{self.container}_pos"], dtype=np.float64)
        up = np.array([0.0, 0.0, 1.0])
        if self.phase == 0:
            return o + self.offset + 0.12 * up, -1.0
        if self.phase == 1:
            return o + self.offset + self.grasp_dz * up, -1.0
        if self.phase == 2:
            return self.hold, 1.0
        if self.phase == 3:
            return self.hold + 0.25 * up, 1.0
        if self.phase == 4:
            return np.array([c[0], c[1], max(c[2] + 0.25, self.hold[2] + 0.25)]), 1.0
        if self.phase == 5:
            return c + self.place_dz * up, 1.0
        return self.hold, -1.0

    def _yaw_error(self, obs: dict) -> float:
        if self.yaw is None:
            return 0.0
        return wrap_half_turn(self.yaw - hand_yaw_of(obs["robot0_eef_quat"]))

    def act(self, obs: dict) -> np.ndarray:
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        yaw_err = self._yaw_error(obs)
        while True:
            target, grip = self._target(obs)
            tol = self.tol / 2 if self.phase == 1 else self.tol
            reached = np.linalg.norm(target - eef) < tol and (self.phase > 0 or abs(yaw_err) < self.yaw_tol)
            done = (self.count >= self.grasp_steps) if self.phase == 2 else (
                self.phase < 6 and (reached or self.count >= self.phase_timeout))
            if not done:
                break
            self.phase, self.count = self.phase + 1, 0
            if self.phase in (2, 6):
                self.hold = eef.copy()  # close / open where the hand is
        self.count += 1
        a = np.zeros(7)
        a[:3] = np.clip(self.gain * (target - eef), -1.0, 1.0)
        a[5] = np.clip(self.yaw_gain * yaw_err, -1.0, 1.0)  # OSC_POSE: world-frame axis-angle
        a[6] = grip
        return a


# The Panda hand's collision box (`gripper0_hand_collision`, half extents 0.032 x 0.047 x 0.103 m):
# in the xy plane 0.103 m along the fingers' opening axis (the eef frame's y) and 0.032 m across.
HAND_HALF = (0.103, 0.032)
HAND_MARGIN = 0.01  # clearance wanted between the hand's footprint and a neighbour's
HAND_BOTTOM_OVER_EEF = 0.03  # the hand's underside over the grasp point: lower neighbours never touch it
MAX_GRIP_WIDTH = 0.065  # object width along the opening axis the fingers close on (Panda opens 0.08 m)
FINGER_INSET = 0.012  # the finger pads stay this far inside the object's ends when the grasp moves
SHIFT_STEP = 0.0025
TURN_COST = 0.3  # metres of grasp-point shift per radian of turn: rotation-free demonstrations first


@dataclass
class Obstacle:
    """Another object on the table: its xy centre (relative to the grasped object's body), footprint
    radius and top height (world z), in metres."""

    xy: np.ndarray
    radius: float
    top: float


def hand_yaw_of(quat_xyzw: np.ndarray) -> float:
    """World yaw of the hand's wide axis (the eef frame's y axis) from robosuite's xyzw eef quat."""
    x, y, z, w = (float(v) for v in quat_xyzw)
    return float(np.arctan2(1 - 2 * (x * x + z * z), 2 * (x * y - z * w)))  # atan2(R[1, 1], R[0, 1])


def wrap_half_turn(a: float) -> float:
    """An axis angle difference into [-pi/2, pi/2): the hand's axis is a line, not a direction."""
    return float((a + np.pi / 2) % np.pi - np.pi / 2)


def hand_clearance(centre: np.ndarray, obstacles: list[Obstacle], yaw: float) -> float:
    """Smallest gap between the hand's footprint (at `centre`, wide axis at `yaw`) and the
    obstacles' discs; `inf` without obstacles."""
    c, s = np.cos(yaw), np.sin(yaw)
    gap = np.inf
    for o in obstacles:
        d = o.xy - centre
        u, v = abs(c * d[0] + s * d[1]), abs(-s * d[0] + c * d[1])  # along / across the wide axis
        outside = np.hypot(max(u - HAND_HALF[0], 0.0), max(v - HAND_HALF[1], 0.0))
        gap = min(gap, outside - o.radius)
    return float(gap)


def plan_grasp(footprint: np.ndarray, obstacles: list[Obstacle], hand_yaw: float) -> tuple[float | None, np.ndarray]:
    """(yaw, xy offset of the grasp point from the object's body) for the descent.

    Candidates: turns of the hand on a 5-degree grid over a half turn at which the object's width
    along the opening axis is at most `MAX_GRIP_WIDTH`, times grasp points moved along the object
    across that axis in `SHIFT_STEP`s (finger pads `FINGER_INSET` inside its ends). The untouched
    grasp (no turn, no offset) is kept when it clears every obstacle by `HAND_MARGIN`; otherwise
    the clearing candidate that moves least (`TURN_COST`: a 5-degree turn weighs as much as
    moving 2.6 cm), or the one that
    clears most if none does. `footprint`: object corners in world xy relative to its body.
    Returns `None` for the yaw when the hand keeps its own."""
    pts = np.asarray(footprint, dtype=np.float64).reshape(-1, 2)
    best, best_key = (0.0, 0.0), None
    for turn in np.deg2rad(np.arange(-90, 90, 5)):
        yaw = hand_yaw + turn
        u, v = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
        along, across = pts @ u, pts @ v
        if along.max() - along.min() > MAX_GRIP_WIDTH:
            continue
        lo, hi = across.min() + FINGER_INSET, across.max() - FINGER_INSET
        steps = np.arange(np.ceil(lo / SHIFT_STEP), np.floor(hi / SHIFT_STEP) + 1) * SHIFT_STEP
        for shift in steps if len(steps) else np.array([(lo + hi) / 2]):
            gap = hand_clearance(shift * v, obstacles, yaw)
            moved = TURN_COST * abs(turn) + abs(shift)
            if turn == 0 and shift == 0 and gap >= HAND_MARGIN:
                return None, np.zeros(2)
            key = (gap >= HAND_MARGIN, -moved if gap >= HAND_MARGIN else gap)
            if best_key is None or key > best_key:
                best, best_key = (float(turn), float(shift)), key
    if best_key is None:
        return None, np.zeros(2)
    turn, shift = best
    yaw = hand_yaw + turn
    return (yaw if turn != 0 else None), shift * np.array([-np.sin(yaw), np.cos(yaw)])


# --------------------------------------------------------------------------------------
# Recording
# --------------------------------------------------------------------------------------


def _collision_geoms(env, name: str) -> list[int]:
    """Ids of the colliding geoms under an object's root body; a clear error when it has none."""
    sim = env.env.sim
    m = sim.model._model
    root = sim.model.body_name2id(env.env.objects_dict[name].root_body)
    out = []
    for g in range(m.ngeom):
        b = int(m.geom_bodyid[g])
        while b not in (0, root):
            b = int(m.body_parentid[b])
        if b == root and (m.geom_contype[g] or m.geom_conaffinity[g]):
            out.append(g)
    if not out:
        raise PearlSimError(f"object {name!r} has no collision geometry")
    return out


def object_aabb(env, name: str) -> tuple[np.ndarray, np.ndarray]:
    """World (min, max) corners of an object's collision geoms (MuJoCo's per-geom local AABBs)."""
    sim = env.env.sim
    m, d = sim.model._model, sim.data._data
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for g in _collision_geoms(env, name):
        c, h = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
        rot = d.geom_xmat[g].reshape(3, 3)
        centre, half = d.geom_xpos[g] + rot @ c, np.abs(rot) @ h
        lo, hi = np.minimum(lo, centre - half), np.maximum(hi, centre + half)
    return lo, hi


def object_extent_z(env, name: str) -> tuple[float, float]:
    """(bottom, top) world z of an object's collision geometry."""
    lo, hi = object_aabb(env, name)
    return float(lo[2]), float(hi[2])


def object_footprint(env, name: str, origin: np.ndarray) -> np.ndarray:
    """The corners of an object's collision boxes (MuJoCo's per-geom local AABBs) in world xy,
    relative to `origin` (its body position): (8 * geoms, 2)."""
    sim = env.env.sim
    m, d = sim.model._model, sim.data._data
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
    pts = []
    for g in _collision_geoms(env, name):
        c, h = m.geom_aabb[g, :3], m.geom_aabb[g, 3:]
        rot = d.geom_xmat[g].reshape(3, 3)
        pts.append((d.geom_xpos[g] + (c + signs * h) @ rot.T)[:, :2] - np.asarray(origin, dtype=np.float64)[:2])
    return np.concatenate(pts)


def table_obstacles(env, exclude: tuple[str, ...], origin: np.ndarray) -> list[Obstacle]:
    """Every other object as an `Obstacle` relative to `origin` (xy): a disc at its xy AABB's
    centre whose radius is the mean of the AABB's two half sizes (a can's own radius; a box's
    between in- and circumcircle)."""
    out = []
    for name in env.env.objects_dict:
        if name in exclude:
            continue
        lo, hi = object_aabb(env, name)
        half = (hi[:2] - lo[:2]) / 2
        out.append(Obstacle(xy=(lo[:2] + hi[:2]) / 2 - np.asarray(origin, dtype=np.float64)[:2], radius=float((half.min() + half.max()) / 2), top=float(hi[2])))
    return out


def make_env(suite, task_id: int):
    """OFT's render settings; robosuite's default joint noise so seeded resets vary the robot too."""
    from libero.libero import get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    task = suite.get_task(task_id)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    return OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=RENDER_RESOLUTION, camera_widths=RENDER_RESOLUTION,
                              initialization_noise="default")


def run_expert_episode(env, expert: PickPlaceExpert, env_seed: int, image_size: int, max_steps: int,
                       post_success_steps: int, fast_render: bool = True, action_noise: float = 0.0,
                       rng: np.random.Generator | None = None,
                       on_obs: Callable[[dict], None] | None = None) -> tuple[dict[str, np.ndarray], bool]:
    """Seeded reset, OFT's 10 no-op steps (not recorded), then the expert until `done` +
    `post_success_steps` or `max_steps`. Frame t = (observation before step t, action at t).
    `on_obs` sees each recorded raw observation (tests)."""
    env.seed(env_seed)
    env.reset()
    if fast_render:
        apply_fast_render(env)
    for _ in range(NUM_STEPS_WAIT):
        obs, _r, _done, _info = env.step(DUMMY_ACTION)
    missing = [k for k in (f"{expert.obj}_pos", f"{expert.container}_pos") if k not in obs]
    if missing:
        raise PearlSimError(f"the observation has no {missing}: the expert needs both positions")
    o = obs[f"{expert.obj}_pos"]
    expert.reset(float(o[2]), object_extent_z(env, expert.obj), object_footprint(env, expert.obj, o),
                 table_obstacles(env, (expert.obj, expert.container), o), hand_yaw_of(obs["robot0_eef_quat"]))
    images, wrists, states, actions = [], [], [], []
    success_at = None
    for t in range(max_steps):
        if on_obs is not None:
            on_obs(obs)
        img, wrist, state = libero_frame(obs, image_size)
        a = expert.act(obs)
        if action_noise > 0.0:
            assert rng is not None
            a[:3] += rng.normal(0.0, action_noise, size=3)
        a[:6] = np.clip(a[:6], -1.0, 1.0)
        images.append(img)
        wrists.append(wrist)
        states.append(state)
        actions.append(np.concatenate([a[:6], env_gripper_to_dataset(a[6:7])]).astype(np.float32))
        obs, _r, done, _info = env.step(a.tolist())
        if done and success_at is None:
            success_at = t
        if success_at is not None and t - success_at >= post_success_steps:
            break
    return episode_arrays(images, wrists, states, actions), success_at is not None


def _check_args(suite_name: str, episodes: int, image_size: int, max_steps: int | None,
                max_attempts_factor: float, action_noise: float, post_success_steps: int) -> None:
    if suite_name not in TASK_MAX_STEPS:
        raise PearlSimError(f"unknown suite {suite_name!r} for record-libero; one of {sorted(TASK_MAX_STEPS)}")
    if episodes < 1:
        raise PearlSimError(f"--episodes must be >= 1, got {episodes}")
    if image_size < 1:
        raise PearlSimError(f"--image-size must be >= 1, got {image_size}")
    if max_steps is not None and max_steps < 1:
        raise PearlSimError(f"--max-steps must be >= 1, got {max_steps}")
    if max_attempts_factor < 1.0:
        raise PearlSimError(f"--max-attempts-factor must be >= 1, got {max_attempts_factor}")
    if action_noise < 0:
        raise PearlSimError("--action-noise must be >= 0")
    if post_success_steps < 0:
        raise PearlSimError("--post-success-steps must be >= 0")


def _record_task(suite, suite_name: str, tid: int, goal: tuple[str, str, str], episodes: int, seed: int,
                 image_size: int, part: Path, max_steps: int, post_success_steps: int, max_attempts: int,
                 action_noise: float, fast_render: bool, keep_failures: bool) -> dict[str, Any]:
    """One task into its own finished dataset `part`; returns the task's report entry."""
    task = suite.get_task(tid)
    obj, container, kind = goal
    writer = LeRobotWriter(part, fps=FPS, features=libero_features(image_size), robot_type="panda", overwrite=True)
    env = make_env(suite, tid)
    t_task = time.time()
    try:
        if env.env.control_freq != FPS:
            raise PearlSimError(f"task {tid}: control_freq {env.env.control_freq}, expected {FPS}")
        expert = PickPlaceExpert(obj, container, place_dz=PLACE_DZ[kind])
        rng = np.random.default_rng([seed, zlib.crc32(task.name.encode())]) if action_noise > 0 else None
        kept, attempts, successes, failed, errors, lengths, steps_task = 0, 0, 0, [], [], [], 0
        moved, turned = 0, 0  # attempts whose grasp plan moved the grasp point / turned the hand
        bar = Progress(episodes, desc=f"{suite_name} task {tid}")
        while kept < episodes and attempts < max_attempts:
            env_seed = seed * SEED_STRIDE + attempts
            try:
                data, ok = run_expert_episode(env, expert, env_seed, image_size, max_steps, post_success_steps,
                                              fast_render, action_noise, rng)
            except PearlSimError:
                raise
            except Exception as e:  # a sim crash fails the attempt (as in OFT's eval), not the run
                errors.append({"env_seed": env_seed, "error": f"{type(e).__name__}: {e}"})
                failed.append(env_seed)
                attempts += 1
                continue
            steps_task += len(data["action"]) + NUM_STEPS_WAIT
            successes += int(ok)
            moved += int(bool(np.any(expert.offset)))
            turned += int(expert.yaw is not None)
            if ok or keep_failures:
                writer.add_episode(data, task.language)
                kept += 1
                lengths.append(int(len(data["action"])))
                bar.update(1, len=lengths[-1], ok=successes)
            if not ok:
                failed.append(env_seed)
            attempts += 1
        bar.close()
    finally:
        try:
            env.close()
        except Exception:
            pass
    if writer.episodes:
        writer.finalize()
    dt = time.time() - t_task
    return {
        "task_id": tid, "instruction": task.language, "object": obj, "container": container, "goal": kind,
        "kept": kept, "successes": successes, "attempts": attempts, "complete": kept >= episodes,
        "failed_env_seeds": failed, "errors": errors, "grasp_moved": moved, "grasp_turned": turned,
        "expert_success_rate": successes / attempts if attempts else None,
        "mean_length": float(np.mean(lengths)) if lengths else None,
        "env_steps": steps_task, "seconds": dt, "steps_per_s": steps_task / dt if dt > 0 else None,
    }


def parts_dir(out: Path) -> Path:
    """Where a recording keeps its finished per-task datasets until they are merged into `out`."""
    out = Path(out)
    return out.with_name(out.name + ".parts")


PART_REPORT = "task_report.json"  # written last: a part with it is finished


def record(suite_name: str, tasks: str | None, episodes: int, seed: int, image_size: int, out: Path,
           max_steps: int | None = None, post_success_steps: int = 10, max_attempts_factor: float = 2.0,
           action_noise: float = 0.0, fast_render: bool = True, overwrite: bool = False,
           keep_failures: bool = False, resume: bool = False) -> dict[str, Any]:
    """Record `episodes` successful expert episodes per task (at most `factor x episodes` attempts).

    Every task must have a pick-and-place goal (`pick_place_targets`); all are checked before
    anything is simulated. `max_steps` defaults to OFT's budget for the suite (280 for
    libero_object). `keep_failures` writes failed episodes too: world-model video, where what
    matters is the scene moving, not the task being solved (and the tests' capped episode).

    Nothing recorded is lost to an interruption: each task is written to its own finished
    dataset under `parts_dir(out)` (with its report, written last) and the parts are merged into
    `out` at the end, in task order. `resume` keeps the finished parts of an interrupted run
    with the same arguments and records only the other tasks; every episode depends only on
    its task, seed and attempt, so a resumed recording equals an uninterrupted one.
    """
    _check_args(suite_name, episodes, image_size, max_steps, max_attempts_factor, action_noise, post_success_steps)
    if max_steps is None:
        max_steps = TASK_MAX_STEPS[suite_name]
    suite = libero_suite(suite_name)
    ids = parse_task_ids(tasks, suite.n_tasks)
    goals = {tid: task_goal(suite, tid) for tid in ids}
    out, parts = Path(out), parts_dir(out)
    if resume and parts.exists() and out.exists():
        shutil.rmtree(out)  # a merge that was interrupted: the parts go only after `out` is complete
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise PearlSimError(f"output directory {out} exists and is not empty (use --overwrite)")
    if parts.exists() and not resume:
        if not overwrite:
            raise PearlSimError(f"{parts} holds the finished tasks of an interrupted recording: "
                                "--resume continues it, --overwrite starts again")
        shutil.rmtree(parts)

    max_attempts = max(episodes, int(np.ceil(episodes * max_attempts_factor)))
    settings = {
        "suite": suite_name, "seed": seed, "image_size": image_size, "render_resolution": RENDER_RESOLUTION,
        "fps": FPS, "max_steps": max_steps, "num_steps_wait": NUM_STEPS_WAIT, "post_success_steps": post_success_steps,
        "episodes_per_task": episodes, "max_attempts_per_task": max_attempts, "action_noise": action_noise,
        "fast_render": fast_render, "keep_failures": keep_failures,
    }
    report: dict[str, Any] = {**settings, "init_states": INIT_STATES, "gripper_convention": GRIPPER_CONVENTION,
                              "tasks": {}}
    t0 = time.time()
    for tid in ids:
        part = parts / f"task_{tid:03d}"
        done = part / PART_REPORT
        if resume and done.is_file():
            prev = json.loads(done.read_text())
            if prev.get("settings") != settings:
                raise PearlSimError(f"{part} was recorded with other settings ({prev.get('settings')}); "
                                    "--overwrite starts again")
            entry = prev["task"]
            print(f"{suite_name} task {tid}: kept {entry['kept']} episodes from the interrupted run", file=sys.stderr)
        else:
            entry = _record_task(suite, suite_name, tid, goals[tid], episodes, seed, image_size, part, max_steps,
                                 post_success_steps, max_attempts, action_noise, fast_render, keep_failures)
            write_json({"settings": settings, "task": entry}, done)
        report["tasks"][str(tid)] = entry
        if not entry["complete"]:
            print(f"warning: {suite_name} task {tid}: only {entry['kept']}/{episodes} successful episodes in "
                  f"{entry['attempts']} attempts", file=sys.stderr)
    report["incomplete_tasks"] = [int(k) for k, v in report["tasks"].items() if not v["complete"]]
    total_steps = sum(v["env_steps"] for v in report["tasks"].values())
    seconds = sum(v["seconds"] for v in report["tasks"].values())
    report.update({"seconds": seconds, "wall_seconds_this_run": time.time() - t0, "env_steps": total_steps,
                   "steps_per_s": total_steps / seconds if seconds > 0 else None})
    finished = [parts / f"task_{tid:03d}" for tid in ids if report["tasks"][str(tid)]["kept"] > 0]
    if not finished:
        raise PearlSimError(f"the expert succeeded in no episode; nothing written (per-task reports: {parts})")
    writer = LeRobotWriter(out, fps=FPS, features=libero_features(image_size), robot_type="panda", overwrite=overwrite)
    for part in finished:
        for frames, task in read_episodes(part):
            writer.add_episode(frames, task)
    info = writer.finalize()
    report.update({
        "total_episodes": info["total_episodes"], "total_frames": info["total_frames"],
        "bytes": sum(p.stat().st_size for p in out.rglob("*") if p.is_file()),
    })
    write_json(report, out / "record_report.json")
    shutil.rmtree(parts)
    return report
