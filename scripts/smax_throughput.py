#!/usr/bin/env python3
"""JaxMARL's SMAX beside scripts/python_throughput.py: env-steps per second on the CPU with
random valid actions, one Python call per step (jitted: the masks, the draws and the step in
one XLA program), for one env and for vmapped batches.

    pip install jaxmarl==0.2.0   # in a virtual environment of its own
    python scripts/smax_throughput.py [--map 2s3z] [--steps 20000] [--envs 8,64,256]

Timed after compilation (a warm-up call per shape). SMAX's `HeuristicEnemySMAX` is JaxMARL's
SMAC-like env; its dynamics and observations are its own, not SMAC's.
"""

import argparse
import json
import time


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--map", default="2s3z")
    p.add_argument("--steps", type=int, default=20_000)
    p.add_argument("--envs", default="8,64,256")
    p.add_argument("--rounds", type=int, default=1)
    args = p.parse_args()

    import jax
    import jax.numpy as jnp
    from jaxmarl import make
    from jaxmarl.environments.smax import map_name_to_scenario

    env = make("HeuristicEnemySMAX", scenario=map_name_to_scenario(args.map))
    agents = env.agents

    def act_and_step(key, state):
        # Called with one key per env; the next step's key comes back out, so that no
        # random-key work runs outside the jitted program.
        key, next_key = jax.random.split(key)
        avail = env.get_avail_actions(state)
        keys = jax.random.split(key, len(agents) + 1)
        actions = {
            a: jax.random.categorical(k, jnp.where(avail[a] > 0, 0.0, -jnp.inf))
            for a, k in zip(agents, keys[1:])
        }
        _, state, _, _, _ = env.step(keys[0], state, actions)
        return next_key, state

    def make_loop(n):
        if n == 1:
            step = jax.jit(act_and_step)
            state = env.reset(jax.random.PRNGKey(0))[1]
        else:
            step = jax.jit(jax.vmap(act_and_step))
            state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), n))[1]
        key = jax.random.PRNGKey(1)
        key = jax.random.split(key, n) if n > 1 else key
        key, state = jax.block_until_ready(step(key, state))  # compiles

        def run(steps):
            nonlocal state, key
            for _ in range(max(1, steps // n)):
                key, state = step(key, state)
            jax.block_until_ready(state)
            return max(1, steps // n) * n

        return run

    sizes = [1] + [int(e) for e in args.envs.split(",")]
    loops = {("smax" if n == 1 else f"smax-vec-{n}"): make_loop(n) for n in sizes}
    rates = {name: [] for name in loops}
    for _ in range(args.rounds):
        for name, run in loops.items():
            start = time.perf_counter()
            done = run(args.steps if name == "smax" else args.steps * 4)
            rates[name].append(done / (time.perf_counter() - start))
    print(
        json.dumps({"map": args.map, "jax": jax.__version__, "env_steps_per_s": rates})
    )


if __name__ == "__main__":
    main()
