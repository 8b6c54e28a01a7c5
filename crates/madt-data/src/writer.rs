//! [`DatasetWriter`]: streams episodes into shards of bounded size, each written atomically,
//! then the manifest.

use std::path::{Path, PathBuf};

use safetensors::Dtype;
use safetensors::tensor::TensorView;
use sha2::{Digest, Sha256};

use crate::format::{
    Behaviour, MANIFEST, Manifest, Measured, SCHEMA_VERSION, ShardInfo, shard_name,
};
use crate::{DataError, Episode, EpisodeActions, EpisodeDims, Result};
use madt_envs::EnvSpec;

/// What a dataset is, before any episode is written.
#[derive(Debug, Clone)]
pub struct DatasetHeader {
    /// The environment's spec (its id is the dataset's env id).
    pub env_spec: EnvSpec,
    /// Quality label.
    pub quality: String,
    /// The behaviour policy and its parameters.
    pub behaviour: Behaviour,
    /// Base seed of the collection.
    pub seed: u64,
}

impl DatasetHeader {
    /// The array sizes episodes of this env have.
    pub fn dims(&self) -> EpisodeDims {
        EpisodeDims::of(&self.env_spec)
    }
}

/// Columns of the shard being filled.
#[derive(Debug, Default)]
struct ShardBuffer {
    obs: Vec<f32>,
    state: Vec<f32>,
    actions_u32: Vec<u32>,
    actions_f32: Vec<f32>,
    avail: Vec<u8>,
    reward: Vec<f32>,
    violations: Vec<f32>,
    terminated: Vec<u8>,
    truncated: Vec<u8>,
    won: Vec<u8>,
    offsets: Vec<u64>,
}

impl ShardBuffer {
    fn bytes(&self) -> usize {
        4 * (self.obs.len() + self.state.len() + self.actions_u32.len() + self.actions_f32.len())
            + self.avail.len()
            + 4 * (self.reward.len() + self.violations.len())
    }
}

/// Writes a dataset directory.
///
/// ```no_run
/// # fn episodes() -> Vec<madt_data::Episode> { vec![] }
/// # fn header() -> madt_data::DatasetHeader { unimplemented!() }
/// use madt_data::DatasetWriter;
/// let mut writer = DatasetWriter::create("data/2s3z-good", header(), 64 << 20)?;
/// for episode in episodes() {
///     writer.push(&episode)?;
/// }
/// let manifest = writer.finish()?;
/// println!("{} episodes, {} steps", manifest.episodes, manifest.steps);
/// # Ok::<(), madt_data::DataError>(())
/// ```
#[derive(Debug)]
pub struct DatasetWriter {
    dir: PathBuf,
    header: DatasetHeader,
    dims: EpisodeDims,
    max_shard_bytes: usize,
    buf: ShardBuffer,
    shards: Vec<ShardInfo>,
    totals: (f64, usize, usize, Vec<f64>),
}

