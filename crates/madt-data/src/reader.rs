//! [`Dataset`]: opens a dataset directory, memory-maps each shard and validates everything
//! (schema, checksums, tensor names, dtypes, shapes, offsets, values) before use.

use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};
use sha2::{Digest, Sha256};

use crate::format::{MANIFEST, Manifest, SCHEMA_VERSION};
use crate::writer::hex;
use crate::{DataError, Episode, EpisodeActions, EpisodeDims, Result};

/// Every episode's arrays, concatenated along time over all shards.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Columns {
    /// `[T, N, obs_dim]`.
    pub obs: Vec<f32>,
    /// `[T, state_dim]`.
    pub state: Vec<f32>,
    /// `[T, N]` (discrete).
    pub actions_u32: Vec<u32>,
    /// `[T, action_dim]` (continuous).
    pub actions_f32: Vec<f32>,
    /// `[T, N, n_actions]` (discrete).
    pub avail: Vec<u8>,
    /// `[T]`.
    pub reward: Vec<f32>,
    /// `[T, S]`.
    pub violations: Vec<f32>,
    /// `[T]`.
    pub terminated: Vec<u8>,
    /// `[T]`.
    pub truncated: Vec<u8>,
}

/// Where an episode lies in [`Columns`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EpisodeRange {
    /// First step.
    pub start: usize,
    /// Number of steps.
    pub len: usize,
    /// Whether it was won.
    pub won: bool,
}

/// A validated dataset in memory.
#[derive(Debug, Clone)]
pub struct Dataset {
    dir: PathBuf,
    manifest: Manifest,
    columns: Columns,
    episodes: Vec<EpisodeRange>,
}

/// Reads and checks the manifest of the dataset in `dir` (schema, dims against the env spec,
/// shard counts), not its shards: [`Dataset::open`] checks those too.
pub fn read_manifest(dir: impl AsRef<Path>) -> Result<Manifest> {
    let path = dir.as_ref().join(MANIFEST);
    let text = std::fs::read(&path).map_err(|e| DataError::io(&path, e))?;
    let manifest: Manifest = serde_json::from_slice(&text)
        .map_err(|e| DataError::corrupt(&path, "manifest", e.to_string()))?;
    check_manifest(&path, &manifest)?;
    Ok(manifest)
}

impl Dataset {
    /// Opens and validates the dataset in `dir`. Any defect is a [`DataError::Corrupt`] that
    /// names the file and the field.
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        let manifest = read_manifest(&dir)?;
        let path = dir.join(MANIFEST);
        let mut columns = Columns::default();
        let mut episodes = Vec::new();
        for shard in &manifest.shards {
            if shard.file.contains(['/', '\\']) || shard.file.starts_with('.') {
                return Err(DataError::corrupt(
                    &path,
                    "shards.file",
                    format!("`{}` is not a plain file name", shard.file),
                ));
            }
            let file = dir.join(&shard.file);
            let handle = std::fs::File::open(&file).map_err(|e| DataError::io(&file, e))?;
            // SAFETY: the map is read-only and dropped before this function returns; a file
            // changed underneath would at worst fail the checksum or the checks below.
            let map =
                unsafe { memmap2::Mmap::map(&handle) }.map_err(|e| DataError::io(&file, e))?;
            let digest = hex(&Sha256::digest(&map[..]));
            if digest != shard.sha256 {
                return Err(DataError::corrupt(
                    &file,
                    "sha256",
                    format!(
                        "checksum {digest} differs from the manifest's {}",
                        shard.sha256
                    ),
                ));
            }
            read_shard(
                &file,
                &map,
                &manifest.dims,
                shard.episodes,
                shard.steps,
                &mut columns,
                &mut episodes,
            )?;
        }
        Ok(Self {
            dir,
            manifest,
            columns,
            episodes,
        })
    }

    /// The directory it was read from.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Array sizes.
    pub fn dims(&self) -> &EpisodeDims {
        &self.manifest.dims
    }

    /// All arrays.
    pub fn columns(&self) -> &Columns {
        &self.columns
    }

    /// The manifest, the arrays and the episodes' places, moved out (a reader that hands
    /// the arrays on, as the Python package does, need not copy them).
    pub fn into_parts(self) -> (Manifest, Columns, Vec<EpisodeRange>) {
        (self.manifest, self.columns, self.episodes)
    }

    /// Where each episode lies.
    pub fn episode_ranges(&self) -> &[EpisodeRange] {
        &self.episodes
    }

    /// Number of episodes.
    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    /// Whether there are no episodes (never true for a valid dataset).
    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    /// Total steps.
    pub fn steps(&self) -> usize {
        self.columns.reward.len()
    }

    /// Episode `i` as an owned [`Episode`].
    ///
    /// # Panics
    /// If `i >= len()`.
    pub fn episode(&self, i: usize) -> Episode {
        let r = self.episodes[i];
        let d = self.manifest.dims;
        let c = &self.columns;
        let rows = |v: &[f32], w: usize| v[r.start * w..(r.start + r.len) * w].to_vec();
        Episode {
            dims: d,
            obs: rows(&c.obs, d.n_agents * d.obs_dim),
            state: rows(&c.state, d.state_dim),
            actions: if d.discrete {
                EpisodeActions::Discrete(
                    c.actions_u32[r.start * d.n_agents..(r.start + r.len) * d.n_agents].to_vec(),
                )
            } else {
                EpisodeActions::Continuous(rows(&c.actions_f32, d.action_dim))
            },
            avail: if d.discrete {
                let w = d.n_agents * d.action_dim;
                c.avail[r.start * w..(r.start + r.len) * w].to_vec()
            } else {
                Vec::new()
            },
            reward: c.reward[r.start..r.start + r.len].to_vec(),
            violations: rows(&c.violations, d.n_safety),
            terminated: c.terminated[r.start..r.start + r.len].to_vec(),
            truncated: c.truncated[r.start..r.start + r.len].to_vec(),
            won: r.won,
        }
    }
}

