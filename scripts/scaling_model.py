#!/usr/bin/env python3
"""How data-parallel MAPPO scales past one machine, from measured two-rank runs.

Reads the JSON lines of `mpirun -np 2 so2-madt bench train --algo mappo ... --json` (the
whole run's env-steps/s, rollout env-steps/s and update time, and rank 0's collectives per
update: calls, bytes, seconds), for example the file `scripts/distributed_throughput.py
--out` writes (its lines of two ranks of one thread each), takes the median of each
quantity over them, and models N ranks that each keep the measured rank's share
of the batch (weak scaling: the whole batch grows with N):

    iteration(N) = rollout + compute + collectives(N)
    collectives(N) = calls * 2 ceil(log2 N) * alpha + 2 (N - 1) / N * bytes / beta

where `rollout` and `compute` (the update less its collectives) are the measured rank's, and
each collective costs a latency-bound tree of 2 log2 N hops (small messages) plus the
bandwidth term of a ring all-reduce (the gradients). `alpha` (seconds a hop) and `beta`
(bytes a second) are the network's, given on the command line: the two-rank run on one
machine measures neither (its ranks share memory), so each row of the table names the
network it assumes. Prints a markdown table.

    scripts/scaling_model.py lines.jsonl [--envs 8] [--rollout-steps 200] [--ranks 2,8,64]
        [--network "10 GbE:25e-6:1.1e9" --network "InfiniBand HDR:2e-6:20e9"]
"""

import argparse
import json
import math
import statistics


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bench", help="a file of `bench train --json` lines")
    p.add_argument(
        "--envs", type=int, default=8, help="the config's envs (the whole batch)"
    )
    p.add_argument("--rollout-steps", type=int, default=200)
    p.add_argument("--ranks", default="2,8,64")
    p.add_argument(
        "--network",
        action="append",
        help="NAME:ALPHA_SECONDS:BETA_BYTES_PER_S (repeatable)",
    )
    a = p.parse_args()
    networks = a.network or ["10 GbE:25e-6:1.1e9", "InfiniBand HDR:2e-6:20e9"]
    with open(a.bench) as f:
        lines = [json.loads(x) for x in f if x.strip()]
    runs = [x for x in lines if x.get("collectives_per_update")]
    runs = [
        x
        for x in runs
        if x.get("way", "two ranks, 1 thread each").endswith("1 thread each")
    ]
    if not runs:
        raise SystemExit("needs the lines of runs across processes (mpirun -np 2)")

    def med(f):
        return statistics.median(f(x) for x in runs)

    r = {
        "env": runs[0]["env"],
        "ranks": runs[0]["ranks"],
        "env_steps": runs[0]["env_steps"],
        "rollout_env_steps_per_s": med(lambda x: x["rollout_env_steps_per_s"]),
        "update_ms": med(lambda x: x["update_ms"]),
    }
    c = dict(runs[0]["collectives_per_update"])
    c["seconds"] = med(lambda x: x["collectives_per_update"]["seconds"])
    ranks_measured = r["ranks"]
    # One iteration of the measured run: the whole batch's env steps, split over its ranks.
    updates = max(1, r["env_steps"] // (a.envs * a.rollout_steps))
    per_rank_steps = a.envs * a.rollout_steps / ranks_measured
    rollout = r["env_steps"] / r["rollout_env_steps_per_s"] / updates
    compute = r["update_ms"] / 1e3 - c["seconds"]
    print(
        f"Measured ({ranks_measured} ranks, {r['env']}; medians of {len(runs)} runs): "
        f"{updates} updates; a rank's "
        f"iteration is {per_rank_steps:.0f} env steps, rollout {1e3 * rollout:.1f} ms, "
        f"update compute {1e3 * compute:.1f} ms, {c['calls']} collectives of "
        f"{c['bytes'] / 1e3:.0f} kB in all ({1e3 * c['seconds']:.2f} ms on one machine)."
    )
    print()
    print(
        "| network (alpha, beta) | ranks | collectives an update | env-steps/s | efficiency |"
    )
    print("| --- | --- | --- | --- | --- |")
    for net in networks:
        name, alpha, beta = net.rsplit(":", 2)
        alpha, beta = float(alpha), float(beta)
        for n in [int(x) for x in a.ranks.split(",")]:
            hops = 2 * math.ceil(math.log2(n)) if n > 1 else 0
            comm = c["calls"] * hops * alpha + 2 * (n - 1) / n * c["bytes"] / beta
            iteration = rollout + compute + comm
            rate = n * per_rank_steps / iteration
            ideal = n * per_rank_steps / (rollout + compute)
            print(
                f"| {name} ({alpha * 1e6:g} us, {beta / 1e9:g} GB/s) | {n} | "
                f"{1e3 * comm:.2f} ms | {rate:,.0f} | {rate / ideal:.2f} |"
            )


if __name__ == "__main__":
    main()
