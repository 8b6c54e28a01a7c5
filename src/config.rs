//! TOML run configs with `--set key=value` overrides.
//!
//! A config file is read into a TOML table, each override replaces one (dotted) key, and only
//! then is the table deserialised, with unknown keys rejected, so a typo in a file or in a
//! `--set` is an error that names the key instead of a silently ignored setting.

use std::path::Path;

use anyhow::{Context, bail};
use serde::de::DeserializeOwned;

/// Reads `path`, applies `sets` (`a.b.c=value`, the value in TOML syntax or else a bare
/// string) in order, and deserialises the result.
pub fn load<T: DeserializeOwned>(path: &Path, sets: &[String]) -> anyhow::Result<T> {
    with_sets(read_table(path)?, sets, &path.display().to_string())
}

/// [`load`] for a config embedded in the binary (`name` says which, in errors).
pub fn from_text<T: DeserializeOwned>(
    text: &str,
    name: &str,
    sets: &[String],
) -> anyhow::Result<T> {
    with_sets(parse_table(text, name)?, sets, name)
}

/// The TOML table of the file at `path`.
pub fn read_table(path: &Path) -> anyhow::Result<toml::Table> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read the config file", path.display()))?;
    parse_table(&text, &path.display().to_string())
}

/// The TOML table of `text` (`name` says where it came from, in errors).
pub fn parse_table(text: &str, name: &str) -> anyhow::Result<toml::Table> {
    toml::from_str(text).with_context(|| format!("{name}: not a valid TOML file"))
}

/// Applies `sets` to `table` in order and deserialises the result.
pub fn with_sets<T: DeserializeOwned>(
    mut table: toml::Table,
    sets: &[String],
    name: &str,
) -> anyhow::Result<T> {
    for set in sets {
        apply(&mut table, set)?;
    }
    from_table(table).with_context(|| format!("{name}: bad config"))
}

/// The (dotted) key a `key=value` override sets, as [`apply`] reads it.
pub fn set_key(set: &str) -> Option<&str> {
    set.split_once('=').map(|(k, _)| k.trim())
}

/// Deserialises a table into a config (unknown keys are errors if `T` denies them).
pub fn from_table<T: DeserializeOwned>(table: toml::Table) -> anyhow::Result<T> {
    Ok(toml::Value::Table(table).try_into::<T>()?)
}

/// Applies one `key=value` override to `table`, creating intermediate tables as needed.
pub fn apply(table: &mut toml::Table, set: &str) -> anyhow::Result<()> {
    let (Some(key), Some((_, raw))) = (set_key(set), set.split_once('=')) else {
        bail!("`--set {set}`: expected key=value, e.g. `--set train.epochs=3`");
    };
    let path: Vec<&str> = key.split('.').collect();
    if path.iter().any(|p| p.is_empty()) {
        bail!("`--set {set}`: empty key segment in `{key}`");
    }
    let value = parse_value(raw.trim());
    let (last, parents) = path.split_last().expect("split yields one segment");
    let mut at = table;
    for (i, p) in parents.iter().enumerate() {
        let entry = at
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        at = match entry {
            toml::Value::Table(t) => t,
            other => bail!(
                "`--set {set}`: `{}` is a {}, not a table",
                path[..=i].join("."),
                other.type_str()
            ),
        };
    }
    at.insert(last.to_string(), value);
    Ok(())
}

/// A value in TOML syntax (`3`, `1e-3`, `true`, `"x"`, `[1, 2]`, `{ kind = "fixed" }`), or
/// else the text as a string (`--set ablation=no_stg`).
fn parse_value(raw: &str) -> toml::Value {
    toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_owned()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        epochs: u32,
        #[serde(default)]
        lr: f64,
    }

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Outer {
        name: String,
        train: Inner,
    }

    fn table(text: &str) -> toml::Table {
        toml::from_str(text).unwrap()
    }

    #[test]
    fn overrides_replace_and_create_keys() {
        let mut t = table("name = \"a\"\n[train]\nepochs = 1\n");
        apply(&mut t, "train.epochs=3").unwrap();
        apply(&mut t, "train.lr = 1e-3").unwrap();
        apply(&mut t, "name=no_stg").unwrap();
        let c: Outer = from_table(t).unwrap();
        assert_eq!(
            c,
            Outer {
                name: "no_stg".into(),
                train: Inner {
                    epochs: 3,
                    lr: 1e-3
                }
            }
        );
    }

    #[test]
    fn bad_overrides_and_unknown_keys_are_errors_that_name_the_key() {
        let mut t = table("name = \"a\"\n[train]\nepochs = 1\n");
        assert!(apply(&mut t, "train.epochs").is_err());
        assert!(apply(&mut t, "name.x=1").is_err());
        assert!(apply(&mut t, "train..x=1").is_err());
        apply(&mut t, "train.epocs=2").unwrap();
        let e = from_table::<Outer>(t).unwrap_err().to_string();
        assert!(e.contains("epocs"), "{e}");
        let mut t = table("name = \"a\"\n[train]\nepochs = 1\n");
        apply(&mut t, "train.epochs=\"three\"").unwrap();
        let e = from_table::<Outer>(t).unwrap_err().to_string();
        assert!(
            e.contains("invalid type") && e.contains("train.epochs"),
            "a value of the wrong type names its key: {e}"
        );
    }
}
