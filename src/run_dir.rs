//! Writing run directories without ever leaving half a file or half a checkpoint behind.

use std::path::Path;

use anyhow::Context;
use serde::Serialize;

/// Writes `value` as pretty JSON to `path` through a temporary file and a rename.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> anyhow::Result<()> {
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(value)?)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// Replaces the directory `dir` by what `fill` writes into a fresh one beside it: a crash
/// leaves either the old directory or the new one complete (`dir.old` while they swap, which
/// [`recover`] puts back).
pub fn replace_dir(
    dir: &Path,
    fill: impl FnOnce(&Path) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let tmp = dir.with_extension("tmp");
    let old = dir.with_extension("old");
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    fill(&tmp)?;
    if dir.exists() {
        let _ = std::fs::remove_dir_all(&old);
        std::fs::rename(dir, &old).with_context(|| format!("moving {} aside", dir.display()))?;
    }
    std::fs::rename(&tmp, dir).with_context(|| format!("moving the new {} in", dir.display()))?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// After a crash between the two renames of [`replace_dir`], puts the complete old directory
/// back.
pub fn recover(dir: &Path) -> anyhow::Result<()> {
    let old = dir.with_extension("old");
    if !dir.exists() && old.exists() {
        std::fs::rename(&old, dir)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_whole_directories_and_recovers_a_half_swap() {
        let root = std::env::temp_dir().join(format!("so2-madt-run-dir-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let dir = root.join("checkpoint");
        replace_dir(&dir, |d| Ok(std::fs::write(d.join("a"), b"1")?)).unwrap();
        replace_dir(&dir, |d| Ok(std::fs::write(d.join("b"), b"2")?)).unwrap();
        assert!(!dir.join("a").exists() && dir.join("b").exists());
        // A failing writer leaves the old directory as it was.
        assert!(replace_dir(&dir, |_| anyhow::bail!("disk full")).is_err());
        assert!(dir.join("b").exists());
        // A crash between the renames.
        std::fs::rename(&dir, dir.with_extension("old")).unwrap();
        recover(&dir).unwrap();
        assert!(dir.join("b").exists());
        std::fs::remove_dir_all(&root).unwrap();
    }
}
