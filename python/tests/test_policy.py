"""A saved Decision Transformer acts from Python as it acts in the CLI."""

import json

import numpy as np
import pytest
from conftest import REPO

import so2_madt


@pytest.fixture(scope="module")
def checkpoint(cli, tmp_path_factory):
    root = tmp_path_factory.mktemp("policy")
    data, run = root / "data", root / "pretrain"
    cli(
        "collect",
        "--env",
        "smac:3m",
        "--episodes",
        "12",
        "--envs",
        "2",
        "--seed",
        "1",
        "--out",
        str(data),
    )
    cli(
        "pretrain",
        "--config",
        str(REPO / "configs" / "pretrain-2s3z.toml"),
        "--set",
        f'dataset="{data}"',
        "--set",
        f'out="{run}"',
        "--set",
        "train.epochs=1",
    )
    return run / "checkpoint"


def test_it_plays_the_episodes_collect_records_with_it(cli, checkpoint, tmp_path):
    # `collect --policy checkpoint:DIR --envs 1 --seed 5` acts in episodes derive_seed(5, 0, k)
    # with the policy seeded 5 (greedy, as pre-training's conditioning says): Policy.load
    # (seed=5) on Env(seed=5) must choose the same actions, step by step.
    c = json.loads((checkpoint / "conditioning.json").read_text())
    assert c["sample"] is False
    out = tmp_path / "dt"
    cli(
        "collect",
        "--env",
        "smac:3m",
        "--policy",
        f"checkpoint:{checkpoint}",
        "--episodes",
        "3",
        "--envs",
        "1",
        "--seed",
        "5",
        "--out",
        str(out),
    )
    data = so2_madt.datasets.load(out)
    policy = so2_madt.Policy.load(checkpoint, seed=5)
    assert policy.env_id == "smac:3m" and policy.conditioning["sample"] is False
    env = so2_madt.Env("smac:3m", seed=5)
    starts = data["episode_starts"]
    for e in range(len(starts) - 1):
        env.reset()
        policy.begin_episode()
        reward, costs = 0.0, None
        for t in range(starts[e], starts[e + 1]):
            actions = policy.act(env.obs(), env.avail(), reward, costs)
            assert actions.dtype == np.uint32
            assert np.array_equal(actions, data["actions"][t]), (e, t)
            reward, _, _ = env.step(actions)
            costs = env.violations()


def test_batches_overrides_and_errors(checkpoint, tmp_path):
    policy = so2_madt.Policy.load(
        checkpoint, num_envs=3, seed=0, target_return=12.5, budgets={"unit_lost": 1.0}, sample=False
    )
    c = policy.conditioning
    assert c["target_return"] == 12.5 and c["budgets"]["unit_lost"] == 1.0
    assert c["sample"] is False and len(c["budgets"]) == 4
    batch = so2_madt.VecEnv("smac:3m", 3, seed=2)
    obs, infos = batch.reset()
    for row in range(3):
        policy.begin_episode(row)
    rewards, costs = None, None
    for _ in range(10):
        actions = policy.act_batch(obs, infos["action_mask"], rewards, costs)
        assert actions.shape == (3, 3)
        obs, rewards, terminated, truncated, infos = batch.step(actions)
        costs = infos["costs"]
        for row in np.nonzero(terminated | truncated)[0]:
            policy.begin_episode(int(row))

    # Sampling: the same seed draws the same actions, another seed others.
    def sampled(seed):
        p = so2_madt.Policy.load(checkpoint, seed=seed, sample=True)
        env = so2_madt.Env("smac:3m", seed=1)
        env.reset()
        p.begin_episode()
        chosen, reward, costs = [], None, None
        for _ in range(15):
            a = p.act(env.obs(), env.avail(), reward, costs)
            chosen.append(a.tolist())
            reward, terminated, truncated = env.step(a)
            costs = env.violations()
            if terminated or truncated:
                break
        return chosen

    assert sampled(3) == sampled(3)
    assert sampled(3) != sampled(4)
    with pytest.raises(IndexError, match=r"rows \[3\]"):
        policy.act(obs[0], infos["action_mask"][0], row=3)
    with pytest.raises(ValueError, match="action_mask"):
        policy.act(obs[0])
    # Past an episode's first step the reward and costs are needed: the budgets count down.
    with pytest.raises(ValueError, match="past its episode's first step"):
        policy.act(obs[0], infos["action_mask"][0], row=0)
    with pytest.raises(so2_madt.CheckpointError, match="fuel"):
        so2_madt.Policy.load(checkpoint, budgets={"fuel": 1.0})
    with pytest.raises(so2_madt.CheckpointError):
        so2_madt.Policy.load(checkpoint, env_id="smac:8m")
    # An altered checkpoint is refused by name.
    copy = tmp_path / "altered"
    copy.mkdir()
    for f in checkpoint.iterdir():
        (copy / f.name).write_bytes(f.read_bytes())
    altered = json.loads((copy / "conditioning.json").read_text())
    altered["target_return"] += 1.0
    (copy / "conditioning.json").write_text(json.dumps(altered))
    with pytest.raises(so2_madt.CheckpointError, match="conditioning.json"):
        so2_madt.Policy.load(copy)
