"""The single environments: atomic actions, and the paper's macro actions."""

from __future__ import annotations

import json
import math
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from . import _lexo

ACTIONS = ("forward", "left", "right")


def _data_dir() -> str:
    from . import data_dir

    return str(data_dir())


def _env_json(env_config: dict | None) -> str | None:
    return None if env_config is None else json.dumps(env_config)


def observation_space(spec: dict) -> spaces.Dict:
    """The observation space of environments with this layout."""
    h, w = spec["depth"]
    s = spec["map"]
    parts: dict[str, spaces.Space] = {
        "depth": spaces.Box(0.0, float(spec["max_depth_m"]), (h, w), np.float32),
    }
    if spec["rgb"] is not None:
        rh, rw = spec["rgb"]
        parts["rgb"] = spaces.Box(0, 255, (rh, rw, 3), np.uint8)
    parts["map"] = spaces.Box(0, 1, (5, s, s), np.uint8)
    # x, z within 10 km of the origin, metres; yaw in [0, 2 pi).
    parts["pose"] = spaces.Box(
        np.array([-1e4, -1e4, 0.0], np.float32),
        np.array([1e4, 1e4, 2 * math.pi], np.float32),
        (3,),
        np.float32,
    )
    parts["heading"] = spaces.Box(-1.0, 1.0, (2,), np.float32)
    return spaces.Dict(parts)


def _options(options: dict | None) -> tuple[str | None, Any]:
    options = dict(options or {})
    scene = options.pop("scene", None)
    start = options.pop("start", None)
    if options:
        raise ValueError(
            f"reset options: unknown keys {sorted(options)} (known: scene, start)"
        )
    if isinstance(start, (list, np.ndarray)):
        start = tuple(float(v) for v in start)
    return scene, start


class _Base(gymnasium.Env):
    """What both single environments share: the Rust environment, the
    observation buffers and reset."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        dataset: str = "procgen-small",
        split: str = "train",
        max_steps: int = 1000,
        rgb: bool = False,
        map_pool: int = 4,
        env_config: dict | None = None,
    ):
        self._env = _lexo.Env(
            dataset, split, max_steps, _env_json(env_config), rgb, map_pool, _data_dir()
        )
        spec = self._env.spec()
        self.observation_space = observation_space(spec)
        self._obs = {k: np.zeros(v.shape, v.dtype) for k, v in self.observation_space.items()}
        self.max_steps = max_steps

    @property
    def scenes(self) -> list[str]:
        """The scenes episodes are drawn from."""
        return self._env.scene_names()

    def _observe(self) -> dict[str, np.ndarray]:
        o = self._obs
        self._env.observe(o["depth"], o.get("rgb"), o["map"], o["pose"], o["heading"])
        return {k: v.copy() for k, v in o.items()}

    def _info(self, status: dict) -> dict:
        scene, start, seed = self._env.episode()
        info = {
            "coverage": status["coverage"],
            "steps": status["steps"],
            "collided": status["collided"],
            "scene": scene,
            "seed": seed,
        }
        if start < 2**63:
            info["start"] = start
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Starts an episode. ``seed`` draws the scene and the start pose;
        ``options={"scene": name, "start": k}`` picks the scene and its
        ``k``-th start pose for that seed (the ``k``-th episode of the
        scene in ``cargo xtask eval --seed SEED``), or ``"start": (x, z,
        yaw)`` a pose outright."""
        super().reset(seed=seed)
        if seed is None:
            # The next of the stream the last seeded reset began.
            seed = int(self.np_random.integers(0, 2**63))
        scene, start = _options(options)
        status = self._env.reset(seed=seed, scene=scene, start=start)
        return self._observe(), self._info(status)


    def policy_step(self, policy):
        """One decision of a :class:`lexo.Policy` on this environment, with
        the macro-actions it was trained with (for the ``atomic`` method,
        one atomic step; for the frontier agent, a navigation and the turn
        after it). Returns ``(obs, reward,
        terminated, truncated, info)`` as ``step``; ``info`` also has
        ``atomic_steps``, ``choice`` (the option, 0 navigate and 1 look
        around, or the atomic action) and ``values`` (the two option values
        it chose on, learned policies), ``stopped`` (the frontier agent
        has no reachable frontier left and will take no more steps)."""
        s = self._env.policy_step(policy._policy)
        info = self._info(s)
        for k in ("atomic_steps", "choice", "values", "stopped"):
            if k in s:
                info[k] = s[k]
        return self._observe(), s["reward"], s["terminated"], s["truncated"], info


class ExploreEnv(_Base):
    """Exploration with atomic actions: 0 forward (0.25 m), 1 turn left,
    2 turn right (10 degrees). The reward is the coverage gained;
    ``terminated`` means every explorable cell is explored, ``truncated``
    that the step budget ran out."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.action_space = spaces.Discrete(3)

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r}: expected 0 (forward), 1 (left) or 2 (right)")
        s = self._env.step(int(action))
        return self._observe(), s["reward"], s["terminated"], s["truncated"], self._info(s)


class ExploreMacroEnv(_Base):
    """The paper's action space: ``{"option": 0, "goal": [row, col]}``
    navigates to a goal on the map (both in ``[-1, 1]``, snapped to the
    nearest frontier, planned by fast marching), ``{"option": 1, "angle":
    [a]}`` looks around by ``a`` radians (positive turns left, at most a
    full turn). The reward is the coverage gained over the decision;
    ``info["atomic_steps"]`` is what it cost."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.action_space = spaces.Dict(
            {
                "option": spaces.Discrete(2),
                "goal": spaces.Box(-1.0, 1.0, (2,), np.float32),
                "angle": spaces.Box(-2 * math.pi, 2 * math.pi, (1,), np.float32),
            }
        )

    def step(self, action):
        try:
            option = int(action["option"])
            goal = [float(v) for v in np.asarray(action.get("goal", (0.0, 0.0))).reshape(-1)]
            angle = float(np.asarray(action.get("angle", (0.0,))).reshape(-1)[0])
        except (KeyError, TypeError, IndexError) as e:
            raise ValueError(
                f"action {action!r}: expected {{'option': 0 or 1, 'goal': [row, col], 'angle': [radians]}}"
            ) from e
        if len(goal) != 2:
            raise ValueError(f"goal {goal}: two values, map rows and columns in [-1, 1]")
        s = self._env.macro_step(option, goal, angle)
        info = self._info(s)
        info["atomic_steps"] = s["atomic_steps"]
        info["status"] = s["status"]
        return self._observe(), s["reward"], s["terminated"], s["truncated"], info
