"""Datasets the Rust CLI records load with their values, and replay through the bindings
bit for bit."""

import json

import numpy as np
import pytest

import so2_madt


@pytest.fixture(scope="module")
def recorded(cli, tmp_path_factory):
    out = tmp_path_factory.mktemp("data") / "3m-medium"
    cli(
        "collect",
        "--env",
        "smac:3m",
        "--policy",
        "heuristic",
        "--quality",
        "medium",
        "--episodes",
        "6",
        "--envs",
        "1",
        "--seed",
        "9",
        "--out",
        str(out),
    )
    return out


def test_keys_shapes_and_dtypes(recorded):
    data = so2_madt.datasets.load(recorded)
    manifest = so2_madt.datasets.manifest(recorded)
    t = manifest["steps"]
    dims = manifest["dims"]
    n, k = dims["n_agents"], dims["n_safety"]
    assert manifest["env_id"] == "smac:3m" and manifest["episodes"] == 6
    assert data["observations"].shape == (t, n, dims["obs_dim"])
    assert data["observations"].dtype == np.float32
    assert data["states"].shape == (t, dims["state_dim"])
    assert data["actions"].shape == (t, n) and data["actions"].dtype == np.uint32
    assert data["action_masks"].shape == (t, n, dims["action_dim"])
    assert data["rewards"].shape == (t,) and data["costs"].shape == (t, k)
    starts = data["episode_starts"]
    assert starts[0] == 0 and starts[-1] == t and len(starts) == 7
    ends = starts[1:] - 1
    done = data["terminals"] | data["timeouts"]
    assert done[ends].all() and done.sum() == 6
    assert data["won"].shape == (6,) and data["won"].dtype == np.bool_
    # The manifest's measured figures are the arrays'.
    returns = np.add.reduceat(data["rewards"].astype(np.float64), starts[:-1])
    assert np.isclose(returns.mean(), manifest["measured"]["return_mean"])
    assert np.isclose(data["won"].mean(), manifest["measured"]["win_rate"])


def test_a_recorded_episode_replays_bit_for_bit(recorded):
    data = so2_madt.datasets.load(recorded)
    starts = data["episode_starts"]
    # `collect --envs 1 --seed 9` resets its k-th episode with derive_seed(9, 0, k), as
    # Env(seed=9)'s k-th reset does.
    env = so2_madt.Env("smac:3m", seed=9)
    for e in range(len(starts) - 1):
        env.reset()
        for t in range(starts[e], starts[e + 1]):
            assert np.array_equal(env.obs(), data["observations"][t])
            assert np.array_equal(env.state(), data["states"][t])
            assert np.array_equal(env.avail(), data["action_masks"][t])
            reward, terminated, truncated = env.step(data["actions"][t])
            assert np.float32(reward).tobytes() == data["rewards"][t].tobytes()
            assert env.violations().tobytes() == data["costs"][t].tobytes()
            assert (terminated, truncated) == (data["terminals"][t], data["timeouts"][t])
        assert env.info()["battle_won"] == data["won"][e]


def test_a_damaged_dataset_is_an_error_that_names_the_file(recorded, tmp_path):
    broken = tmp_path / "broken"
    broken.mkdir()
    for f in recorded.iterdir():
        (broken / f.name).write_bytes(f.read_bytes())
    shard = next(broken.glob("episodes-*.safetensors"))
    raw = bytearray(shard.read_bytes())
    raw[-1] ^= 0xFF
    shard.write_bytes(bytes(raw))
    with pytest.raises(so2_madt.DatasetError, match=shard.name):
        so2_madt.datasets.load(broken)
    manifest = json.loads((broken / "manifest.json").read_text())
    manifest["surprise"] = 1
    (broken / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(so2_madt.DatasetError, match="manifest.json"):
        so2_madt.datasets.manifest(broken)
    with pytest.raises(so2_madt.DatasetError, match="nowhere"):
        so2_madt.datasets.load(tmp_path / "nowhere")


def test_npz_export_reads_with_numpy_alone_and_a_foreign_archive_imports(cli, recorded, tmp_path):
    archive = tmp_path / "data.npz"
    cli("dataset", "export", str(recorded), "--out", str(archive))
    ours = so2_madt.datasets.load(recorded)
    with np.load(archive) as npz:
        assert set(npz.files) == set(ours) | {"manifest"}
        for key, value in ours.items():
            assert npz[key].dtype == value.dtype, key
            assert np.array_equal(npz[key], value), key
        assert json.loads(npz["manifest"].tobytes()) == so2_madt.datasets.manifest(recorded)
    # As another library would write it: compressed, float flags, int64 actions, and no
    # manifest, episode offsets or outcomes.
    foreign = tmp_path / "foreign.npz"
    np.savez_compressed(
        foreign,
        observations=ours["observations"],
        states=ours["states"].astype(np.float64),
        actions=ours["actions"].astype(np.int64),
        action_masks=ours["action_masks"].astype(bool),
        rewards=ours["rewards"],
        costs=ours["costs"],
        terminals=ours["terminals"].astype(np.float32),
        timeouts=ours["timeouts"],
    )
    back = tmp_path / "back"
    cli("dataset", "import", str(foreign), "--env", "smac:3m", "--out", str(back))
    again = so2_madt.datasets.load(back)
    for key in ("observations", "states", "actions", "action_masks", "rewards", "costs"):
        assert np.array_equal(again[key], ours[key]), key
    assert np.array_equal(again["episode_starts"], ours["episode_starts"])
    assert not again["won"].any()
    assert so2_madt.datasets.manifest(back)["behaviour"]["policy"] == "imported"
