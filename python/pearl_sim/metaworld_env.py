"""Meta-World v3 set-up shared by the recorder and the evaluation driver.

One place defines: the deterministic task list, the cameras and their orientation, the
render settings, the proprio vector and the natural-language instruction of each task, so
that what the policy sees at evaluation is exactly what it was trained on.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from .common import PearlSimError, rotate180

# Meta-World's control step: MuJoCo timestep 0.0025 s x frame_skip 5 = 12.5 ms, i.e. 80 Hz
# (the env's metadata["render_fps"] is 80). Checked at run time by `control_fps`.
METAWORLD_FPS = 80
MAX_EPISODE_STEPS = 500  # SawyerXYZEnv.max_path_length
GOALS_PER_SEED = 50  # metaworld._N_GOALS: MT1(name, seed) makes 50 fixed goal configurations

DEFAULT_CAMERA = "corner"
WRIST_CAMERA = "gripperPOV"
# Meta-World's fixed "corner*" cameras render upside down; rotate them by 180 degrees.
ROTATE_180_CAMERAS = {"corner", "corner2", "corner3", "corner4"}
# Radius of the rendered goal marker (the `goal` site: visual only, no physics). Meta-World's
# 0.02 m covers 1-4 pixels of the 64 px corner view (reach, push: measured over 10 episodes), so
# the goal is barely in the image; at 0.04 m it covers 7-12. Recorder and evaluator share it.
GOAL_MARKER_RADIUS = 0.04
# Largest `--start-noise` (m per axis): the hand stays above the table and inside its mocap box.
MAX_START_NOISE = 0.1
# Colour of the goal marker. Meta-World draws every task's goal green (0, 0.8, 0) except reach's,
# which is red (0.8, 0, 0), the colour of the Sawyer arm it sits beside in the 64 px view.
# "green" draws reach's goal in the other tasks' colour; "native" keeps Meta-World's.
GOAL_COLORS: dict[str, tuple[float, float, float, float] | None] = {
    "native": None,
    "green": (0.0, 0.8, 0.0, 1.0),
}
DEFAULT_GOAL_COLOR = "native"

PROPRIO_NAMES = ["hand_x", "hand_y", "hand_z", "gripper_opening"]
ACTION_NAMES = ["dx", "dy", "dz", "gripper"]

# Natural-language instruction for each supported task (the dataset's `task` string and the
# evaluation `prompt`). Tasks not listed here are refused with a clear error.
INSTRUCTIONS: dict[str, str] = {
    "reach-v3": "reach the red target",
    "reach-wall-v3": "reach the red target over the wall",
    "push-v3": "push the puck to the goal",
    "push-back-v3": "push the puck back to the goal",
    "push-wall-v3": "push the puck around the wall to the goal",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button from the top behind the wall",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "press the button behind the wall",
    "drawer-open-v3": "open the drawer",
    "drawer-close-v3": "close the drawer",
    "door-open-v3": "open the door",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door by turning the lock",
    "door-unlock-v3": "unlock the door by turning the lock",
    "window-open-v3": "slide the window open",
    "window-close-v3": "slide the window closed",
    "faucet-open-v3": "turn the faucet on",
    "faucet-close-v3": "turn the faucet off",
    "handle-press-v3": "press the handle down",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "plate-slide-v3": "slide the plate into the goal",
    "coffee-button-v3": "press the button of the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "turn the dial",
    "sweep-into-v3": "sweep the puck into the hole",
    "basketball-v3": "put the ball into the basket",
    "soccer-v3": "kick the ball into the goal",
    "plate-slide-side-v3": "slide the plate sideways into the goal",
    "shelf-place-v3": "place the puck on the shelf",
    "assembly-v3": "put the ring on the peg",
    "bin-picking-v3": "move the puck from one bin to the other",
    "box-close-v3": "put the lid on the box",
    "coffee-pull-v3": "pull the mug from the coffee machine",
    "disassemble-v3": "take the ring off the peg",
    "drawer-close-v3": "close the drawer",
    "hammer-v3": "hammer the nail into the wall",
    "hand-insert-v3": "insert the gripper into the hole",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-pull-side-v3": "pull the handle up from the side",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "peg-unplug-side-v3": "unplug the peg from the side",
    "pick-out-of-hole-v3": "pick the puck out of the hole",
    "pick-place-wall-v3": "pick and place the puck over the wall",
    "plate-slide-back-v3": "slide the plate back out of the goal",
    "plate-slide-back-side-v3": "slide the plate back out of the goal sideways",
    "stick-pull-v3": "pull the container with the stick",
    "stick-push-v3": "push the container with the stick",
    "sweep-v3": "sweep the puck off the table",
}

_POLICY_NAME_OVERRIDES = {"peg-insert-side-v3": "SawyerPegInsertionSideV3Policy"}


def _quiet_import_metaworld():
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import metaworld  # noqa: F401
        import metaworld.policies  # noqa: F401
    except ImportError as e:
        raise PearlSimError(f"Meta-World is not installed ({e}): pip install metaworld") from e
    import metaworld

    return metaworld


def instruction_for(task: str, goal_color: str = DEFAULT_GOAL_COLOR) -> str:
    """The task's instruction; with a recoloured goal marker it names the colour drawn."""
    if task not in INSTRUCTIONS:
        known = ", ".join(sorted(INSTRUCTIONS))
        raise PearlSimError(f"no instruction defined for Meta-World task {task!r}; supported: {known}")
    check_goal_color(goal_color)
    text = INSTRUCTIONS[task]
    return text if goal_color == "native" else text.replace("the red target", f"the {goal_color} target")


