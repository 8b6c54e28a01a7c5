#!/usr/bin/env python3
"""MAPPO in one process against the same run split across two (`mpirun -np 2`), alternated.

Each round runs `so2-madt bench peak`, then `bench train --algo mappo` four ways, one after
the other: one process on all threads, one process on one thread, two ranks of one thread
each, two ranks of two threads each (oversubscribed on two cores). Prints each round's JSON
lines, then a markdown table: the median env-steps/s of each way, its range, and the median
ratio of two ranks (one thread each) to one process within a round (the machine's speed moves
from round to round; the ratio within a round is what does not).

    scripts/distributed_throughput.py [--bin target/release/so2-madt] [--env smac:2s3z]
        [--steps 32000] [--rounds 5] [--out lines.jsonl]

Needs a build with the `mpi` feature (`cargo build --release --features mpi`) and mpirun.
"""

import argparse
import contextlib
import json
import os
import statistics
import subprocess

WAYS = {
    "one process, 2 threads": (1, 2),
    "one process, 1 thread": (1, 1),
    "two ranks, 1 thread each": (2, 1),
    "two ranks, 2 threads each": (2, 2),
}


def bench(binary, ranks, threads, env, steps):
    cmd = [
        binary,
        "bench",
        "train",
        "--algo",
        "mappo",
        "--env",
        env,
        "--steps",
        str(steps),
    ]
    cmd.append("--json")
    e = dict(os.environ, RAYON_NUM_THREADS=str(threads))
    # OpenMPI refuses root unless told (containers, CI machines).
    e.update(OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    if ranks > 1:
        cmd = [
            "mpirun",
            "-np",
            str(ranks),
            "--bind-to",
            "none",
            "--oversubscribe",
            "-x",
            "RAYON_NUM_THREADS",
        ] + cmd
    out = subprocess.run(cmd, env=e, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bin", default="target/release/so2-madt")
    p.add_argument("--env", default="smac:2s3z")
    p.add_argument("--steps", type=int, default=32000)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--out", help="also write every JSON line to this file")
    a = p.parse_args()
    rows = {w: [] for w in WAYS}
    ratios, peaks = [], []
    with open(a.out, "w") if a.out else contextlib.nullcontext() as sink:
        run_rounds(a, rows, ratios, peaks, sink)
    report(a, rows, ratios, peaks)


def run_rounds(a, rows, ratios, peaks, sink):
    for r in range(a.rounds):
        peak = json.loads(
            subprocess.run(
                [a.bin, "bench", "peak", "--json"],
                check=True,
                capture_output=True,
                text=True,
            ).stdout
        )
        peaks.append(peak["all_threads_gflop_per_s"])
        this = {}
        for way, (ranks, threads) in WAYS.items():
            line = bench(a.bin, ranks, threads, a.env, a.steps)
            line["round"], line["way"] = r, way
            print(json.dumps(line))
            if sink:
                sink.write(json.dumps(line) + "\n")
            rows[way].append(line)
            this[way] = line["env_steps_per_s"]
        ratios.append(this["two ranks, 1 thread each"] / this["one process, 2 threads"])


def report(a, rows, ratios, peaks):
    print()
    print(
        f"`{a.env}`, {a.steps} env steps a run, {a.rounds} rounds; `bench peak` on two "
        f"threads {min(peaks):.0f}-{max(peaks):.0f} GFLOP/s"
    )
    print()
    print(
        "| way | env-steps/s, median (range) | update, ms | update, GFLOP/s | "
        "collectives an update (rank 0) |"
    )
    print("| --- | --- | --- | --- | --- |")
    for way, lines in rows.items():
        rate = [x["env_steps_per_s"] for x in lines]
        ms = statistics.median(x["update_ms"] for x in lines)
        gf = statistics.median(x["update_gflop_per_s"] for x in lines)
        c = [x["collectives_per_update"] for x in lines if x["collectives_per_update"]]
        comm = ""
        if c:
            s = statistics.median(x["seconds"] for x in c)
            comm = (
                f"{c[0]['calls']} calls, {c[0]['bytes'] / 1e3:.0f} kB, {1e3 * s:.1f} ms"
            )
        print(
            f"| {way} | {statistics.median(rate):,.0f} ({min(rate):,.0f}-{max(rate):,.0f}) "
            f"| {ms:.1f} | {gf:.0f} | {comm} |"
        )
    print()
    print(
        f"Two ranks of one thread over one process of two, within a round: median "
        f"{statistics.median(ratios):.2f} ({min(ratios):.2f}-{max(ratios):.2f})."
    )


if __name__ == "__main__":
    main()
