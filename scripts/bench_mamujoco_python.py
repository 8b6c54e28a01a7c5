"""Throughput of the Python reference, for comparison with `so2-madt bench env`: Gymnasium-
Robotics MaMuJoCo v1 (agent_obsk=1), one env, one thread, uniform random actions, auto-reset.
Run with the venv of scripts/gen-mamujoco-fixtures.sh:
    vendor/mamujoco-venv/bin/python scripts/bench_mamujoco_python.py HalfCheetah 2x3 20000
"""

import json
import sys
import time

import numpy as np
from gymnasium_robotics import mamujoco_v1

robot, conf, steps = sys.argv[1], sys.argv[2], int(sys.argv[3])
env = mamujoco_v1.parallel_env(robot, conf, agent_obsk=1)
env.reset(seed=0)
rng = np.random.default_rng(0)
spaces = {a: env.action_space(a).shape[0] for a in env.possible_agents}


def step():
    actions = {a: rng.uniform(-1, 1, d).astype(np.float32) for a, d in spaces.items()}
    _, _, term, trunc, _ = env.step(actions)
    a0 = env.possible_agents[0]
    if term[a0] or trunc[a0]:
        env.reset()


for _ in range(steps // 10):
    step()
start = time.perf_counter()
for _ in range(steps):
    step()
seconds = time.perf_counter() - start
print(json.dumps({"env": f"mamujoco:{robot}-{conf}", "env_steps": steps, "seconds": seconds,
                  "env_steps_per_s": steps / seconds}))
