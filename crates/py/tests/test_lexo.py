"""The Python package against its contract: gymnasium's checker, seeded
reproducibility against the Rust environment, the vector env against single
envs, autoreset, bad input, the evaluation protocol, and a short policy
gradient loop end to end."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import lexo
from lexo import _lexo

SMALL = dict(max_steps=60)


def rollout(env, seed, actions, options=None):
    obs, info = env.reset(seed=seed, options=options)
    out = [(obs, 0.0, info)]
    for a in actions:
        obs, r, te, tr, info = env.step(a)
        out.append((obs, r, info))
        if te or tr:
            break
    return out


def same_obs(a, b):
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("env_id", ["lexo/Explore-v0", "lexo/ExploreMacro-v0"])
def test_gymnasium_env_checker_passes(env_id):
    env = gymnasium.make(env_id, **SMALL)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped)
    env.close()


def test_rgb_observation_is_declared_and_filled():
    env = gymnasium.make("lexo/Explore-v0", rgb=True, **SMALL)
    obs, _ = env.reset(seed=3)
    assert obs["rgb"].shape == (128, 128, 3) and obs["rgb"].dtype == np.uint8
    assert env.observation_space.contains(obs)
    assert obs["rgb"].std() > 0, "a rendered image, not a blank one"


def test_same_seed_same_trajectory_as_the_rust_environment():
    rng = np.random.default_rng(0)
    actions = [int(a) for a in rng.choice(3, size=50, p=[0.6, 0.2, 0.2])]
    env = gymnasium.make("lexo/Explore-v0", **SMALL)
    scene = env.unwrapped.scenes[3]
    run = rollout(env, 7, actions, {"scene": scene, "start": 2})
    again = rollout(env, 7, actions, {"scene": scene, "start": 2})
    assert all(same_obs(a[0], b[0]) and a[1] == b[1] for a, b in zip(run, again))
    ref = _lexo.rust_rollout(
        "procgen-small", "train", str(lexo.data_dir()), 7, scene, 2, actions, max_steps=60
    )
    assert len(ref) == len(run) - 1
    for (obs, _, info), (cov, x, z, yaw) in zip(run[1:], ref):
        assert info["coverage"] == cov
        assert np.array_equal(obs["pose"], np.array([x, z, yaw], np.float32))
    # Another seed is another episode.
    other = rollout(env, 8, actions[:5], {"scene": scene, "start": 2})
    assert not np.array_equal(other[0][0]["pose"], run[0][0]["pose"])


def test_start_pose_matches_the_evaluation_protocol():
    res = lexo.evaluate("frontier", dataset="procgen-small", split="test",
                        episodes_per_scene=3, steps=5, seed=11)
    env = lexo.ExploreEnv(dataset="procgen-small", split="test", max_steps=5)
    for ep in res["episodes"][:4]:
        obs, info = env.reset(seed=11, options={"scene": ep["scene"], "start": ep["index"]})
        s = ep["start"]
        assert np.allclose(obs["pose"], [s["x"], s["z"], s["yaw"]], atol=1e-6)
        assert (info["scene"], info["start"]) == (ep["scene"], ep["index"])


def test_vector_env_equals_single_envs_step_for_step_through_autoreset():
    n, steps = 3, 25
    venv = gymnasium.make_vec(
        "lexo/Explore-v0", num_envs=n, vectorization_mode="vector_entry_point", max_steps=10
    )
    assert venv.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP
    singles = [lexo.ExploreEnv(max_steps=10) for _ in range(n)]
    rng = np.random.default_rng(1)
    acts = rng.integers(0, 3, size=(steps, n))
    vo, _ = venv.reset(seed=100)
    so = [e.reset(seed=100 + i)[0] for i, e in enumerate(singles)]
    done = [False] * n
    resets = 0
    for t in range(steps):
        vo, vr, vte, vtr, vinfo = venv.step(acts[t])
        for i, e in enumerate(singles):
            if done[i]:
                # Next-step autoreset: action ignored, reward 0, and the
                # new episode is one a single env reproduces from its
                # (scene, start, seed).
                assert vinfo["reset"][i] and vr[i] == 0.0 and not (vte[i] or vtr[i])
                scene, start, seed = venv.unwrapped.episodes()[i]
                o, _ = e.reset(seed=seed, options={"scene": scene, "start": start})
                resets += 1
                done[i] = False
            else:
                o, r, te, tr, _ = e.step(int(acts[t, i]))
                assert vr[i] == r and vte[i] == te and vtr[i] == tr
                done[i] = te or tr
            assert all(np.array_equal(vo[k][i], o[k]) for k in o), (t, i)
    assert resets >= n, "every environment went through an autoreset"
    assert venv.observation_space.contains(vo)


def test_autoreset_starts_a_new_episode_with_zero_reward():
    venv = lexo.ExploreVectorEnv(num_envs=2, max_steps=4)
    venv.reset(seed=5)
    first = [e for e in venv.episodes()]
    for _ in range(4):
        _, r, te, tr, info = venv.step(np.zeros(2, np.int64))
    assert tr.all()
    _, r, te, tr, info = venv.step(np.zeros(2, np.int64))
    assert (r == 0).all() and not tr.any() and info["reset"].all()
    assert (info["steps"] == 0).all()
    assert venv.episodes() != first, "new episodes drawn from the stream"
    _, r, _, _, info = venv.step(np.zeros(2, np.int64))
    assert (info["steps"] == 1).all() and not info["reset"].any()


def test_vector_observations_are_the_batch_buffer_unless_copy():
    venv = lexo.ExploreVectorEnv(num_envs=2, max_steps=10)
    a, _ = venv.reset(seed=0)
    b, *_ = venv.step(np.zeros(2, np.int64))
    assert a["depth"] is b["depth"], "no copy per step beyond the batch buffer"
    venv = lexo.ExploreVectorEnv(num_envs=2, max_steps=10, copy=True)
    a, _ = venv.reset(seed=0)
    b, *_ = venv.step(np.zeros(2, np.int64))
    assert a["depth"] is not b["depth"]


def test_macro_env_spends_atomic_steps_and_reports_them():
    env = lexo.ExploreMacroEnv(max_steps=200)
    env.reset(seed=2)
    total = 0
    for option in [1, 0, 0, 1]:
        action = {
            "option": option,
            "goal": np.array([0.4, -0.4], np.float32),
            "angle": np.array([np.pi], np.float32),
        }
        _, r, _, tr, info = env.step(action)
        assert info["atomic_steps"] >= 1 and r >= 0
        total += info["atomic_steps"]
        assert info["steps"] == total
        if tr:
            break
    assert info["coverage"] > 0.05


def test_bad_input_raises_python_exceptions_with_the_cli_messages():
    with pytest.raises(ValueError, match="unknown split"):
        lexo.ExploreEnv(split="tset")
    with pytest.raises(ValueError, match="not a built-in dataset"):
        lexo.ExploreEnv(dataset="no-such-dataset")
    with pytest.raises(ValueError, match="env.sensor.hfov_deg"):
        lexo.ExploreEnv(env_config={"sensor": {"hfov_deg": 0.0}})
    with pytest.raises(ValueError, match="env_config"):
        lexo.ExploreEnv(env_config={"no_such_field": 1})
    with pytest.raises(ValueError, match="map_pool"):
        lexo.ExploreEnv(map_pool=3)
    env = lexo.ExploreEnv(**SMALL)
    with pytest.raises(ValueError, match="reset"):
        env.step(0)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action 7"):
        env.step(7)
    with pytest.raises(ValueError, match="not among"):
        env.reset(options={"scene": "nowhere"})
    with pytest.raises(ValueError, match="unknown keys"):
        env.reset(options={"scen": "x"})
    with pytest.raises(ValueError, match="start"):
        env.reset(options={"start": "far"})
    m = lexo.ExploreMacroEnv(**SMALL)
    m.reset(seed=0)
    with pytest.raises(ValueError, match="goal"):
        m.step({"option": 0, "goal": np.array([3.0, 0.0])})
    with pytest.raises(ValueError, match="option 4"):
        m.step({"option": 4})
    with pytest.raises(FileNotFoundError, match="missing.safetensors"):
        lexo.evaluate(checkpoint="/nonexistent/missing.safetensors")
    with pytest.raises(ValueError):
        lexo.evaluate("no-such-method")


def test_scene_files_load_from_a_folder(tmp_path):
    src = lexo.data_dir() / "scenes" / "ros"
    files = sorted(p for p in src.iterdir() if p.suffix in (".yaml", ".pgm", ".png"))
    assert files, "bundled ROS maps"
    for p in files:
        (tmp_path / p.name).write_bytes(p.read_bytes())
    env = lexo.ExploreEnv(dataset=str(tmp_path), split="all", max_steps=20)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    # A yaml whose image is missing names the file.
    for p in tmp_path.iterdir():
        if p.suffix != ".yaml":
            p.unlink()
    with pytest.raises((FileNotFoundError, ValueError), match=r"\.(pgm|png)"):
        lexo.ExploreEnv(dataset=str(tmp_path), split="all")


def test_evaluate_writes_what_the_command_line_writes(tmp_path):
    res = lexo.evaluate("frontier", dataset="floorplans", split="test",
                        episodes_per_scene=1, steps=30, seed=0, out=tmp_path)
    on_disk = json.loads((tmp_path / "results.json").read_text())
    assert on_disk == res
    assert res["method"] == "frontier" and res["split"] == "test"
    assert len(list((tmp_path / "episodes").iterdir())) == len(res["episodes"])
    assert all(len(e["coverage"]) == 30 for e in res["episodes"])


def test_evaluate_runs_a_habitat_episode_file(tmp_path):
    import gzip
    import math

    seeded = lexo.evaluate("frontier", dataset="meshes", split="test",
                           episodes_per_scene=1, steps=1)
    start = next(e["start"] for e in seeded["episodes"] if e["scene"] == "habitat-stage-floor1")
    half = start["yaw"] / 2
    ep = {"episode_id": "7", "scene_id": "data/scene_datasets/meshes/stage_floor1.glb",
          "start_position": [start["x"], 0.0, start["z"]],
          "start_rotation": [0.0, math.sin(half), 0.0, math.cos(half)]}
    file = tmp_path / "val.json.gz"
    file.write_bytes(gzip.compress(json.dumps({"episodes": [ep, ep]}).encode()))
    res = lexo.evaluate("frontier", dataset=lexo.data_dir() / "scenes", episodes=file, steps=30)
    assert res["dataset"] == "scenes-val"
    assert [(e["scene"], e["index"]) for e in res["episodes"]] == [("stage_floor1", 0),
                                                                   ("stage_floor1", 1)]
    got = res["episodes"][0]["start"]
    assert abs(got["x"] - start["x"]) < 1e-6 and abs(got["z"] - start["z"]) < 1e-6
    assert abs(math.remainder(got["yaw"] - start["yaw"], math.tau)) < 1e-5
    assert res["episodes"][0]["coverage"] == res["episodes"][1]["coverage"]
    capped = lexo.evaluate("frontier", dataset=lexo.data_dir() / "scenes", episodes=file, steps=5,
                           episodes_per_scene=1)
    assert len(capped["episodes"]) == 1
    missing = tmp_path / "missing.json"
    missing.write_text(json.dumps({"episodes": [dict(ep, scene_id="gibson/Nowhere.glb")]}))
    with pytest.raises(ValueError, match=r"episodes\[0\]\.scene_id `gibson/Nowhere.glb`"):
        lexo.evaluate("frontier", dataset=lexo.data_dir() / "scenes", episodes=missing, steps=5)
    with pytest.raises(FileNotFoundError, match="nope.json.gz"):
        lexo.evaluate("frontier", dataset=lexo.data_dir() / "scenes", episodes=tmp_path / "nope.json.gz")


def test_a_policy_gradient_loop_runs_end_to_end_on_the_vector_env():
    """A numpy actor-critic with GAE over pooled map features: the API
    gives what PPO needs (batched observations, rewards, done flags and
    autoreset), and the loop learns something finite."""
    n, horizon, updates = 4, 16, 3
    venv = gymnasium.make_vec(
        "lexo/Explore-v0", num_envs=n, vectorization_mode="vector_entry_point", max_steps=40
    )
    rng = np.random.default_rng(0)

    def features(obs):
        m = obs["map"].reshape(n, 5, 8, 16, 8, 16).mean(axis=(3, 5)).reshape(n, -1)
        return np.concatenate([m, obs["heading"], np.ones((n, 1))], axis=1).astype(np.float64)

    obs, _ = venv.reset(seed=0)
    d = features(obs).shape[1]
    w_pi = np.zeros((d, 3))
    w_v = np.zeros(d)
    returns = []
    for _ in range(updates):
        feats, acts, rews, dones, vals, logps = [], [], [], [], [], []
        for _ in range(horizon):
            f = features(obs)
            logits = f @ w_pi
            p = np.exp(logits - logits.max(1, keepdims=True))
            p /= p.sum(1, keepdims=True)
            a = np.array([rng.choice(3, p=pi) for pi in p])
            obs, r, te, tr, info = venv.step(a)
            feats.append(f), acts.append(a), rews.append(r), vals.append(f @ w_v)
            dones.append(te | tr), logps.append(np.log(p[np.arange(n), a]))
        last = features(obs) @ w_v
        adv = np.zeros((horizon, n))
        gae = np.zeros(n)
        for t in reversed(range(horizon)):
            nxt = last if t == horizon - 1 else vals[t + 1]
            delta = rews[t] * 100 + 0.99 * nxt * (1 - dones[t]) - vals[t]
            gae = delta + 0.99 * 0.95 * (1 - dones[t]) * gae
            adv[t] = gae
        ret = adv + np.array(vals)
        for t in range(horizon):
            f, a = feats[t], acts[t]
            logits = f @ w_pi
            p = np.exp(logits - logits.max(1, keepdims=True))
            p /= p.sum(1, keepdims=True)
            g = -p
            g[np.arange(n), a] += 1
            w_pi += 1e-2 * f.T @ (g * adv[t][:, None]) / n
            w_v += 1e-2 * f.T @ (ret[t] - f @ w_v) / n
        returns.append(float(np.sum(rews)))
    assert np.isfinite(w_pi).all() and np.isfinite(w_v).all()
    assert np.abs(w_pi).sum() > 0, "the policy moved"
    assert sum(returns) > 0, "exploring earns coverage"


def test_the_example_in_docs_python_md_runs(monkeypatch, tmp_path):
    """docs/python.md's example, as written (the plot calls go to a stub
    when matplotlib is not installed)."""
    import re
    import sys
    import types
    from pathlib import Path

    doc = Path(__file__).resolve().parents[3] / "docs" / "python.md"
    code = re.search(r"```python\n(import gymnasium, lexo.*?)```", doc.read_text(), re.S).group(1)
    assert len(code.strip().splitlines()) <= 20
    if "matplotlib" not in sys.modules:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            plt = types.SimpleNamespace(**{k: (lambda *a, **kw: None) for k in
                                           ["plot", "xlabel", "ylabel", "title", "savefig"]})
            mpl = types.ModuleType("matplotlib")
            mpl.pyplot = plt
            monkeypatch.setitem(sys.modules, "matplotlib", mpl)
            monkeypatch.setitem(sys.modules, "matplotlib.pyplot", plt)
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(code, scope)
    assert scope["coverage"][-1] > 0.5 and scope["steps"][-1] <= 1000


def _child_explores(q):
    env = lexo.ExploreEnv(max_steps=5)
    env.reset(seed=1)
    _, r, *_ = env.step(0)
    q.put(float(r))


def test_a_forked_process_can_use_lexo_after_the_parent_did():
    """gymnasium's AsyncVectorEnv forks by default: lexo's Rust threads must
    not leave a child hanging (rayon's global pool is never started)."""
    import multiprocessing as mp

    venv = lexo.ExploreVectorEnv(num_envs=2, max_steps=5)
    venv.reset(seed=0)
    venv.step(np.zeros(2, np.int64))
    lexo.evaluate("frontier", dataset="procgen-small", split="test", episodes_per_scene=1, steps=3)
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_child_explores, args=(q,))
    p.start()
    p.join(timeout=120)
    alive = p.is_alive()
    if alive:
        p.kill()
    assert not alive, "the forked child hung"
    assert p.exitcode == 0 and q.get(timeout=5) >= 0.0


