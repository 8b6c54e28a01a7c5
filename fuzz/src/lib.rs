//! The fuzz targets' bodies: what so2-madt reads from disk or from a user, fed one input.
//! `fuzz_targets/*.rs` hand libFuzzer's inputs to them; the main package's
//! tests/fuzz_regressions.rs replays every input kept under `fuzz/regressions/` through the
//! same functions (it includes this file), so a crash once found stays fixed.
//!
//! A directory (a checkpoint, a dataset) is packed into one input, so that libFuzzer mutates
//! every file of it at once: a sequence of entries `[file u8][len u32 LE][len bytes]`, `file`
//! indexing the target's list of names (modulo its length); a later entry for the same file
//! replaces the earlier; a truncated last entry keeps the bytes there are. scripts/fuzz.sh
//! packs its seeds so.

use std::path::{Path, PathBuf};

use so2_madt::data::Dataset;
use so2_madt::run_dir;

/// The files of a checkpoint, as [`checkpoint`] unpacks them.
pub const CHECKPOINT_FILES: [&str; 5] = [
    "manifest.json",
    "config.json",
    "model.safetensors",
    "conditioning.json",
    "trainer.json",
];

/// The files of a dataset, as [`dataset`] unpacks them.
pub const DATASET_FILES: [&str; 3] = [
    "manifest.json",
    "episodes-00000.safetensors",
    "episodes-00001.safetensors",
];

/// A checkpoint directory as `evaluate`, `finetune` and `collect --policy` load it: the
/// manifest check, then (resealed, so that mutations reach them) the model's config and
/// weights, the conditioning and the trainer state's env. Any input may be refused; none may
/// panic.
pub fn checkpoint(data: &[u8]) {
    let scratch = scratch("checkpoint");
    let dir: &Path = &scratch;
    write(dir, &unpack(data, &CHECKPOINT_FILES));
    let _ = run_dir::verify(dir);
    if run_dir::write_manifest(dir, None).is_ok() && run_dir::verify(dir).is_ok() {
        let _ = so2_madt::model::load_checkpoint(dir, None, &candle_core::Device::Cpu);
        let _ = so2_madt::policy::Conditioning::load(dir);
        let _ = so2_madt::evaluate::env_of_checkpoint(dir);
    }
}

/// A dataset directory as `pretrain` and `dataset info` open it: the manifest, then (with
/// the shards' checksums rewritten to match, so that mutations reach them) every shard's
/// tensors. Any input may be refused; none may panic.
pub fn dataset(data: &[u8]) {
    let scratch = scratch("dataset");
    let dir: &Path = &scratch;
    let mut files = unpack(data, &DATASET_FILES);
    write(dir, &files);
    let _ = Dataset::open(dir);
    let manifest = files.iter().position(|(n, _)| *n == DATASET_FILES[0]);
    let resealed = manifest.and_then(|m| {
        let mut json: serde_json::Value = serde_json::from_slice(files[m].1).ok()?;
        for shard in json.get_mut("shards")?.as_array_mut()? {
            let name = shard.get("file")?.as_str()?.to_owned();
            let bytes = files
                .iter()
                .find(|(n, _)| *n == name)
                .map_or(&[][..], |f| f.1);
            shard["sha256"] = sha256_hex(bytes).into();
        }
        serde_json::to_vec(&json).ok()
    });
    if let (Some(m), Some(text)) = (manifest, resealed.as_ref()) {
        files[m].1 = text;
        write(dir, &files);
        let _ = Dataset::open(dir);
    }
}

/// A config file and its `--set` overrides as every command reads them: the input up to its
/// first NUL is the TOML text, each line after it an override; each config type is tried,
/// and validated where it has a `validate()`. Any input may be refused; none may panic.
pub fn config(data: &[u8]) {
    use so2_madt::config::from_text;
    let text = String::from_utf8_lossy(data);
    let (toml, sets) = text.split_once('\u{0}').unwrap_or((&text, ""));
    let sets: Vec<String> = sets.lines().map(str::to_owned).collect();
    if let Ok(c) = from_text::<so2_madt::pretrain::PretrainConfig>(toml, "fuzz", &sets) {
        let _ = c.validate();
    }
    if let Ok(c) = from_text::<so2_madt::mappo::MappoConfig>(toml, "fuzz", &sets) {
        let _ = c.validate();
    }
    let _ = from_text::<so2_madt::finetune::FinetuneConfig>(toml, "fuzz", &sets);
}

/// The files of `data` by name.
pub fn unpack<'a>(data: &'a [u8], names: &[&'a str]) -> Vec<(&'a str, &'a [u8])> {
    let mut files: Vec<(&str, &[u8])> = Vec::new();
    let mut rest = data;
    while let [file, tail @ ..] = rest {
        let name = names[usize::from(*file) % names.len()];
        let (len, tail) = match tail {
            [a, b, c, d, tail @ ..] => (u32::from_le_bytes([*a, *b, *c, *d]) as usize, tail),
            _ => (0, &[][..]),
        };
        let (bytes, tail) = tail.split_at(len.min(tail.len()));
        files.retain(|(n, _)| *n != name);
        files.push((name, bytes));
        rest = tail;
    }
    files
}

/// A scratch directory of this process (emptied for each input; [`Scratch`] removes it).
pub fn scratch(name: &str) -> Scratch {
    let dir = std::env::temp_dir().join(format!("so2-madt-fuzz-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("a scratch directory");
    Scratch(dir)
}

/// A scratch directory, removed when dropped.
pub struct Scratch(PathBuf);

impl std::ops::Deref for Scratch {
    type Target = Path;

    fn deref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Writes `files` into `dir`.
pub fn write(dir: &Path, files: &[(&str, &[u8])]) {
    for (name, bytes) in files {
        std::fs::write(dir.join(name), bytes).expect("a scratch file");
    }
}

/// The lowercase hex SHA-256 of `bytes`, as manifests write it.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}
