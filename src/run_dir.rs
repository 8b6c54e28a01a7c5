//! Writing run directories without ever leaving half a file or half a checkpoint behind, and
//! reading checkpoints only as they were written.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use madt_envs::EnvSpec;
use rand_chacha::ChaCha12Rng;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// The file in every checkpoint directory that lists its other files with their sha256.
pub const MANIFEST: &str = "manifest.json";

/// Set to 1 to load a checkpoint written before checkpoints carried a manifest.
pub const ALLOW_UNVERIFIED_VAR: &str = "SO2_MADT_ALLOW_UNVERIFIED";

/// What a checkpoint directory holds, written last.
#[derive(Debug, Serialize, Deserialize)]
struct Manifest {
    /// The manifest's own format.
    format: u32,
    /// The so2-madt version that wrote the checkpoint.
    version: String,
    /// The version of each workspace crate that wrote it (format 2 on).
    #[serde(default)]
    crates: BTreeMap<String, String>,
    /// The spec of the environment the checkpoint was trained for (format 2 on; `None` for a
    /// directory sealed without one).
    #[serde(default)]
    env: Option<EnvSpec>,
    /// Every other file of the directory and its sha256 (hex).
    files: BTreeMap<String, String>,
}

/// The format this build writes; it reads every format from 1 (which lacks `crates` and
/// `env`) to this one.
const MANIFEST_FORMAT: u32 = 2;

fn crate_versions() -> BTreeMap<String, String> {
    [
        ("so2-madt", env!("CARGO_PKG_VERSION")),
        ("madt-envs", madt_envs::VERSION),
        ("madt-data", madt_data::VERSION),
        ("madt-safety", madt_safety::VERSION),
        ("madt-model", madt_model::VERSION),
        ("madt-credit", madt_credit::VERSION),
        ("madt-ppo", madt_ppo::VERSION),
    ]
    .into_iter()
    .map(|(name, version)| (name.to_owned(), version.to_owned()))
    .collect()
}

fn sha256_of(path: &Path) -> anyhow::Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

/// Writes `dir`'s manifest: every file in it (checkpoints are flat) with its sha256, the crate
/// versions and the spec of the environment `env` it is for. Every checkpoint the commands
/// write has one; a checkpoint directory assembled by other means
/// (`madt_model::save_checkpoint` and a `conditioning.json` of one's own) is sealed with it.
pub fn write_manifest(dir: &Path, env: Option<&EnvSpec>) -> anyhow::Result<()> {
    let mut files = BTreeMap::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let entry = entry?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if name == MANIFEST || !entry.file_type()?.is_file() {
            continue;
        }
        files.insert(name, sha256_of(&entry.path())?);
    }
    let manifest = Manifest {
        format: MANIFEST_FORMAT,
        version: env!("CARGO_PKG_VERSION").into(),
        crates: crate_versions(),
        env: env.cloned(),
        files,
    };
    write_json(&dir.join(MANIFEST), &manifest)
}