impl DatasetWriter {
    /// Starts a dataset in `dir` (created if needed). Refuses a directory that already holds
    /// a dataset. Shards close once they exceed `max_shard_bytes` of array data.
    pub fn create(
        dir: impl AsRef<Path>,
        header: DatasetHeader,
        max_shard_bytes: usize,
    ) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        header.env_spec.validate()?;
        if max_shard_bytes == 0 {
            return Err(DataError::InvalidConfig(
                "max_shard_bytes must be > 0".into(),
            ));
        }
        std::fs::create_dir_all(&dir).map_err(|e| DataError::io(&dir, e))?;
        let manifest = dir.join(MANIFEST);
        if manifest.exists() {
            return Err(DataError::InvalidConfig(format!(
                "{} already holds a dataset; choose another directory or delete it",
                dir.display()
            )));
        }
        let dims = header.dims();
        let n_safety = dims.n_safety;
        Ok(Self {
            dir,
            header,
            dims,
            max_shard_bytes,
            buf: ShardBuffer {
                offsets: vec![0],
                ..ShardBuffer::default()
            },
            shards: Vec::new(),
            totals: (0.0, 0, 0, vec![0.0; n_safety]),
        })
    }

    /// Appends one episode (validated first).
    pub fn push(&mut self, episode: &Episode) -> Result<()> {
        if episode.dims != self.dims {
            return Err(DataError::Structure(format!(
                "episode dims {:?} differ from the dataset's {:?}",
                episode.dims, self.dims
            )));
        }
        episode.validate()?;
        let b = &mut self.buf;
        b.obs.extend_from_slice(&episode.obs);
        b.state.extend_from_slice(&episode.state);
        match &episode.actions {
            EpisodeActions::Discrete(a) => b.actions_u32.extend_from_slice(a),
            EpisodeActions::Continuous(a) => b.actions_f32.extend_from_slice(a),
        }
        b.avail.extend_from_slice(&episode.avail);
        b.reward.extend_from_slice(&episode.reward);
        b.violations.extend_from_slice(&episode.violations);
        b.terminated.extend_from_slice(&episode.terminated);
        b.truncated.extend_from_slice(&episode.truncated);
        b.won.push(u8::from(episode.won));
        b.offsets.push(b.reward.len() as u64);
        let t = &mut self.totals;
        t.0 += episode.episode_return();
        t.1 += usize::from(episode.won);
        t.2 += episode.len();
        for (c, v) in t.3.iter_mut().zip(episode.episode_cost()) {
            *c += v;
        }
        if self.buf.bytes() >= self.max_shard_bytes {
            self.flush()?;
        }
        Ok(())
    }

    /// Episodes pushed so far.
    pub fn episodes(&self) -> usize {
        self.shards.iter().map(|s| s.episodes).sum::<usize>() + self.buf.won.len()
    }

    fn flush(&mut self) -> Result<()> {
        if self.buf.won.is_empty() {
            return Ok(());
        }
        let b = std::mem::replace(
            &mut self.buf,
            ShardBuffer {
                offsets: vec![0],
                ..ShardBuffer::default()
            },
        );
        let d = self.dims;
        let (t, e) = (b.reward.len(), b.won.len());
        let mut tensors = vec![
            (
                "obs",
                view(
                    Dtype::F32,
                    vec![t, d.n_agents, d.obs_dim],
                    bytemuck::cast_slice(&b.obs),
                )?,
            ),
            (
                "state",
                view(
                    Dtype::F32,
                    vec![t, d.state_dim],
                    bytemuck::cast_slice(&b.state),
                )?,
            ),
            (
                "reward",
                view(Dtype::F32, vec![t], bytemuck::cast_slice(&b.reward))?,
            ),
            (
                "violations",
                view(
                    Dtype::F32,
                    vec![t, d.n_safety],
                    bytemuck::cast_slice(&b.violations),
                )?,
            ),
            ("terminated", view(Dtype::U8, vec![t], &b.terminated)?),
            ("truncated", view(Dtype::U8, vec![t], &b.truncated)?),
            ("won", view(Dtype::U8, vec![e], &b.won)?),
            (
                "episode_offsets",
                view(Dtype::U64, vec![e + 1], bytemuck::cast_slice(&b.offsets))?,
            ),
        ];
        if d.discrete {
            tensors.push((
                "actions",
                view(
                    Dtype::U32,
                    vec![t, d.n_agents],
                    bytemuck::cast_slice(&b.actions_u32),
                )?,
            ));
            tensors.push((
                "avail",
                view(Dtype::U8, vec![t, d.n_agents, d.action_dim], &b.avail)?,
            ));
        } else {
            tensors.push((
                "actions",
                view(
                    Dtype::F32,
                    vec![t, d.action_dim],
                    bytemuck::cast_slice(&b.actions_f32),
                )?,
            ));
        }
        let meta = [("schema_version".to_string(), SCHEMA_VERSION.to_string())]
            .into_iter()
            .collect();
        let bytes = safetensors::serialize(tensors, Some(meta))
            .map_err(|err| DataError::Structure(format!("serialising a shard: {err}")))?;
        let file = shard_name(self.shards.len());
        write_atomically(&self.dir.join(&file), &bytes)?;
        self.shards.push(ShardInfo {
            file,
            episodes: e,
            steps: t,
            sha256: hex(&Sha256::digest(&bytes)),
        });
        Ok(())
    }

    /// Writes the last shard and the manifest; returns the manifest.
    pub fn finish(mut self) -> Result<Manifest> {
        self.flush()?;
        let episodes: usize = self.shards.iter().map(|s| s.episodes).sum();
        if episodes == 0 {
            return Err(DataError::InvalidConfig(
                "a dataset needs at least one episode".into(),
            ));
        }
        let (ret, wins, steps, cost) = &self.totals;
        let n = episodes as f64;
        let manifest = Manifest {
            schema_version: SCHEMA_VERSION,
            env_id: self.header.env_spec.id.clone(),
            env_spec: self.header.env_spec.clone(),
            dims: self.dims,
            quality: self.header.quality.clone(),
            behaviour: self.header.behaviour.clone(),
            seed: self.header.seed,
            episodes,
            steps: *steps,
            measured: Measured {
                return_mean: ret / n,
                win_rate: *wins as f64 / n,
                length_mean: *steps as f64 / n,
                cost_mean: cost.iter().map(|c| c / n).collect(),
            },
            shards: self.shards.clone(),
        };
        let json = serde_json::to_vec_pretty(&manifest)
            .map_err(|e| DataError::Structure(format!("serialising the manifest: {e}")))?;
        write_atomically(&self.dir.join(MANIFEST), &json)?;
        Ok(manifest)
    }
}

fn view(dtype: Dtype, shape: Vec<usize>, bytes: &[u8]) -> Result<TensorView<'_>> {
    TensorView::new(dtype, shape, bytes)
        .map_err(|err| DataError::Structure(format!("shard layout: {err}")))
}

/// Writes `bytes` to `path` through a temporary file in the same directory and a rename, so a
/// reader sees the old file or the new one, never half of one.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let tmp = path.with_extension("tmp");
    let mut f = std::fs::File::create(&tmp).map_err(|e| DataError::io(&tmp, e))?;
    f.write_all(bytes).map_err(|e| DataError::io(&tmp, e))?;
    f.sync_all().map_err(|e| DataError::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| DataError::io(path, e))
}

/// Lowercase hex of a digest.
pub(crate) fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}