# A `full` policy of the tiny test network (no RGB), trained for 3 updates:
# `cargo xtask train --preset quick` with `TINY` of xtask/tests/common/mod.rs
# at `episodes = 2`.
TINY_FULL = Path(__file__).parent / "data" / "tiny-full.safetensors"


def test_a_checkpoint_acts_from_python_as_in_the_evaluation():
    res = lexo.evaluate(checkpoint=TINY_FULL, dataset="floorplans", split="test",
                        episodes_per_scene=1, steps=60, seed=3)
    policy = lexo.Policy(TINY_FULL)
    assert policy.method == "full"
    env = lexo.ExploreMacroEnv(dataset="floorplans", split="test", max_steps=60,
                               env_config=policy.env_config)
    for e in res["episodes"][:3]:
        obs, info = env.reset(seed=3, options={"scene": e["scene"], "start": e["index"]})
        policy.reset(info)
        steps, coverage, done = [], [], False
        while not done:
            obs, r, te, tr, info = env.policy_step(policy)
            assert env.observation_space.contains(obs)
            assert len(info["values"]) == 2 and info["choice"] in (0, 1)
            steps.append(info["steps"])
            coverage.append(info["coverage"])
            done = te or tr
        # The evaluation's episode, decision by decision: the same coverage
        # after each decision's steps.
        assert 0 < steps[-1] <= e["steps_taken"]
        want = [e["coverage"][s - 1] for s in steps if s > 0]
        got = [c for s, c in zip(steps, coverage) if s > 0]
        assert got == pytest.approx(want, abs=1e-6)
    # The same seeds, the same run.
    runs = []
    for _ in range(2):
        obs, info = env.reset(seed=5, options={"start": 0})
        policy.reset(info)
        trace = []
        while True:
            obs, r, te, tr, info = env.policy_step(policy)
            trace.append((info["steps"], info["coverage"], info["choice"]))
            if te or tr:
                break
        runs.append(trace)
    assert runs[0] == runs[1]
    if tr and not te:
        with pytest.raises(ValueError, match="reset"):
            env.policy_step(policy)
    with pytest.raises(FileNotFoundError, match="missing.safetensors"):
        lexo.Policy("/nonexistent/missing.safetensors")


