//! A small real dataset, recorded from the SMAC-compatible simulator with random actions.

use std::path::{Path, PathBuf};

use madt_data::{
    ActionsMut, Behaviour, BehaviourPolicy, DatasetHeader, DatasetWriter, Episode, Manifest, record,
};
use madt_envs::seed::SplitMix64;
use madt_envs::smac::SmacEnv;
use madt_envs::{MultiAgentEnv, StepBuffers, VecEnv, random_valid_actions};

pub struct Random(pub SplitMix64);

impl BehaviourPolicy<SmacEnv> for Random {
    fn begin_episode(&mut self, _: usize, _: &SmacEnv) {}

    fn act(
        &mut self,
        _: usize,
        env: &SmacEnv,
        b: &StepBuffers,
        out: ActionsMut<'_>,
    ) -> madt_data::Result<()> {
        let out = out.discrete("the random test policy")?;
        random_valid_actions(&b.avail, env.spec().n_actions().unwrap(), &mut self.0, out);
        Ok(())
    }
}

pub fn episodes(map: &str, n: usize, seed: u64) -> (SmacEnv, Vec<Episode>) {
    let envs = (0..3).map(|_| SmacEnv::new(map).unwrap()).collect();
    let mut vec = VecEnv::new(envs, seed, 1).unwrap();
    let mut out = Vec::new();
    record(&mut vec, &mut Random(SplitMix64::new(seed)), n, |e| {
        out.push(e);
        Ok(())
    })
    .unwrap();
    (SmacEnv::new(map).unwrap(), out)
}

pub fn write(dir: &Path, env: &SmacEnv, episodes: &[Episode], shard_bytes: usize) -> Manifest {
    let header = DatasetHeader {
        env_spec: env.spec().clone(),
        quality: "poor".into(),
        behaviour: Behaviour {
            policy: "random".into(),
            params: serde_json::json!({}),
        },
        seed: 0,
    };
    let mut w = DatasetWriter::create(dir, header, shard_bytes).unwrap();
    for e in episodes {
        w.push(e).unwrap();
    }
    w.finish().unwrap()
}

/// A dataset path inside a fresh temporary directory that is removed when this is dropped,
/// also when a test fails half-way (the path itself does not exist yet: the writer makes it).
pub struct Scratch {
    _root: tempfile::TempDir,
    path: PathBuf,
}

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.path
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.path
    }
}

pub fn tempdir(name: &str) -> Scratch {
    let root = tempfile::Builder::new()
        .prefix(&format!("madt-data-{name}-"))
        .tempdir()
        .unwrap();
    let path = root.path().join("data");
    Scratch { _root: root, path }
}