def check_goal_color(goal_color: str) -> None:
    if goal_color not in GOAL_COLORS:
        raise PearlSimError(f"unknown goal colour {goal_color!r}; choose one of {', '.join(GOAL_COLORS)}")


def expert_policy_for(task: str):
    """The scripted expert of `metaworld.policies` for a v3 task, e.g. reach-v3 -> SawyerReachV3Policy."""
    mw = _quiet_import_metaworld()
    name = _POLICY_NAME_OVERRIDES.get(task)
    if name is None:
        if not task.endswith("-v3"):
            raise PearlSimError(f"only Meta-World v3 tasks are supported, got {task!r}")
        stem = task[: -len("-v3")]
        name = "Sawyer" + "".join(p.capitalize() for p in stem.split("-")) + "V3Policy"
    cls = getattr(mw.policies, name, None)
    if cls is None:
        raise PearlSimError(f"no scripted expert {name} in metaworld.policies for task {task!r}")
    return cls()


def task_for_episode(task: str, seed: int, episode: int):
    """Deterministic task (goal configuration) for episode `episode` of a run seeded `seed`.

    Episode e uses `MT1(task, seed=seed + e // 50).train_tasks[e % 50]`: the first 50
    episodes are the 50 fixed goals of `MT1(task, seed)`; later ones take the next seed.
    """
    if episode < 0:
        raise ValueError("episode must be >= 0")
    return _mt1(task, seed + episode // GOALS_PER_SEED).train_tasks[episode % GOALS_PER_SEED]


_MT1_CACHE: dict[tuple[str, int], Any] = {}


def _mt1(task: str, seed: int):
    key = (task, seed)
    if key not in _MT1_CACHE:
        mw = _quiet_import_metaworld()
        if task not in mw.MT1.ENV_NAMES:
            raise PearlSimError(f"{task!r} is not a Meta-World v3 environment")
        _MT1_CACHE[key] = mw.MT1(task, seed=seed)
    return _MT1_CACHE[key]


@dataclass
class MetaWorldFrame:
    image: np.ndarray  # uint8 HxWx3, third-person camera (rotated upright)
    wrist_image: np.ndarray  # uint8 HxWx3, gripperPOV camera
    state: np.ndarray  # float32 (4,): hand xyz + gripper opening


class MetaWorldSim:
    """One Meta-World v3 environment with our two cameras and proprio.

    `reset(episode)` puts the env in the deterministic task of that episode, `observe()`
    renders both cameras; `step(action)` returns (raw_obs, success, truncated).
    """

    def __init__(self, task: str, seed: int, image_size: int = 64, camera: str = DEFAULT_CAMERA,
                 wrist_camera: str = WRIST_CAMERA, fast_render: bool = True,
                 goal_marker: float = GOAL_MARKER_RADIUS, goal_color: str = DEFAULT_GOAL_COLOR):
        check_goal_color(goal_color)
        if image_size < 8 or image_size > 1024:
            raise PearlSimError(f"image size must be in [8, 1024], got {image_size}")
        if not 0.0 < goal_marker <= 0.2:
            raise PearlSimError(f"goal marker radius must be in (0, 0.2] m, got {goal_marker}")
        import mujoco

        self._mujoco = mujoco
        self.task, self.seed, self.image_size = task, seed, image_size
        self.camera, self.wrist_camera = camera, wrist_camera
        mt1 = _mt1(task, seed)
        self.env = mt1.train_classes[task]()
        self.env.set_task(mt1.train_tasks[0])
        model = self.env.model
        for cam in (camera, wrist_camera):
            if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cam) < 0:
                raise PearlSimError(f"Meta-World model has no camera {cam!r}")
        goal = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "goal")
        if goal >= 0:  # tasks without a goal site (button-press-topdown) render unchanged
            model.site_size[goal][0] = goal_marker
            rgba = GOAL_COLORS[goal_color]
            if rgba is not None:
                model.site_rgba[goal] = rgba
        self.goal_marker, self.goal_color = goal_marker, goal_color
        if fast_render:
            # Anti-aliasing off: multisampling is read when the GL context is made, so set it first.
            model.vis.quality.offsamples = 0
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, image_size)
        model.vis.global_.offheight = max(model.vis.global_.offheight, image_size)
        self.renderer = mujoco.Renderer(model, image_size, image_size)
        if fast_render:
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self.fps = control_fps(self.env)
        self.last_obs: np.ndarray | None = None
        self.default_hand_init = np.array(self.env.hand_init_pos, dtype=np.float64)
        self.last_info: dict[str, Any] = {}  # Meta-World's info of the last step (`obj_to_target` etc.)

    def reset(self, episode: int, hand_offset: np.ndarray | None = None) -> np.ndarray:
        """Episode `episode`'s goal; `hand_offset` (m, xyz) moves the hand's start from the
        task's own `hand_init_pos` (the recorder's `--start-noise`; evaluation never does)."""
        self.env.set_task(task_for_episode(self.task, self.seed, episode))
        start = self.default_hand_init if hand_offset is None else self.default_hand_init + np.asarray(hand_offset)
        self.env.hand_init_pos = start
        # Meta-World ignores reset(seed=...); its randomness is the task's fixed goal vector.
        # Seed the env's own RNG anyway so nothing else can drift between runs.
        self.env.seed(self.seed * 100003 + episode)
        obs, _ = self.env.reset()
        self.last_obs = np.asarray(obs, dtype=np.float64)
        return self.last_obs

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool, bool]:
        a = np.clip(np.asarray(action, dtype=np.float32).reshape(-1), -1.0, 1.0)
        if a.shape != (4,):
            raise PearlSimError(f"Meta-World actions are 4-D, got shape {a.shape}")
        obs, _reward, _term, truncated, info = self.env.step(a)
        self.last_obs = np.asarray(obs, dtype=np.float64)
        self.last_info = info
        return self.last_obs, bool(info.get("success", False)), bool(truncated)

    def render(self, camera: str) -> np.ndarray:
        self.renderer.update_scene(self.env.data, camera=camera)
        img = self.renderer.render()
        if camera in ROTATE_180_CAMERAS:
            img = rotate180(img)
        return np.ascontiguousarray(img, dtype=np.uint8)

    def observe(self) -> MetaWorldFrame:
        if self.last_obs is None:
            raise PearlSimError("observe() before reset()")
        return MetaWorldFrame(
            image=self.render(self.camera),
            wrist_image=self.render(self.wrist_camera),
            state=proprio_from_obs(self.last_obs),
        )

    def close(self) -> None:
        try:
            self.renderer.close()
        except Exception:
            pass
        try:
            self.env.close()
        except Exception:
            pass


def proprio_from_obs(obs: np.ndarray) -> np.ndarray:
    """Pearl's Meta-World proprio: obs[0:3] hand (end-effector) xyz in metres, obs[3] gripper opening.

    obs[3] is Meta-World's normalised finger distance (clipped to [0, 1]; 1 = fully open).
    """
    obs = np.asarray(obs)
    if obs.ndim != 1 or obs.shape[0] < 4:
        raise PearlSimError(f"Meta-World observation must be a vector of >= 4, got shape {obs.shape}")
    return obs[:4].astype(np.float32)


def control_fps(env) -> int:
    """The env's step rate: 1 / (timestep * frame_skip), cross-checked with metadata['render_fps']."""
    dt = float(env.model.opt.timestep) * int(env.frame_skip)
    fps = 1.0 / dt
    meta = env.metadata.get("render_fps") if hasattr(env, "metadata") else None
    if meta is not None and abs(meta - fps) > 1e-6:
        warnings.warn(f"Meta-World step rate {fps} Hz differs from metadata render_fps {meta}")
    if abs(fps - round(fps)) > 1e-6:
        warnings.warn(f"Meta-World step rate {fps} Hz is not an integer; rounding for the dataset fps")
    return int(round(fps))