/// Checks the checkpoint in `dir` against its manifest: every file listed there present with
/// the sha256 it was written with. A checkpoint without a manifest (written before them) is
/// refused unless [`ALLOW_UNVERIFIED_VAR`] is 1, then loaded with a warning.
pub fn verify(dir: &Path) -> anyhow::Result<()> {
    let path = dir.join(MANIFEST);
    let text = match std::fs::read(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound && dir.is_dir() => {
            let weights = std::fs::read_dir(dir)?
                .filter_map(Result::ok)
                .any(|e| e.path().extension().is_some_and(|x| x == "safetensors"));
            anyhow::ensure!(
                weights,
                "{} is not a checkpoint directory (no {MANIFEST}, no weights)",
                dir.display()
            );
            if std::env::var(ALLOW_UNVERIFIED_VAR).is_ok_and(|v| v == "1") {
                eprintln!(
                    "warning: {} has no {MANIFEST}; loaded unverified ({ALLOW_UNVERIFIED_VAR}=1)",
                    dir.display()
                );
                return Ok(());
            }
            anyhow::bail!(
                "{} has no {MANIFEST}: it cannot be checked (a checkpoint written before \
                 checkpoints carried one?); set {ALLOW_UNVERIFIED_VAR}=1 to load it unverified",
                dir.display()
            );
        }
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let manifest = read_manifest(&path, &text)?;
    for (name, want) in &manifest.files {
        // Checkpoints are flat: a name that leads out of the directory is not one of its files.
        anyhow::ensure!(
            !name.is_empty() && !name.contains(['/', '\\']) && name != ".." && name != ".",
            "{}: the manifest lists `{name}`, not a file name in the directory",
            path.display()
        );
        let file = dir.join(name);
        anyhow::ensure!(
            file.is_file(),
            "{}: {name} is missing (the manifest lists it)",
            dir.display()
        );
        let got = sha256_of(&file)?;
        anyhow::ensure!(
            &got == want,
            "{}: {name} does not match its sha256 in {MANIFEST} (changed or corrupted since it \
             was written)",
            dir.display()
        );
    }
    Ok(())
}

fn read_manifest(path: &Path, text: &[u8]) -> anyhow::Result<Manifest> {
    let manifest: Manifest = serde_json::from_slice(text)
        .with_context(|| format!("{}: not a checkpoint manifest", path.display()))?;
    anyhow::ensure!(
        (1..=MANIFEST_FORMAT).contains(&manifest.format),
        "{}: manifest format {} (this build reads 1 to {MANIFEST_FORMAT})",
        path.display(),
        manifest.format
    );
    Ok(manifest)
}

/// Refuses the checkpoint in `dir` for environments of `spec` when its manifest records
/// another spec: a checkpoint of another map, or of an environment whose observations,
/// actions or safety kinds have changed since it was trained. A manifest without a spec
/// (format 1, or sealed without one), or no manifest, has nothing to compare.
pub fn check_env(dir: &Path, spec: &EnvSpec) -> anyhow::Result<()> {
    let path = dir.join(MANIFEST);
    let text = match std::fs::read(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let Some(env) = read_manifest(&path, &text)?.env else {
        return Ok(());
    };
    anyhow::ensure!(
        env.id == spec.id,
        "the checkpoint in {} was trained on {}, not {}",
        dir.display(),
        env.id,
        spec.id
    );
    anyhow::ensure!(
        &env == spec,
        "the checkpoint in {} was trained on {} when its spec was another: it differs from \
         today's at `{}` (the environment has changed since)",
        dir.display(),
        env.id,
        differs_at(&env, spec)?
    );
    Ok(())
}

/// Writes `value` as pretty JSON to `path` through a temporary file and a rename.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> anyhow::Result<()> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(value)?)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Refuses an `out` that already holds a run (its metrics, config or checkpoint), so that a
/// command never writes over what another run made.
pub fn ensure_fresh(out: &Path) -> anyhow::Result<()> {
    let held = ["metrics.jsonl", "config.json", "checkpoint"]
        .into_iter()
        .find(|name| out.join(name).exists());
    if let Some(name) = held {
        anyhow::bail!(
            "{} already holds a run (its {name}): choose another `out` (--set 'out=\"...\"')",
            out.display()
        );
    }
    Ok(())
}

/// What `--resume` continues in `out`: `true`, the checkpoint `ckpt`; `false` when the run
/// stopped before its first checkpoint (killed early), so it starts again from the beginning,
/// over files only the same run wrote: `out/config.json`, when there, must be `config`.
/// `command` names the command in the errors.
pub fn resume_from<T: Serialize + serde::de::DeserializeOwned + PartialEq>(
    out: &Path,
    ckpt: &Path,
    config: &T,
    command: &str,
) -> anyhow::Result<bool> {
    if ckpt.exists() {
        return Ok(true);
    }
    let path = out.join("config.json");
    let fresh = match std::fs::read(&path) {
        Ok(bytes) => {
            // Compared as configs: JSON numbers of f32 fields do not round-trip as values.
            let theirs: T = serde_json::from_slice(&bytes).with_context(|| {
                format!("--resume: {} is not a `{command}` config", path.display())
            })?;
            if &theirs != config {
                let at = differs_at(&theirs, config)?;
                anyhow::bail!(
                    "--resume: {} holds no checkpoint, and its config.json is another run's \
                     (differs at {at}): no run of `{command}` with this config to continue there",
                    out.display()
                );
            }
            true
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            anyhow::ensure!(
                !out.join("metrics.jsonl").exists(),
                "--resume: {} holds metrics but no config.json and no checkpoint: not a run \
                 of `{command}` to continue",
                out.display()
            );
            false
        }
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    eprintln!(
        "note: {} holds no checkpoint {}: starting the run from the beginning",
        out.display(),
        if fresh {
            "yet (the run stopped before its first)"
        } else {
            "or run"
        }
    );
    Ok(false)
}

/// The dotted key of the first place two configs differ, as JSON.
pub fn differs_at<T: Serialize>(a: &T, b: &T) -> anyhow::Result<String> {
    let (a, b) = (serde_json::to_value(a)?, serde_json::to_value(b)?);
    Ok(first_difference(&a, &b, String::new()).unwrap_or_default())
}

/// The dotted key under `at` of the first place two JSON values differ.
fn first_difference(a: &serde_json::Value, b: &serde_json::Value, at: String) -> Option<String> {
    match (a, b) {
        (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
            let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
            keys.sort();
            keys.dedup();
            keys.into_iter().find_map(|k| {
                let key = if at.is_empty() {
                    k.clone()
                } else {
                    format!("{at}.{k}")
                };
                match (x.get(k), y.get(k)) {
                    (Some(p), Some(q)) => first_difference(p, q, key),
                    _ => Some(key),
                }
            })
        }
        _ if a != b => Some(at),
        _ => None,
    }
}

/// Opens an online learner's run directory `out` (its `checkpoint/`, `config.json` and
/// `metrics.jsonl`): refuses one that holds a run unless `resume`, puts back a checkpoint a
/// kill left half-replaced, and with `resume` (and a checkpoint to resume from) loads it with
/// `load`, which returns what the run goes on from and its env steps, after which the metrics
/// are cut. Writes `config` (its `total_env_steps` perhaps raised) and returns the loaded
/// state and the metrics file, opened to append.
pub fn open_online_run<T, S>(
    out: &Path,
    resume: bool,
    config: &T,
    load: impl FnOnce(&Path) -> anyhow::Result<(S, u64)>,
) -> anyhow::Result<(Option<S>, std::fs::File)>
where
    T: Serialize + serde::de::DeserializeOwned + PartialEq,
{
    let ckpt = out.join("checkpoint");
    if !resume {
        ensure_fresh(out)?;
    }
    std::fs::create_dir_all(out)?;
    recover(&ckpt)?;
    let resume = resume && resume_from(out, &ckpt, config, "train")?;
    let metrics_path = out.join("metrics.jsonl");
    let saved = if resume {
        let (saved, env_steps) = load(&ckpt)?;
        truncate_metrics(&metrics_path, "env_steps", env_steps)?;
        Some(saved)
    } else {
        std::fs::write(&metrics_path, b"")?;
        None
    };
    write_json(&out.join("config.json"), config)?;
    let metrics = std::fs::OpenOptions::new()
        .append(true)
        .open(&metrics_path)
        .with_context(|| format!("opening {}", metrics_path.display()))?;
    Ok((saved, metrics))
}

/// Keeps the lines of the metrics file `path` whose `key` is at most `upto` (a resumed run
/// writes again what followed its checkpoint), through a temporary file and a rename. A
/// missing file is an empty one; an unreadable file, or a line that is not JSON, is an error
/// that leaves the file as it was.
pub fn truncate_metrics(path: &Path, key: &str, upto: u64) -> anyhow::Result<()> {
    let text = match std::fs::read_to_string(path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let mut kept = String::with_capacity(text.len());
    for (n, line) in text.lines().enumerate() {
        let value: serde_json::Value = serde_json::from_str(line).with_context(|| {
            format!(
                "{} line {}: not a metrics line; the file is left as it is",
                path.display(),
                n + 1
            )
        })?;
        if value
            .get(key)
            .and_then(serde_json::Value::as_u64)
            .is_some_and(|v| v <= upto)
        {
            kept.push_str(line);
            kept.push('\n');
        }
    }
    let tmp = path.with_extension("jsonl.tmp");
    std::fs::write(&tmp, kept).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Replaces the directory `dir` by what `fill` writes into a fresh one beside it, with its
/// [`MANIFEST`] (for environments of `env`) written last: a crash leaves either the old directory or the new one complete
/// (`dir.old` while they swap, which [`recover`] puts back).
pub fn replace_dir(
    dir: &Path,
    env: Option<&EnvSpec>,
    fill: impl FnOnce(&Path) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let tmp = dir.with_extension("tmp");
    let old = dir.with_extension("old");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    fill(&tmp)?;
    write_manifest(&tmp, env)?;
    if dir.exists() {
        let _ = std::fs::remove_dir_all(&old);
        std::fs::rename(dir, &old).with_context(|| format!("moving {} aside", dir.display()))?;
    }
    std::fs::rename(&tmp, dir).with_context(|| format!("moving the new {} in", dir.display()))?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// After a crash between the two renames of [`replace_dir`], puts the complete old directory
/// back; after one while the old directory was being removed (the new one already in
/// place), removes what is left of it.
pub fn recover(dir: &Path) -> anyhow::Result<()> {
    let old = dir.with_extension("old");
    if !old.exists() {
        return Ok(());
    }
    if dir.exists() {
        std::fs::remove_dir_all(&old)
            .with_context(|| format!("removing the stale {}", old.display()))?;
    } else {
        std::fs::rename(&old, dir)?;
    }
    Ok(())
}

/// The JSON trainer state `file` of the checkpoint in `dir`; `what` names its kind in errors
/// (`MADDPG`), `resume` the command that continues such a run.
pub fn read_trainer_state<T: serde::de::DeserializeOwned>(
    dir: &Path,
    file: &str,
    what: &str,
    resume: &str,
) -> anyhow::Result<T> {
    let path = dir.join(file);
    let bytes = std::fs::read(&path).with_context(|| {
        format!(
            "{}: not a {what} checkpoint (no {file}): `{resume}` continues a run of its command",
            dir.display()
        )
    })?;
    serde_json::from_slice(&bytes)
        .with_context(|| format!("{}: not a {what} trainer state", path.display()))
}

/// Refuses to resume the run of the checkpoint in `dir`, started with `saved`, with another
/// `config`; `saved` already carries `config`'s value of the one field that may change.
pub fn ensure_same_config<T: Serialize + PartialEq>(
    dir: &Path,
    saved: &T,
    config: &T,
    may_change: &str,
) -> anyhow::Result<()> {
    if saved != config {
        anyhow::bail!(
            "{}: the run was started with another config (it differs at {}); resume with the \
             same one (only `{may_change}` may change)",
            dir.display(),
            differs_at(saved, config)?
        );
    }
    Ok(())
}

/// Writes each named optimiser's moments to `path` as `{name}.m` and `{name}.v`.
pub fn save_moments(path: &Path, opts: &[(String, &madt_model::FlatAdamW)]) -> anyhow::Result<()> {
    use candle_core::{Device, Tensor};
    let mut moments = std::collections::HashMap::new();
    for (name, opt) in opts {
        let (m, v) = opt.moments();
        moments.insert(
            format!("{name}.m"),
            Tensor::from_slice(m, m.len(), &Device::Cpu)?,
        );
        moments.insert(
            format!("{name}.v"),
            Tensor::from_slice(v, v.len(), &Device::Cpu)?,
        );
    }
    candle_core::safetensors::save(&moments, path)?;
    Ok(())
}

/// Reads what [`save_moments`] wrote to `path` into each named optimiser, with its step
/// count; refuses a missing or mis-sized moment.
pub fn load_moments<'a>(
    path: &Path,
    opts: impl IntoIterator<Item = (String, &'a mut madt_model::FlatAdamW)>,
    steps: &[u64],
) -> anyhow::Result<()> {
    let moments = candle_core::safetensors::load(path, &candle_core::Device::Cpu)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let read = |name: &str| -> anyhow::Result<Vec<f32>> {
        moments
            .get(name)
            .with_context(|| format!("{}: no tensor `{name}`", path.display()))?
            .flatten_all()?
            .to_vec1::<f32>()
            .with_context(|| format!("{}: `{name}`", path.display()))
    };
    for ((name, opt), steps) in opts.into_iter().zip(steps) {
        opt.load_moments(
            &read(&format!("{name}.m"))?,
            &read(&format!("{name}.v"))?,
            *steps,
        )
        .with_context(|| format!("{}: `{name}`", path.display()))?;
    }
    Ok(())
}

/// A ChaCha12 stream's seed, stream and position.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RngState {
    seed: [u8; 32],
    stream: u64,
    /// The position in 32-bit words (a u128: JSON holds it as a string).
    word_pos: String,
}

impl RngState {
    /// Where `rng` stands.
    pub fn of(rng: &ChaCha12Rng) -> Self {
        Self {
            seed: rng.get_seed(),
            stream: rng.get_stream(),
            word_pos: rng.get_word_pos().to_string(),
        }
    }

    /// The stream again, where it stood.
    pub fn rng(&self) -> anyhow::Result<ChaCha12Rng> {
        use rand::SeedableRng;
        let mut rng = ChaCha12Rng::from_seed(self.seed);
        rng.set_stream(self.stream);
        rng.set_word_pos(
            self.word_pos
                .parse()
                .with_context(|| format!("rng.word_pos `{}` is not a number", self.word_pos))?,
        );
        Ok(rng)
    }
}

/// A replay ring's file as its `load` reads it: named tensors of one row per slot.
pub(crate) struct RingTensors {
    tensors: std::collections::HashMap<String, candle_core::Tensor>,
    rows: usize,
    path: std::path::PathBuf,
}

impl RingTensors {
    /// The `count` tensors of the file `path`, whose `rows_of` tensor's rows are the slots
    /// held; refuses another count, more than `capacity` rows, or a `next` slot (where the
    /// ring writes next) that does not fit them. `what` names the ring in errors.
    pub(crate) fn load(
        path: &Path,
        count: usize,
        rows_of: &str,
        (capacity, next): (usize, usize),
        what: &str,
    ) -> anyhow::Result<Self> {
        let tensors = candle_core::safetensors::load(path, &candle_core::Device::Cpu)
            .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        anyhow::ensure!(
            tensors.len() == count,
            "{}: {} tensors, {what} has {count}",
            path.display(),
            tensors.len()
        );
        let rows = tensors
            .get(rows_of)
            .with_context(|| format!("{}: no `{rows_of}`", path.display()))?
            .dim(0)?;
        anyhow::ensure!(
            rows <= capacity && next < capacity && (rows == capacity || next == rows),
            "{}: {rows} rows with the next at slot {next} do not fit {what} of {capacity}",
            path.display()
        );
        Ok(Self {
            tensors,
            rows,
            path: path.to_owned(),
        })
    }

    /// Slots held.
    pub(crate) fn rows(&self) -> usize {
        self.rows
    }

    /// The tensor `name`, which must be `[rows, width]`, flattened.
    pub(crate) fn read(&self, name: &str, width: usize) -> anyhow::Result<candle_core::Tensor> {
        let path = self.path.display();
        let t = self
            .tensors
            .get(name)
            .with_context(|| format!("{path}: no `{name}`"))?;
        anyhow::ensure!(
            t.dims() == [self.rows, width],
            "{path}: `{name}` is {:?}, not [{}, {width}]",
            t.dims(),
            self.rows
        );
        Ok(t.flatten_all()?)
    }
}

#[cfg(test)]
mod tests {
    use rand::{RngCore, SeedableRng};

    use super::*;

    #[test]
    fn a_directory_holding_a_run_is_refused() {
        let root = std::env::temp_dir().join(format!("so2-madt-fresh-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        assert!(ensure_fresh(&root).is_ok(), "a directory not there yet");
        std::fs::create_dir_all(&root).unwrap();
        std::fs::write(root.join("notes.txt"), b"mine").unwrap();
        assert!(ensure_fresh(&root).is_ok(), "a directory without a run");
        std::fs::write(root.join("metrics.jsonl"), b"{}\n").unwrap();
        let err = ensure_fresh(&root).unwrap_err().to_string();
        assert!(
            err.contains("already holds a run") && err.contains("metrics.jsonl"),
            "{err}"
        );
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn resume_continues_a_checkpoint_or_restarts_only_its_own_run() {
        let root = std::env::temp_dir().join(format!("so2-madt-resume-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let ckpt = root.join("checkpoint");
        let config = serde_json::json!({ "lr": 0.001, "out": "runs/a" });
        let resume = |c: &serde_json::Value| resume_from(&root, &ckpt, c, "pretrain");
        assert!(
            !resume(&config).unwrap(),
            "nothing there: from the beginning"
        );
        std::fs::create_dir_all(&root).unwrap();
        write_json(&root.join("config.json"), &config).unwrap();
        assert!(
            !resume(&config).unwrap(),
            "killed before its first checkpoint"
        );
        let other = serde_json::json!({ "lr": 0.01, "out": "runs/a" });
        let err = resume(&other).unwrap_err().to_string();
        assert!(err.contains("another run's (differs at lr)"), "{err}");
        std::fs::create_dir_all(&ckpt).unwrap();
        assert!(
            resume(&other).unwrap(),
            "a checkpoint: continued (and checked there)"
        );
        std::fs::remove_dir_all(&ckpt).unwrap();
        std::fs::write(root.join("config.json"), b"{ half a config").unwrap();
        let err = resume(&config).unwrap_err().to_string();
        assert!(err.contains("is not a `pretrain` config"), "{err}");
        std::fs::remove_file(root.join("config.json")).unwrap();
        std::fs::write(root.join("metrics.jsonl"), b"{}\n").unwrap();
        let err = resume(&config).unwrap_err().to_string();
        assert!(err.contains("not a run of `pretrain`"), "{err}");
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn metrics_are_kept_up_to_the_checkpoint_and_never_lost() {
        let root = std::env::temp_dir().join(format!("so2-madt-metrics-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let path = root.join("metrics.jsonl");
        truncate_metrics(&path, "step", 3).unwrap();
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            "",
            "missing: empty"
        );
        let lines = "{\"step\":1}\n{\"kind\":\"eval\",\"step\":3}\n{\"step\":5}\n";
        std::fs::write(&path, lines).unwrap();
        truncate_metrics(&path, "step", 3).unwrap();
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            "{\"step\":1}\n{\"kind\":\"eval\",\"step\":3}\n"
        );
        let broken = "{\"step\":1}\nnot json\n";
        std::fs::write(&path, broken).unwrap();
        let err = format!("{:#}", truncate_metrics(&path, "step", 3).unwrap_err());
        assert!(err.contains("line 2"), "{err}");
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            broken,
            "left as it was"
        );
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn checkpoints_are_verified_against_their_manifest() {
        let root = std::env::temp_dir().join(format!("so2-madt-manifest-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let dir = root.join("checkpoint");
        let spec = madt_envs::make_env("smac:3m").unwrap().spec().clone();
        replace_dir(&dir, Some(&spec), |d| {
            std::fs::write(d.join("model.safetensors"), [7u8; 64])?;
            Ok(std::fs::write(d.join("config.json"), b"{}")?)
        })
        .unwrap();
        verify(&dir).unwrap();
        let manifest: Manifest =
            serde_json::from_slice(&std::fs::read(dir.join(MANIFEST)).unwrap()).unwrap();
        assert_eq!(manifest.files.len(), 2, "{manifest:?}");
        assert_eq!(manifest.crates.len(), 7, "{manifest:?}");
        // The env it was written for, and no other.
        check_env(&dir, &spec).unwrap();
        let other = madt_envs::make_env("smac:8m").unwrap().spec().clone();
        let err = check_env(&dir, &other).unwrap_err().to_string();
        assert!(err.contains("trained on smac:3m, not smac:8m"), "{err}");
        let changed = EnvSpec {
            state_dim: spec.state_dim + 1,
            ..spec.clone()
        };
        let err = check_env(&dir, &changed).unwrap_err().to_string();
        assert!(err.contains("state_dim"), "{err}");
        // One byte flipped in the middle.
        let mut bytes = std::fs::read(dir.join("model.safetensors")).unwrap();
        bytes[32] ^= 1;
        std::fs::write(dir.join("model.safetensors"), &bytes).unwrap();
        let err = verify(&dir).unwrap_err().to_string();
        assert!(
            err.contains("model.safetensors") && err.contains("sha256"),
            "{err}"
        );
        bytes[32] ^= 1;
        std::fs::write(dir.join("model.safetensors"), &bytes).unwrap();
        verify(&dir).unwrap();
        // A manifest of a format this build does not read (a newer so2-madt's).
        let text = std::fs::read_to_string(dir.join(MANIFEST)).unwrap();
        let newer = text.replace("\"format\": 2", "\"format\": 3");
        assert_ne!(newer, text);
        std::fs::write(dir.join(MANIFEST), newer).unwrap();
        let err = verify(&dir).unwrap_err().to_string();
        assert!(err.contains("manifest format 3"), "{err}");
        // Format 1 (no crates, no env) is read, and has no spec to compare.
        let mut first: serde_json::Value = serde_json::from_str(&text).unwrap();
        let fields = first.as_object_mut().unwrap();
        fields.insert("format".into(), 1.into());
        fields.remove("crates");
        fields.remove("env");
        std::fs::write(dir.join(MANIFEST), first.to_string()).unwrap();
        verify(&dir).unwrap();
        check_env(&dir, &other).unwrap();
        std::fs::write(dir.join(MANIFEST), &text).unwrap();
        verify(&dir).unwrap();
        // A manifest that names a file outside the directory.
        let outside = text.replace("\"config.json\"", "\"../config.json\"");
        assert_ne!(outside, text);
        std::fs::write(dir.join(MANIFEST), outside).unwrap();
        let err = verify(&dir).unwrap_err().to_string();
        assert!(err.contains("not a file name"), "{err}");
        std::fs::write(dir.join(MANIFEST), &text).unwrap();
        std::fs::remove_file(dir.join("config.json")).unwrap();
        let err = verify(&dir).unwrap_err().to_string();
        assert!(err.contains("config.json is missing"), "{err}");
        std::fs::remove_file(dir.join(MANIFEST)).unwrap();
        let err = verify(&dir).unwrap_err().to_string();
        assert!(err.contains(ALLOW_UNVERIFIED_VAR), "{err}");
        assert!(verify(&root.join("none")).is_err(), "no directory at all");
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn replaces_whole_directories_and_recovers_a_half_swap() {
        let root = std::env::temp_dir().join(format!("so2-madt-run-dir-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let dir = root.join("checkpoint");
        replace_dir(&dir, None, |d| Ok(std::fs::write(d.join("a"), b"1")?)).unwrap();
        replace_dir(&dir, None, |d| Ok(std::fs::write(d.join("b"), b"2")?)).unwrap();
        assert!(!dir.join("a").exists() && dir.join("b").exists());
        // A failing writer leaves the old directory as it was.
        assert!(replace_dir(&dir, None, |_| anyhow::bail!("disk full")).is_err());
        assert!(dir.join("b").exists());
        // A crash between the renames.
        std::fs::rename(&dir, dir.with_extension("old")).unwrap();
        recover(&dir).unwrap();
        assert!(dir.join("b").exists());
        // A crash while the old directory was being removed: its remains go, the new stays.
        let old = dir.with_extension("old");
        std::fs::create_dir_all(&old).unwrap();
        std::fs::write(old.join("a"), b"1").unwrap();
        recover(&dir).unwrap();
        assert!(!old.exists() && dir.join("b").exists());
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn the_saved_stream_goes_on_where_it_stood_and_is_std_rngs() {
        // Runs from before checkpoints kept the stream drew from `StdRng`: the same numbers.
        let mut std = rand::rngs::StdRng::seed_from_u64(42);
        let mut rng = ChaCha12Rng::seed_from_u64(42);
        for _ in 0..37 {
            assert_eq!(std.next_u32(), rng.next_u32());
        }
        let text = serde_json::to_string(&RngState::of(&rng)).unwrap();
        let mut back = serde_json::from_str::<RngState>(&text)
            .unwrap()
            .rng()
            .unwrap();
        for _ in 0..100 {
            assert_eq!(back.next_u64(), rng.next_u64());
        }
    }
}