def test_the_frontier_agent_acts_from_python_as_in_the_evaluation():
    for method in ("frontier", "frontier-nosweep"):
        res = lexo.evaluate(method, dataset="floorplans", split="test",
                            episodes_per_scene=1, steps=200, seed=1)
        policy = lexo.Policy(method=method)
        assert policy.method == method
        env = lexo.ExploreMacroEnv(dataset="floorplans", split="test", max_steps=200)
        for e in res["episodes"][:2]:
            obs, info = env.reset(seed=1, options={"scene": e["scene"], "start": e["index"]})
            policy.reset(info)
            steps, coverage = [], []
            while True:
                obs, r, te, tr, info = env.policy_step(policy)
                steps.append(info["steps"])
                coverage.append(info["coverage"])
                if te or tr or info["stopped"]:
                    break
            # (The evaluation goes on after `terminated`, until the budget or
            # the frontiers run out.)
            assert 0 < steps[-1] <= e["steps_taken"]
            if info["stopped"] or tr:
                assert steps[-1] == e["steps_taken"]
            want = [e["coverage"][s - 1] for s in steps if s > 0]
            got = [c for s, c in zip(steps, coverage) if s > 0]
            assert got == pytest.approx(want, abs=1e-6)
    with pytest.raises(ValueError, match="frontier-nosweep"):
        lexo.Policy(method="random")
