"""VecEnv steps like its environments one by one, whatever the thread count."""

import numpy as np
import pytest

import so2_madt


def random_actions(rng, masks):
    # One available action per agent: the largest of uniform draws over the allowed ones.
    return (rng.random(masks.shape) * masks).argmax(-1).astype(np.uint32)


@pytest.mark.parametrize("threads", [1, 2])
def test_a_batch_is_its_environments_stepped_one_by_one(threads):
    e, seed, steps = 3, 7, 150
    batch = so2_madt.VecEnv("smac:3m", e, seed=seed, threads=threads)
    singles = [so2_madt.Env("smac:3m") for _ in range(e)]
    episodes = [0] * e
    for i, env in enumerate(singles):
        env.reset(episode_seed=so2_madt.derive_seed(seed, i, 0))
    obs, infos = batch.reset()
    rng = np.random.default_rng(0)
    ended = 0
    for _ in range(steps):
        for i, env in enumerate(singles):
            assert np.array_equal(obs[i], env.obs())
            assert np.array_equal(infos["state"][i], env.state())
            assert np.array_equal(infos["action_mask"][i], env.avail())
        actions = random_actions(rng, infos["action_mask"])
        obs, rewards, terminated, truncated, infos = batch.step(actions)
        for i, env in enumerate(singles):
            reward, term, trunc = env.step(actions[i])
            assert (rewards[i], terminated[i], truncated[i]) == (np.float32(reward), term, trunc)
            assert np.array_equal(infos["costs"][i], env.violations())
            assert infos["_final_obs"][i] == (term or trunc)
            if term or trunc:
                ended += 1
                info = env.info()
                assert np.array_equal(infos["final_obs"][i], env.obs())
                assert np.array_equal(infos["final_state"][i], env.state())
                assert infos["episode_return"][i] == info["episode_return"]
                assert infos["episode_step"][i] == info["episode_step"]
                assert infos["battle_won"][i] == info["battle_won"]
                episodes[i] += 1
                env.reset(episode_seed=so2_madt.derive_seed(seed, i, episodes[i]))
            else:
                assert not infos["final_obs"][i].any()
    assert ended >= e, "150 steps of 3m end every environment's first episode"


def test_shapes_dtypes_and_a_bad_action_moves_nothing():
    batch = so2_madt.VecEnv("smac:2s3z", 4, seed=1)
    spec = batch.spec
    n, d, s, a = spec["n_agents"], spec["obs_dim"], spec["state_dim"], 11
    obs, infos = batch.reset()
    assert obs.shape == (4, n, d) and obs.dtype == np.float32
    assert infos["state"].shape == (4, s)
    assert infos["action_mask"].shape == (4, n, a) and infos["action_mask"].dtype == np.int8
    masked_out = np.zeros((4, n), np.uint32)  # no-op: only the dead may
    with pytest.raises(so2_madt.EnvError, match="masked out"):
        batch.step(masked_out)
    with pytest.raises(so2_madt.EnvError, match="expected 20"):
        batch.step(np.ones((4, n - 1), np.uint32))
    actions = random_actions(np.random.default_rng(3), infos["action_mask"])
    after = batch.step(actions)
    again = so2_madt.VecEnv("smac:2s3z", 4, seed=1)
    again.reset()
    clean = again.step(actions)
    for x, y in zip(after[:4], clean[:4]):
        assert np.array_equal(x, y)
    assert after[1].dtype == np.float32 and after[2].dtype == np.bool_
    assert after[4]["costs"].shape == (4, len(spec["safety_kinds"]))


def test_reset_with_a_seed_starts_that_seed_afresh():
    batch = so2_madt.VecEnv("smac:3m", 2, seed=5)
    first, _ = batch.reset()
    other, _ = batch.reset(seed=6)
    back, _ = batch.reset(seed=5)
    assert np.array_equal(first, back)
    assert not np.array_equal(first, other)
    with pytest.raises(so2_madt.EnvError, match="unknown"):
        so2_madt.VecEnv("smac:nowhere", 2)
    with pytest.raises(so2_madt.EnvError):
        so2_madt.VecEnv("smac:3m", 0)


def test_threads_sharing_a_batch_neither_hang_nor_race():
    # Each call holds the batch's lock while the environments step with the GIL released; a
    # second thread waiting for that lock must release the GIL (else both wait for ever).
    import threading

    batch = so2_madt.VecEnv("smac:3m", 8, seed=0)
    _, infos = batch.reset()
    masks = [infos["action_mask"]]
    errors = []

    def play(seed):
        rng = np.random.default_rng(seed)
        try:
            for _ in range(300):
                # Another thread may have stepped since: an action it made unavailable is an
                # EnvError, never a crash or a hang.
                try:
                    *_, info = batch.step(random_actions(rng, masks[0]))
                    masks[0] = info["action_mask"]
                except so2_madt.EnvError:
                    masks[0] = batch.reset()[1]["action_mask"]
                assert batch.num_envs == 8 and batch.spec["n_agents"] == 3
        except Exception as e:  # reported below: a thread's exception would be lost
            errors.append(e)

    # A deadlock holds the GIL: no assertion of this thread could run, so the process ends
    # itself (with every thread's traceback) instead of hanging the test run.
    import faulthandler

    faulthandler.dump_traceback_later(120, exit=True)
    threads = [threading.Thread(target=play, args=(s,)) for s in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    faulthandler.cancel_dump_traceback_later()
    assert not errors, errors
