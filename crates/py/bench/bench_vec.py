"""Steps per second of the Python vector env, against the same loop in Rust
and against gymnasium's own vector envs over the single env.

    python crates/py/bench/bench_vec.py [--envs 8] [--steps 1000] [--repeats 3]

All runs use one configuration (procgen-small train, the default sensors:
128 x 128 depth every step, no RGB, map pooled to 128), uniformly random
atomic actions and next-step autoreset, one after the other in one session.
Prints a markdown table: the median of the repeats, min and max.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium
import numpy as np

import lexo


def time_vector(env, steps: int, seed: int) -> float:
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    acts = rng.integers(0, 3, size=(steps, env.num_envs))
    t = time.perf_counter()
    for a in acts:
        env.step(a)
    return env.num_envs * steps / (time.perf_counter() - t)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--steps", type=int, default=1000, help="vector steps per repeat")
    p.add_argument("--repeats", type=int, default=3)
    a = p.parse_args()
    n = a.envs
    rows: dict[str, list[float]] = {}

    def add(name, sps):
        rows.setdefault(name, []).append(sps)

    venv = lexo.ExploreVectorEnv(num_envs=n)
    venv.reset(seed=0)
    sync = gymnasium.vector.SyncVectorEnv([lambda: lexo.ExploreEnv() for _ in range(n)])
    asyn = gymnasium.vector.AsyncVectorEnv([lambda: lexo.ExploreEnv() for _ in range(n)])
    for r in range(a.repeats):
        secs, env_steps = venv._env.rust_loop(a.steps, r)
        add("Rust loop (same Rust objects, no Python per step)", env_steps / secs)
        add("lexo.ExploreVectorEnv (Rust threads, GIL released)", time_vector(venv, a.steps, r))
        add("gymnasium SyncVectorEnv over lexo.ExploreEnv", time_vector(sync, a.steps // 4, r))
        add(
            f"gymnasium AsyncVectorEnv over lexo.ExploreEnv ({n} processes)",
            time_vector(asyn, a.steps // 4, r),
        )
    asyn.close()
    print(f"{n} envs, {a.steps} vector steps a repeat ({a.steps // 4} for gymnasium's), {a.repeats} repeats\n")
    print("| loop | steps/s median | min | max |")
    print("|---|---|---|---|")
    for name, v in rows.items():
        print(f"| {name} | {statistics.median(v):.0f} | {min(v):.0f} | {max(v):.0f} |")


if __name__ == "__main__":
    main()
