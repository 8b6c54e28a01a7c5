"""JaxMARL's recurrent MAPPO on SMAX, timed after XLA compilation, for comparison with
`so2-madt bench train --algo rmappo`: the peer of the online-engine issue. Its network is
rMAPPO's at JaxMARL's width (Dense 128 -> GRU 128 -> Dense 128, actor and critic), backprop
through the whole rollout. Run from `baselines/MAPPO` of a JaxMARL checkout, in a venv with
`pip install jax jaxmarl flax optax distrax hydra-core wandb pyyaml`:

    python /path/to/scripts/bench_jaxmarl_mappo.py ENVS STEPS EPOCHS MINIBATCHES UPDATES
    python .../bench_jaxmarl_mappo.py 8 200 10 1 10     # configs/rmappo-2s3z.toml's shapes
    python .../bench_jaxmarl_mappo.py 128 128 4 4 4     # JaxMARL's defaults

Prints one JSON line; `env_steps_per_s` excludes compilation (`compile_s`).
"""

import json
import os
import sys
import time

import yaml

import wandb

wandb.log = lambda *args, **kwargs: None  # the training loop logs through an io_callback

import jax  # noqa: E402

sys.path.insert(0, os.getcwd())  # JaxMARL's baselines/MAPPO, where this runs from

import mappo_rnn_smax  # noqa: E402

config = yaml.safe_load(open("config/mappo_homogenous_rnn_smax.yaml"))
envs, steps, epochs, minibatches, updates = map(int, sys.argv[1:6])
config.update(
    NUM_ENVS=envs,
    NUM_STEPS=steps,
    UPDATE_EPOCHS=epochs,
    NUM_MINIBATCHES=minibatches,
    TOTAL_TIMESTEPS=envs * steps * updates,
)
rng = jax.random.PRNGKey(0)
start = time.time()
train = jax.jit(mappo_rnn_smax.make_train(config)).lower(rng).compile()
compile_s = time.time() - start
start = time.time()
jax.block_until_ready(train(rng))
run_s = time.time() - start
print(json.dumps({
    "envs": envs, "steps": steps, "epochs": epochs, "minibatches": minibatches,
    "updates": updates, "compile_s": round(compile_s, 1), "run_s": round(run_s, 2),
    "env_steps_per_s": round(envs * steps * updates / run_s),
}))