fn check_manifest(path: &Path, m: &Manifest) -> Result<()> {
    let bad = |field: &str, reason: String| Err(DataError::corrupt(path, field, reason));
    if m.schema_version != SCHEMA_VERSION {
        return bad(
            "schema_version",
            format!(
                "version {} is not the supported {SCHEMA_VERSION}",
                m.schema_version
            ),
        );
    }
    if let Err(e) = m.env_spec.validate() {
        return bad("env_spec", e.to_string());
    }
    if m.env_id != m.env_spec.id {
        return bad(
            "env_id",
            format!(
                "`{}` differs from env_spec.id `{}`",
                m.env_id, m.env_spec.id
            ),
        );
    }
    let spec = &m.env_spec;
    let d = &m.dims;
    let expected_action_dim = spec.n_actions().unwrap_or(spec.joint_action_len());
    if (
        d.n_agents,
        d.obs_dim,
        d.state_dim,
        d.action_dim,
        d.discrete,
        d.n_safety,
    ) != (
        spec.n_agents(),
        spec.obs_dim(),
        spec.state_dim,
        expected_action_dim,
        spec.is_discrete(),
        spec.n_safety(),
    ) {
        return bad("dims", format!("{d:?} do not match env_spec"));
    }
    if m.shards.is_empty() {
        return bad("shards", "no shards".into());
    }
    let (e, t) = m.shards.iter().fold((0usize, 0usize), |(e, t), s| {
        (e.saturating_add(s.episodes), t.saturating_add(s.steps))
    });
    if (e, t) != (m.episodes, m.steps) {
        return bad(
            "episodes",
            format!(
                "shards hold {e} episodes and {t} steps, the manifest says {} and {}",
                m.episodes, m.steps
            ),
        );
    }
    Ok(())
}

