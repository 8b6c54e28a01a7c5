#!/usr/bin/env python3
"""Env-steps per second from Python with random valid actions, for the README's table.

    python scripts/python_throughput.py [--map 2s3z] [--steps 200000] [--rounds 3]

Loops, each on its own for --steps env steps (a VecEnv step of E environments counts E), in
alternated rounds so that the machine's drift falls on all of them alike:

- ``smac-v1``: SMACEnv with SMAC's README loop (one ``get_avail_agent_actions`` and one
  random choice per agent per step, in Python);
- ``smac-v1-numpy``: SMACEnv, the masks fetched once per step and the actions drawn for all
  agents by NumPy;
- ``env``: the bindings' ``Env`` with NumPy's draws (what a wrapper of one env costs);
- ``pettingzoo``: the ParallelEnv, ``action_space(a).sample(mask)`` per agent;
- ``vec-E``: ``VecEnv`` of E environments on all cores, NumPy's draws over the batch.

``--smaclite`` adds SMAClite (uoe-agents/smaclite, not on PyPI: ``pip install`` a checkout
into this Python; its Rtree needs Debian's libspatialindex) with ``smac-v1-numpy``'s loop on
its Gymnasium env, the NumPy port of RVO2 (its default).
"""

import argparse
import json
import time

import numpy as np
import so2_madt
from so2_madt.smac import SMACEnv


def draw(rng, masks):
    return (rng.random(masks.shape) * masks).argmax(-1).astype(np.uint32)


def smac_v1(map_name, steps, rng):
    env = SMACEnv(map_name=map_name, seed=0)
    n = env.get_env_info()["n_agents"]
    env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        actions = []
        for agent_id in range(n):
            avail = env.get_avail_agent_actions(agent_id)
            actions.append(rng.choice(np.nonzero(avail)[0]))
        _, terminated, _ = env.step(actions)
        if terminated:
            env.reset()
    return time.perf_counter() - start


def smac_v1_numpy(map_name, steps, rng):
    env = SMACEnv(map_name=map_name, seed=0)
    env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        masks = np.asarray(env.get_avail_actions())
        _, terminated, _ = env.step(draw(rng, masks))
        if terminated:
            env.reset()
    return time.perf_counter() - start


def core_env(map_name, steps, rng):
    env = so2_madt.Env(f"smac:{map_name}", seed=0)
    env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        _, terminated, truncated = env.step(draw(rng, env.avail()))
        if terminated or truncated:
            env.reset()
    return time.perf_counter() - start


def pettingzoo(map_name, steps, rng):
    env = so2_madt.smac.parallel_env(map_name, seed=0)
    _, infos = env.reset(seed=0)
    for a in env.possible_agents:
        env.action_space(a).seed(int(rng.integers(1 << 31)))
    start = time.perf_counter()
    for _ in range(steps):
        actions = {
            a: env.action_space(a).sample(infos[a]["action_mask"]) for a in env.agents
        }
        _, _, _, _, infos = env.step(actions)
        if not env.agents:
            _, infos = env.reset()
    return time.perf_counter() - start


def vec_env(num_envs):
    def run(map_name, steps, rng):
        env = so2_madt.VecEnv(f"smac:{map_name}", num_envs, seed=0)
        _, infos = env.reset()
        start = time.perf_counter()
        for _ in range(max(1, steps // num_envs)):
            _, _, _, _, infos = env.step(draw(rng, infos["action_mask"]))
        return time.perf_counter() - start

    run.per_step = num_envs
    return run


def smaclite_loop(map_name, steps, rng):
    import gymnasium as gym
    import smaclite  # noqa: F401  (registers the smaclite/ envs)

    env = gym.make(f"smaclite/{map_name}-v0")
    env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps):
        masks = np.asarray(env.unwrapped.get_avail_actions())
        _, _, terminated, truncated, _ = env.step(draw(rng, masks).tolist())
        if terminated or truncated:
            env.reset()
    return time.perf_counter() - start


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--map", default="2s3z")
    p.add_argument("--steps", type=int, default=200_000)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--envs", default="8,64,256", help="VecEnv sizes")
    p.add_argument("--smaclite", action="store_true", help="add SMAClite's row")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    loops = {
        "smac-v1": (
            smac_v1,
            args.steps // 10,
        ),  # about 10x slower: fewer steps, same rate
        "smac-v1-numpy": (smac_v1_numpy, args.steps),
        "env": (core_env, args.steps),
        "pettingzoo": (pettingzoo, args.steps // 4),
    }
    for e in map(int, args.envs.split(",")):
        loops[f"vec-{e}"] = (vec_env(e), args.steps * 4)
    if args.smaclite:
        loops["smaclite"] = (smaclite_loop, max(1, args.steps // 500))
    rates = {name: [] for name in loops}
    for r in range(args.rounds):
        for name, (loop, steps) in loops.items():
            rng = np.random.default_rng(r)
            elapsed = loop(args.map, steps, rng)  # timed after its set-up
            per = getattr(loop, "per_step", 1)
            rates[name].append(steps // per * per / elapsed)
    if args.json:
        print(json.dumps({"map": args.map, "env_steps_per_s": rates}))
        return
    print(f"smac:{args.map}, {args.rounds} rounds, env-steps/s")
    for name, r in rates.items():
        print(f"{name:>14}: " + ", ".join(f"{x:,.0f}" for x in r))


if __name__ == "__main__":
    main()
