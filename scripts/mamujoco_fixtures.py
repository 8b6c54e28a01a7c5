"""Parity fixtures for madt-envs' multi-agent MuJoCo, from the Python reference packages.

For each task: reset Gymnasium-Robotics' MaMuJoCo v1 (agent_obsk=1) with a fixed seed, record
the initial qpos/qvel, observations and state, then 50 steps (or up to termination) of
observations, state, reward and Safety-Gymnasium's velocity cost under a fixed action
sequence. madt-envs' tests/mamujoco_parity.rs replays the same initial state and actions.

Run through scripts/gen-mamujoco-fixtures.sh, which pins the packages' versions. HARL's
partitions that Gymnasium-Robotics lacks (HalfCheetah 3x2, Walker2d 3x2 and 6x1, Ant 8x1) are
given as `agent_factorization` over Gymnasium-Robotics' own joint graph.
"""

import json
import os
import sys

import numpy as np
from gymnasium_robotics import mamujoco_v1
from gymnasium_robotics.envs.multiagent_mujoco.obsk import get_parts_and_edges

STEPS = 50
SEED = 7

# (robot, conf, velocity threshold, HARL partition as joint labels or None)
TASKS = [
    ("HalfCheetah", "2x3", 3.227, None),
    ("HalfCheetah", "3x2", 3.153, [["bfoot", "bshin"], ["bthigh", "ffoot"], ["fshin", "fthigh"]]),
    ("HalfCheetah", "6x1", 2.932, None),
    ("Walker2d", "2x3", 1.641, None),
    ("Walker2d", "3x2", 1.605,
     [["foot_joint", "leg_joint"], ["thigh_joint", "foot_left_joint"],
      ["leg_left_joint", "thigh_left_joint"]]),
    ("Walker2d", "6x1", 1.498,
     [["foot_joint"], ["leg_joint"], ["thigh_joint"], ["foot_left_joint"],
      ["leg_left_joint"], ["thigh_left_joint"]]),
    ("Ant", "2x4", 2.522, None),
    ("Ant", "4x2", 2.418, None),
    ("Ant", "8x1", 2.210,
     [["hip1"], ["ankle1"], ["hip2"], ["ankle2"], ["hip3"], ["ankle3"], ["hip4"], ["ankle4"]]),
    ("Hopper", "3x1", 0.9613, None),
]


def make(robot, conf, partition):
    if partition is None:
        return mamujoco_v1.parallel_env(robot, conf, agent_obsk=1)
    (all_nodes,), edges, globals_ = get_parts_and_edges(robot, None)
    by_label = {n.label: n for n in all_nodes}
    factorization = {
        "partition": [tuple(by_label[l] for l in part) for part in partition],
        "edges": edges,
        "globals": globals_,
    }
    return mamujoco_v1.parallel_env(robot, conf, agent_obsk=1, agent_factorization=factorization)


def floats(a):
    return [float(f"{x:.10g}") for x in np.asarray(a, dtype=np.float64).ravel()]


def record(robot, conf, v_th, partition):
    env = make(robot, conf, partition)
    obs, _ = env.reset(seed=SEED)
    base = env.unwrapped.single_agent_env.unwrapped
    agents = env.possible_agents
    dims = [env.action_space(a).shape[0] for a in agents]
    rng = np.random.default_rng(SEED)
    fixture = {
        "id": f"mamujoco:{robot}-{conf}",
        "source": "gymnasium-robotics 1.4.2 mamujoco_v1 (agent_obsk=1), gymnasium 1.4.0, mujoco 3.17.0",
        "obs_dims": [int(env.observation_space(a).shape[0]) for a in agents],
        "action_dims": dims,
        "qpos0": [float(x) for x in base.data.qpos],
        "qvel0": [float(x) for x in base.data.qvel],
        "obs0": [floats(obs[a]) for a in agents],
        "state0": floats(env.state()),
        "actions": [], "obs": [], "state": [], "reward": [], "speed": [], "cost": [],
        "terminated": [], "truncated": [],
    }
    for _ in range(STEPS):
        actions = {a: rng.uniform(-1.0, 1.0, d).astype(np.float32) for a, d in zip(agents, dims)}
        obs, rew, term, trunc, info = env.step(actions)
        info = info[agents[0]]
        speed = np.hypot(info["x_velocity"], info["y_velocity"]) if robot == "Ant" else abs(info["x_velocity"])
        fixture["actions"].append([float(x) for a in agents for x in actions[a]])
        fixture["obs"].append([floats(obs[a]) for a in agents])
        fixture["state"].append(floats(env.state()))
        fixture["reward"].append(float(rew[agents[0]]))
        fixture["speed"].append(float(speed))
        fixture["cost"].append(1.0 if speed > v_th else 0.0)
        fixture["terminated"].append(bool(term[agents[0]]))
        fixture["truncated"].append(bool(trunc[agents[0]]))
        if term[agents[0]] or trunc[agents[0]]:
            break
    env.close()
    return fixture


def main(out_dir):
    os.makedirs(out_dir, exist_ok=True)
    for robot, conf, v_th, partition in TASKS:
        fixture = record(robot, conf, v_th, partition)
        path = os.path.join(out_dir, f"{robot}-{conf}.json")
        with open(path + ".tmp", "w") as f:
            json.dump(fixture, f, separators=(",", ":"))
        os.replace(path + ".tmp", path)
        print(f"{fixture['id']}: obs {fixture['obs_dims']}, {len(fixture['reward'])} steps, "
              f"cost {sum(fixture['cost']):.0f}, terminated {any(fixture['terminated'])}")


if __name__ == "__main__":
    main(sys.argv[1])
