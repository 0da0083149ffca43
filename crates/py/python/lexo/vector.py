"""The vector environment: ``N`` atomic exploration environments stepped in
parallel on Rust threads, with the GIL released."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from . import _lexo
from .envs import _data_dir, _env_json, _options, observation_space


class ExploreVectorEnv(VectorEnv):
    """``num_envs`` copies of :class:`lexo.ExploreEnv` in one Rust object.

    Every step writes the observations of all environments into one set of
    batch arrays, in parallel, and returns them. With ``copy=False`` (the
    default) those arrays are returned as they are, and the next step
    overwrites them: copy what you keep. ``copy=True`` returns copies.

    Autoreset is gymnasium's next-step mode: the step after an episode ends
    resets that environment, ignores its action and returns reward 0.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}

    def __init__(
        self,
        num_envs: int = 8,
        dataset: str = "procgen-small",
        split: str = "train",
        max_steps: int = 1000,
        rgb: bool = False,
        map_pool: int = 4,
        env_config: dict | None = None,
        threads: int = 0,
        copy: bool = False,
    ):
        self._env = _lexo.VecEnv(
            num_envs,
            dataset,
            split,
            max_steps,
            _env_json(env_config),
            rgb,
            map_pool,
            _data_dir(),
            threads,
        )
        self.num_envs = num_envs
        self.copy = copy
        self.single_observation_space = observation_space(self._env.spec())
        self.single_action_space = spaces.Discrete(3)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        n = num_envs
        self._obs = {
            k: np.zeros((n, *v.shape), v.dtype) for k, v in self.single_observation_space.items()
        }
        self._reward = np.zeros(n, np.float64)
        self._terminated = np.zeros(n, np.bool_)
        self._truncated = np.zeros(n, np.bool_)
        self._coverage = np.zeros(n, np.float64)
        self._steps = np.zeros(n, np.int64)
        self._was_reset = np.zeros(n, np.bool_)
        self._mask = np.ones(n, np.bool_)

    @property
    def scenes(self) -> list[str]:
        """The scenes episodes are drawn from."""
        return self._env.scene_names()

    def _out(self):
        o = self._obs
        if self.copy:
            return {k: v.copy() for k, v in o.items()}
        return o

    def _infos(self) -> dict:
        cov = self._coverage.copy()
        steps = self._steps.copy()
        reset = self._was_reset.copy()
        m = self._mask
        return {
            "coverage": cov,
            "_coverage": m.copy(),
            "steps": steps,
            "_steps": m.copy(),
            "reset": reset,
            "_reset": m.copy(),
        }

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        """Resets every environment. ``seed`` as an int seeds environment
        ``i`` with ``seed + i``; a list gives each its own. ``options``
        (``scene``, ``start``) apply to all."""
        super().reset(seed=seed)
        n = self.num_envs
        if seed is None:
            seeds = [int(s) for s in self.np_random.integers(0, 2**63, size=n)]
        elif isinstance(seed, int):
            seeds = [seed + i for i in range(n)]
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise ValueError(f"{len(seeds)} seeds for {n} environments")
        scene, start = _options(options)
        o = self._obs
        self._env.reset(
            seeds,
            o["depth"],
            o.get("rgb"),
            o["map"],
            o["pose"],
            o["heading"],
            self._coverage,
            scene=scene,
            start=start,
        )
        self._steps[:] = 0
        self._was_reset[:] = True
        return self._out(), self._infos()

    def step(self, actions):
        a = np.ascontiguousarray(actions, dtype=np.int64).reshape(-1)
        if a.shape != (self.num_envs,):
            raise ValueError(f"{a.size} actions for {self.num_envs} environments")
        o = self._obs
        self._env.step(
            a,
            o["depth"],
            o.get("rgb"),
            o["map"],
            o["pose"],
            o["heading"],
            self._reward,
            self._terminated,
            self._truncated,
            self._coverage,
            self._steps,
            self._was_reset,
        )
        return (
            self._out(),
            self._reward.copy(),
            self._terminated.copy(),
            self._truncated.copy(),
            self._infos(),
        )

    def episodes(self) -> list[tuple[str, int, int]]:
        """The current episode of each environment: (scene, start, seed)."""
        return self._env.episodes()
