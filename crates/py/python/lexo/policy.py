"""Policies acting on the single environments: trained checkpoints and
the scripted frontier agent."""

from __future__ import annotations

import json
from pathlib import Path

from . import _lexo


class Policy:
    """A trained checkpoint of ``cargo xtask train`` (its run folder or its
    ``checkpoint.safetensors``), acting as in ``cargo xtask eval``: the
    option kept or chosen anew at every decision, the macro-actions and
    goal snapping it was trained with, terminations and intra-option
    actions sampled from ``seed`` (their means with ``deterministic``).
    Or, with ``method="frontier"`` (or ``"frontier-nosweep"``), the
    scripted frontier agent: each decision navigates to the nearest
    reachable frontier and turns on arrival, as in ``cargo xtask eval
    --method frontier``; ``info["stopped"]`` says when no reachable
    frontier is left.

    ``env.unwrapped.policy_step(policy)`` runs one of its decisions on an
    environment; build the environment with ``env_config=policy.env_config``
    to act in the environment the policy was trained in, and call
    :meth:`reset` at the start of every episode.
    """

    def __init__(
        self,
        checkpoint: str | Path | None = None,
        *,
        method: str | None = None,
        seed: int = 0,
        deterministic: bool = False,
    ):
        if checkpoint is not None:
            p = Path(checkpoint)
            if p.is_dir():
                p = p / "checkpoint.safetensors"
            checkpoint = str(p)
        self._policy = _lexo.Policy(checkpoint, method, seed, deterministic)

    @property
    def method(self) -> str:
        """The method: ``full``, ``disabled``, ``arbitrary`` or ``atomic``
        for a checkpoint, ``frontier`` or ``frontier-nosweep``."""
        return self._policy.method

    @property
    def env_config(self) -> dict:
        """The environment it was trained in (the ``[env]`` table of
        ``configs/train.toml``), for ``gymnasium.make(..., env_config=...)``."""
        return json.loads(self._policy.env_json())

    def reset(self, info: dict | None = None, *, seed: int = 0) -> None:
        """Starts a new episode of the policy: no option under way, and its
        sampling stream. Given the ``info`` of an environment's reset to a
        start index (``options={"start": k}``), the stream is the one
        ``cargo xtask eval --seed SEED`` gives the policy in that episode,
        so the episode runs as in the evaluation; otherwise it is drawn
        from ``seed``."""
        if info is not None and "start" in info:
            self._policy.reset_for(int(info["seed"]), int(info["start"]), str(info["scene"]))
        else:
            self._policy.reset(seed)