/// Validates one shard and appends its data.
fn read_shard(
    file: &Path,
    bytes: &[u8],
    d: &EpisodeDims,
    episodes: usize,
    steps: usize,
    columns: &mut Columns,
    ranges: &mut Vec<EpisodeRange>,
) -> Result<()> {
    let st = SafeTensors::deserialize(bytes)
        .map_err(|e| DataError::corrupt(file, "header", e.to_string()))?;
    let (t, e) = (steps, episodes);
    let mut expected: Vec<(&str, Dtype, Vec<usize>)> = vec![
        ("obs", Dtype::F32, vec![t, d.n_agents, d.obs_dim]),
        ("state", Dtype::F32, vec![t, d.state_dim]),
        ("reward", Dtype::F32, vec![t]),
        ("violations", Dtype::F32, vec![t, d.n_safety]),
        ("terminated", Dtype::U8, vec![t]),
        ("truncated", Dtype::U8, vec![t]),
        ("won", Dtype::U8, vec![e]),
        ("episode_offsets", Dtype::U64, vec![e.saturating_add(1)]),
    ];
    if d.discrete {
        expected.push(("actions", Dtype::U32, vec![t, d.n_agents]));
        expected.push(("avail", Dtype::U8, vec![t, d.n_agents, d.action_dim]));
    } else {
        expected.push(("actions", Dtype::F32, vec![t, d.action_dim]));
    }
    for name in st.names() {
        if !expected.iter().any(|(n, _, _)| *n == name) {
            return Err(DataError::corrupt(
                file,
                name.to_string(),
                "unexpected tensor",
            ));
        }
    }
    let mut data = std::collections::HashMap::new();
    for (name, dtype, shape) in &expected {
        let view = st
            .tensor(name)
            .map_err(|_| DataError::corrupt(file, *name, "missing tensor"))?;
        if view.dtype() != *dtype || view.shape() != shape.as_slice() {
            return Err(DataError::corrupt(
                file,
                *name,
                format!(
                    "{:?} {:?}, expected {dtype:?} {shape:?}",
                    view.dtype(),
                    view.shape()
                ),
            ));
        }
        data.insert(*name, view.data());
    }
    let f32s = |name: &str| -> Result<Vec<f32>> {
        let v: Vec<f32> = bytemuck::pod_collect_to_vec(data[name]);
        match v.iter().position(|x| !x.is_finite()) {
            Some(i) => Err(DataError::corrupt(
                file,
                name,
                format!("value {i} is not finite ({})", v[i]),
            )),
            None => Ok(v),
        }
    };
    let offsets: Vec<u64> = bytemuck::pod_collect_to_vec(data["episode_offsets"]);
    if offsets[0] != 0 || offsets[e] != t as u64 || offsets.windows(2).any(|w| w[0] >= w[1]) {
        return Err(DataError::corrupt(
            file,
            "episode_offsets",
            "must rise strictly from 0 to the step count",
        ));
    }
    let terminated = data["terminated"].to_vec();
    let truncated = data["truncated"].to_vec();
    let won = data["won"];
    for (name, flags) in [
        ("terminated", &terminated),
        ("truncated", &truncated),
        ("won", &won.to_vec()),
    ] {
        if let Some(i) = flags.iter().position(|&f| f > 1) {
            return Err(DataError::corrupt(
                file,
                name,
                format!("flag {i} is {}, not 0 or 1", flags[i]),
            ));
        }
    }
    let ends: std::collections::HashSet<u64> = offsets[1..].iter().map(|o| o - 1).collect();
    for (name, flags) in [("terminated", &terminated), ("truncated", &truncated)] {
        if let Some(i) = flags
            .iter()
            .enumerate()
            .position(|(i, &f)| f == 1 && !ends.contains(&(i as u64)))
        {
            return Err(DataError::corrupt(
                file,
                name,
                format!("step {i} ends no episode"),
            ));
        }
    }
    if let Some(i) = (0..t).find(|&i| terminated[i] == 1 && truncated[i] == 1) {
        return Err(DataError::corrupt(
            file,
            "truncated",
            format!("step {i} is both terminated and truncated"),
        ));
    }
    let violations = f32s("violations")?;
    if let Some(i) = violations.iter().position(|v| *v < 0.0) {
        return Err(DataError::corrupt(
            file,
            "violations",
            format!("value {i} is negative"),
        ));
    }
    let base = columns.reward.len();
    if d.discrete {
        let actions: Vec<u32> = bytemuck::pod_collect_to_vec(data["actions"]);
        let avail = data["avail"];
        if let Some(i) = avail.iter().position(|&x| x > 1) {
            return Err(DataError::corrupt(
                file,
                "avail",
                format!("mask entry {i} is not 0 or 1"),
            ));
        }
        for (i, &a) in actions.iter().enumerate() {
            if a as usize >= d.action_dim || avail[i * d.action_dim + a as usize] == 0 {
                return Err(DataError::corrupt(
                    file,
                    "actions",
                    format!("action {i} ({a}) is out of range or masked out"),
                ));
            }
        }
        columns.actions_u32.extend_from_slice(&actions);
        columns.avail.extend_from_slice(avail);
    } else {
        columns.actions_f32.extend(f32s("actions")?);
    }
    columns.obs.extend(f32s("obs")?);
    columns.state.extend(f32s("state")?);
    columns.reward.extend(f32s("reward")?);
    columns.violations.extend(violations);
    columns.terminated.extend(terminated);
    columns.truncated.extend(truncated);
    for (k, w) in offsets.windows(2).enumerate() {
        ranges.push(EpisodeRange {
            start: base + w[0] as usize,
            len: (w[1] - w[0]) as usize,
            won: won[k] == 1,
        });
    }
    Ok(())
}
