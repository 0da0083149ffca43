"""lexo: learned exploration of indoor 3D scenes on a CPU.

Gymnasium environments over lexo's Rust simulator, map and planner:

- ``lexo/Explore-v0``: atomic actions (forward, left, right); the
  observation holds depth, optionally RGB, the five map layers, the pose
  and the heading; the reward is the coverage gained.
- ``lexo/ExploreMacro-v0``: the paper's action space, a navigation goal
  on the map or a look-around angle, run by the Rust planner and
  macro-actions.

``gymnasium.make_vec("lexo/Explore-v0", num_envs=8,
vectorization_mode="vector_entry_point")`` steps the environments on Rust
threads. :func:`evaluate` runs the evaluation protocol of
``cargo xtask eval``; :class:`Policy` loads a trained checkpoint to act
on an environment (``env.unwrapped.policy_step(policy)``).
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import gymnasium

from . import _lexo
from .envs import ExploreEnv, ExploreMacroEnv
from .policy import Policy
from .vector import ExploreVectorEnv

__all__ = [
    "ExploreEnv",
    "ExploreMacroEnv",
    "ExploreVectorEnv",
    "Policy",
    "evaluate",
    "scene_ids",
    "data_dir",
    "BUILTIN_DATASETS",
]

BUILTIN_DATASETS = tuple(_lexo.BUILTIN_DATASETS)


def data_dir() -> Path:
    """The scenes bundled with the package (``floorplans``, ``meshes``)."""
    return Path(str(resources.files("lexo"))) / "data"


def scene_ids(dataset: str = "procgen-small", split: str = "train") -> list[str]:
    """The scene ids of a dataset split: a built-in dataset, a manifest
    ``.json`` or a folder of scene files."""
    return _lexo.scene_ids(dataset, split, str(data_dir()))


def evaluate(
    method: str | None = None,
    *,
    checkpoint: str | Path | None = None,
    dataset: str | Path = "procgen-small",
    split: str = "test",
    episodes_per_scene: int | None = None,
    steps: int = 1000,
    seed: int = 0,
    label: str | None = None,
    out: str | Path | None = None,
    episodes: str | Path | None = None,
    up: str | None = None,
) -> dict:
    """The evaluation protocol of ``cargo xtask eval``: the same episodes
    (start poses drawn with ``seed``, ``episodes_per_scene`` per scene,
    default 5) and the same ``results.json``.

    With ``episodes``, a Habitat PointNav episode file (``.json.gz``), the
    starts are the file's, in the scenes it names under the folder
    ``dataset`` (as ``cargo xtask eval --scenes DIR --episodes FILE``);
    ``episodes_per_scene`` then caps the starts per scene, and ``up``
    (``"y"`` or ``"z"``) overrides the up axis Habitat's configs give.

    Give a scripted ``method`` (``frontier``, ``frontier-nosweep``) or the
    ``checkpoint`` of a trained policy (its folder or its
    ``checkpoint.safetensors``). With ``out``, ``results.json`` and
    ``episodes/`` are written there too. Returns the results as a dict.
    """
    if checkpoint is not None:
        p = Path(checkpoint)
        if p.is_dir():
            p = p / "checkpoint.safetensors"
        checkpoint = str(p)
    text = _lexo.evaluate(
        str(dataset),
        split,
        str(data_dir()),
        method=method,
        checkpoint=checkpoint,
        episodes_per_scene=episodes_per_scene,
        steps=steps,
        seed=seed,
        label=label,
        out=None if out is None else str(out),
        episodes=None if episodes is None else str(episodes),
        up=up,
    )
    return json.loads(text)


gymnasium.register(
    id="lexo/Explore-v0",
    entry_point="lexo.envs:ExploreEnv",
    vector_entry_point="lexo.vector:ExploreVectorEnv",
)
gymnasium.register(
    id="lexo/ExploreMacro-v0",
    entry_point="lexo.envs:ExploreMacroEnv",
)
