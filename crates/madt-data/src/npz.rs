//! NumPy's `.npz` interop: a dataset as one archive of `.npy` arrays under D4RL's and DSRL's
//! key names, and such an archive back into a dataset.
//!
//! | key | dtype | shape |
//! | --- | --- | --- |
//! | `observations` | `<f4` | `[T, N, obs_dim]` |
//! | `states` | `<f4` | `[T, state_dim]` |
//! | `actions` | `<u4` / `<f4` | `[T, N]` / `[T, action_dim]` |
//! | `action_masks` | `|i1` | `[T, N, n_actions]` (discrete only) |
//! | `rewards` | `<f4` | `[T]` |
//! | `costs` | `<f4` | `[T, S]` |
//! | `terminals`, `timeouts` | `|b1` | `[T]` |
//! | `episode_starts` | `<i8` | `[E + 1]` |
//! | `won` | `|b1` | `[E]` |
//! | `manifest` | `|u1` | the dataset's `manifest.json`, UTF-8 |
//!
//! [`export`] writes exactly these (what `so2_madt.datasets.load` returns from Python, with
//! the manifest); `numpy.load` reads them with NumPy alone. [`import`] also takes archives
//! written elsewhere (`np.savez` or `np.savez_compressed`): without `manifest` the env spec is
//! given, without `episode_starts` episodes end at each `terminals | timeouts`, without `won`
//! none is won; floats may be `<f8`, integers any width, flags `|b1`, `|u1`, `|i1` or floats.
//! Every episode is validated as the writer validates collected ones.

use std::collections::BTreeMap;
use std::io::{Cursor, Read, Write};
use std::path::Path;

use madt_envs::EnvSpec;

use crate::format::{Behaviour, Manifest};
use crate::{
    DataError, Dataset, DatasetHeader, DatasetWriter, Episode, EpisodeActions, Result,
    write_atomically,
};

/// One array of a dataset under D4RL's key names.
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    /// The key (`observations`, `actions`, ...).
    pub name: &'static str,
    /// Its shape, row-major.
    pub shape: Vec<usize>,
    /// Its values.
    pub data: ArrayData,
}

/// The values of an [`Array`], in the dtype the key table gives.
#[derive(Debug, Clone, PartialEq)]
pub enum ArrayData {
    /// `float32`.
    F32(Vec<f32>),
    /// `uint32`.
    U32(Vec<u32>),
    /// `int8`.
    I8(Vec<i8>),
    /// `int64`.
    I64(Vec<i64>),
    /// `bool`.
    Bool(Vec<bool>),
}

/// The dataset's arrays under the key table's names and dtypes (all but `manifest`), its
/// columns moved where the dtypes agree (the masks and flags are converted).
pub fn arrays(dataset: Dataset) -> (Manifest, Vec<Array>) {
    let (manifest, c, episodes) = dataset.into_parts();
    let d = manifest.dims;
    let t = c.reward.len();
    let (n, s) = (d.n_agents, d.n_safety);
    let array = |name, shape, data| Array { name, shape, data };
    let flags = |v: Vec<u8>| ArrayData::Bool(v.into_iter().map(|x| x != 0).collect());
    let mut out = vec![
        array("observations", vec![t, n, d.obs_dim], ArrayData::F32(c.obs)),
        array("states", vec![t, d.state_dim], ArrayData::F32(c.state)),
    ];
    if d.discrete {
        out.push(array("actions", vec![t, n], ArrayData::U32(c.actions_u32)));
        let masks = c.avail.into_iter().map(|x| x as i8).collect();
        out.push(array(
            "action_masks",
            vec![t, n, d.action_dim],
            ArrayData::I8(masks),
        ));
    } else {
        out.push(array(
            "actions",
            vec![t, d.action_dim],
            ArrayData::F32(c.actions_f32),
        ));
    }
    let mut starts: Vec<i64> = episodes.iter().map(|e| e.start as i64).collect();
    starts.push(t as i64);
    let won = episodes.iter().map(|e| e.won).collect::<Vec<_>>();
    out.extend([
        array("rewards", vec![t], ArrayData::F32(c.reward)),
        array("costs", vec![t, s], ArrayData::F32(c.violations)),
        array("terminals", vec![t], flags(c.terminated)),
        array("timeouts", vec![t], flags(c.truncated)),
        array("episode_starts", vec![starts.len()], ArrayData::I64(starts)),
        array("won", vec![won.len()], ArrayData::Bool(won)),
    ]);
    (manifest, out)
}

/// Writes `dataset` to `path` as an `.npz` archive (uncompressed, as `np.savez`), atomically.
/// Refuses a `path` that exists.
pub fn export(dataset: &Dataset, path: &Path) -> Result<()> {
    if path.exists() {
        return Err(DataError::InvalidConfig(format!(
            "{} exists; choose another file or delete it",
            path.display()
        )));
    }
    let (manifest, arrays) = arrays(dataset.clone());
    let manifest = serde_json::to_vec_pretty(&manifest)
        .map_err(|e| DataError::Structure(format!("serialising the manifest: {e}")))?;
    let fail = |e: zip::result::ZipError| DataError::Structure(format!("writing the npz: {e}"));
    let mut zip = zip::ZipWriter::new(Cursor::new(Vec::new()));
    let entries = arrays
        .into_iter()
        .map(|a| {
            let (descr, bytes) = match a.data {
                ArrayData::F32(v) => ("<f4", le_bytes(&v)),
                ArrayData::U32(v) => ("<u4", le_bytes(&v)),
                ArrayData::I8(v) => ("|i1", le_bytes(&v)),
                ArrayData::I64(v) => ("<i8", le_bytes(&v)),
                ArrayData::Bool(v) => ("|b1", v.into_iter().map(u8::from).collect()),
            };
            (a.name, descr, a.shape, bytes)
        })
        .chain([("manifest", "|u1", vec![manifest.len()], manifest)]);
    for (name, descr, shape, data) in entries {
        let npy = npy_bytes(descr, &shape, &data);
        let options = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored)
            .large_file(npy.len() as u64 >= u32::MAX as u64);
        zip.start_file(format!("{name}.npy"), options)
            .map_err(fail)?;
        zip.write_all(&npy).map_err(|e| DataError::io(path, e))?;
    }
    let bytes = zip.finish().map_err(fail)?.into_inner();
    write_atomically(path, &bytes)
}

/// Reads the `.npz` archive `path` and writes its episodes as a dataset in `out` (which must
/// not hold one), in shards of `max_shard_bytes`. `spec` is the environment's, needed when the
/// archive has no `manifest` and checked against it when it has one. Returns the new manifest.
pub fn import(
    path: &Path,
    spec: Option<&EnvSpec>,
    out: &Path,
    max_shard_bytes: usize,
) -> Result<Manifest> {
    let mut arrays = read_npz(path)?;
    let corrupt = |field: &str, reason: String| DataError::corrupt(path, field, reason);
    let header = match (arrays.remove("manifest"), spec) {
        (Some(m), spec) => {
            let manifest: Manifest =
                serde_json::from_slice(&m.data).map_err(|e| corrupt("manifest", e.to_string()))?;
            if let Some(spec) = spec
                && spec != &manifest.env_spec
            {
                return Err(corrupt(
                    "manifest",
                    format!(
                        "the archive's env spec ({}) is not the one given ({})",
                        manifest.env_spec.id, spec.id
                    ),
                ));
            }
            DatasetHeader {
                env_spec: manifest.env_spec,
                quality: manifest.quality,
                behaviour: manifest.behaviour,
                seed: manifest.seed,
            }
        }
        (None, Some(spec)) => DatasetHeader {
            env_spec: spec.clone(),
            quality: "imported".into(),
            behaviour: Behaviour {
                policy: "imported".into(),
                params: serde_json::json!({
                    "file": path.file_name().map(|f| f.to_string_lossy().into_owned()),
                }),
            },
            seed: 0,
        },
        (None, None) => {
            return Err(corrupt(
                "manifest",
                "the archive has no manifest: give the environment it was recorded on".into(),
            ));
        }
    };
    let d = header.dims();
    let mut take = |name: &str| {
        arrays
            .remove(name)
            .ok_or_else(|| corrupt(name, "missing".into()))
    };
    let rewards = take("rewards")?;
    let [t] = rewards.shape[..] else {
        return Err(corrupt(
            "rewards",
            format!("shape {:?}, expected [T]", rewards.shape),
        ));
    };
    let rewards = rewards.floats(path, "rewards")?;
    let (n, s) = (d.n_agents, d.n_safety);
    let obs = take("observations")?.shaped(path, "observations", &[t, n, d.obs_dim])?;
    let obs = obs.floats(path, "observations")?;
    let state = take("states")?.shaped(path, "states", &[t, d.state_dim])?;
    let state = state.floats(path, "states")?;
    let costs = take("costs")?.shaped(path, "costs", &[t, s])?;
    let costs = costs.floats(path, "costs")?;
    let terminated = take("terminals")?.shaped(path, "terminals", &[t])?;
    let terminated = terminated.flags(path, "terminals")?;
    let truncated = take("timeouts")?.shaped(path, "timeouts", &[t])?;
    let truncated = truncated.flags(path, "timeouts")?;
    let (actions_u32, actions_f32, avail) = if d.discrete {
        let a = take("actions")?.shaped(path, "actions", &[t, n])?;
        let m = take("action_masks")?.shaped(path, "action_masks", &[t, n, d.action_dim])?;
        (
            a.indices(path, "actions")?,
            Vec::new(),
            m.flags(path, "action_masks")?,
        )
    } else {
        let a = take("actions")?.shaped(path, "actions", &[t, d.action_dim])?;
        (Vec::new(), a.floats(path, "actions")?, Vec::new())
    };
    let starts = match arrays.remove("episode_starts") {
        Some(a) if a.shape.len() != 1 => {
            return Err(corrupt(
                "episode_starts",
                format!("shape {:?}, expected [E + 1]", a.shape),
            ));
        }
        Some(a) => a
            .integers(path, "episode_starts")?
            .into_iter()
            .map(|x| usize::try_from(x).map_err(|_| corrupt("episode_starts", format!("{x}"))))
            .collect::<Result<Vec<_>>>()?,
        None => {
            let mut starts = vec![0];
            for i in 0..t {
                if terminated[i] != 0 || truncated[i] != 0 {
                    starts.push(i + 1);
                }
            }
            if starts.last() != Some(&t) {
                starts.push(t);
            }
            starts
        }
    };
    if starts.first() != Some(&0)
        || starts.last() != Some(&t)
        || starts.windows(2).any(|w| w[0] >= w[1])
    {
        return Err(corrupt(
            "episode_starts",
            format!("must rise strictly from 0 to the {t} steps"),
        ));
    }
    let episodes = starts.len() - 1;
    let won = match arrays.remove("won") {
        Some(a) => a.shaped(path, "won", &[episodes])?.flags(path, "won")?,
        None => vec![0; episodes],
    };
    let mut writer = DatasetWriter::create(out, header, max_shard_bytes)?;
    let rows = |v: &[f32], per: usize, a: usize, b: usize| v[a * per..b * per].to_vec();
    for (e, w) in starts.windows(2).enumerate() {
        let (a, b) = (w[0], w[1]);
        let episode = Episode {
            dims: d,
            obs: rows(&obs, n * d.obs_dim, a, b),
            state: rows(&state, d.state_dim, a, b),
            actions: if d.discrete {
                EpisodeActions::Discrete(actions_u32[a * n..b * n].to_vec())
            } else {
                EpisodeActions::Continuous(rows(&actions_f32, d.action_dim, a, b))
            },
            avail: if d.discrete {
                avail[a * n * d.action_dim..b * n * d.action_dim].to_vec()
            } else {
                Vec::new()
            },
            reward: rewards[a..b].to_vec(),
            violations: rows(&costs, s, a, b),
            terminated: terminated[a..b].to_vec(),
            truncated: truncated[a..b].to_vec(),
            won: won[e] != 0,
        };
        writer.push(&episode).map_err(|err| {
            corrupt(
                "episodes",
                format!("episode {e} (steps {a}..{b}) is not valid: {err}"),
            )
        })?;
    }
    writer.finish()
}

/// One `.npy` array: its dtype descriptor, shape and little-endian bytes.
#[derive(Debug)]
struct Npy {
    descr: String,
    shape: Vec<usize>,
    data: Vec<u8>,
}

impl Npy {
    fn shaped(self, file: &Path, name: &str, shape: &[usize]) -> Result<Self> {
        if self.shape != shape {
            return Err(DataError::corrupt(
                file,
                name,
                format!("shape {:?}, expected {shape:?}", self.shape),
            ));
        }
        Ok(self)
    }

    fn kind_error(&self, file: &Path, name: &str, wanted: &str) -> DataError {
        DataError::corrupt(
            file,
            name,
            format!("dtype `{}` where {wanted} were expected", self.descr),
        )
    }

    fn floats(&self, file: &Path, name: &str) -> Result<Vec<f32>> {
        match self.descr.as_str() {
            "<f4" => Ok(from_le(&self.data, f32::from_le_bytes)),
            // Narrowed as the writer stores them: f32.
            "<f8" => Ok(from_le(&self.data, f64::from_le_bytes)
                .into_iter()
                .map(|x| x as f32)
                .collect()),
            _ => Err(self.kind_error(file, name, "floats (<f4, <f8)")),
        }
    }

    fn integers(&self, file: &Path, name: &str) -> Result<Vec<i128>> {
        let d = &self.data;
        let v = match self.descr.as_str() {
            "|i1" => d.iter().map(|&b| i128::from(b as i8)).collect(),
            "|u1" | "|b1" => d.iter().map(|&b| i128::from(b)).collect(),
            "<u2" => widen(d, u16::from_le_bytes),
            "<i2" => widen(d, i16::from_le_bytes),
            "<u4" => widen(d, u32::from_le_bytes),
            "<i4" => widen(d, i32::from_le_bytes),
            "<u8" => widen(d, u64::from_le_bytes),
            "<i8" => widen(d, i64::from_le_bytes),
            _ => return Err(self.kind_error(file, name, "integers")),
        };
        Ok(v)
    }

    fn indices(&self, file: &Path, name: &str) -> Result<Vec<u32>> {
        self.integers(file, name)?
            .into_iter()
            .enumerate()
            .map(|(i, x)| {
                u32::try_from(x).map_err(|_| {
                    DataError::corrupt(file, name, format!("value {x} at {i} is not an index"))
                })
            })
            .collect()
    }

    /// 0/1 flags from booleans, integers or floats (D4RL stores `terminals` as floats).
    fn flags(&self, file: &Path, name: &str) -> Result<Vec<u8>> {
        let values: Vec<f64> = if self.descr.starts_with("<f") {
            self.floats(file, name)?
                .into_iter()
                .map(f64::from)
                .collect()
        } else {
            self.integers(file, name)?
                .into_iter()
                .map(|x| x as f64)
                .collect()
        };
        values
            .into_iter()
            .enumerate()
            .map(|(i, x)| match x {
                0.0 => Ok(0),
                1.0 => Ok(1),
                _ => Err(DataError::corrupt(
                    file,
                    name,
                    format!("value {x} at {i} is not a flag (0 or 1)"),
                )),
            })
            .collect()
    }
}

fn read_npz(path: &Path) -> Result<BTreeMap<String, Npy>> {
    let bytes = std::fs::read(path).map_err(|e| DataError::io(path, e))?;
    let corrupt = |field: &str, reason: String| DataError::corrupt(path, field, reason);
    let mut archive = zip::ZipArchive::new(Cursor::new(bytes))
        .map_err(|e| corrupt("archive", format!("not an npz (zip) archive: {e}")))?;
    let mut arrays = BTreeMap::new();
    for i in 0..archive.len() {
        let mut entry = archive
            .by_index(i)
            .map_err(|e| corrupt("archive", e.to_string()))?;
        let name = entry
            .name()
            .map_err(|e| corrupt("archive", format!("an entry's name: {e}")))?
            .into_owned();
        let Some(key) = name.strip_suffix(".npy") else {
            continue;
        };
        let mut raw = Vec::new();
        entry
            .read_to_end(&mut raw)
            .map_err(|e| corrupt(key, format!("reading the entry: {e}")))?;
        let npy = parse_npy(&raw).map_err(|reason| corrupt(key, reason))?;
        arrays.insert(key.to_owned(), npy);
    }
    Ok(arrays)
}

/// NumPy's `.npy` format, versions 1 to 3: magic, version, header length, a Python dict
/// literal with `descr`, `fortran_order` and `shape`, padding, then the data.
fn parse_npy(raw: &[u8]) -> std::result::Result<Npy, String> {
    if raw.len() < 10 || &raw[..6] != b"\x93NUMPY" {
        return Err("not an .npy array (no magic)".into());
    }
    let (len, start) = match raw[6] {
        1 => (u16::from_le_bytes([raw[8], raw[9]]) as usize, 10),
        2 | 3 if raw.len() >= 12 => (
            u32::from_le_bytes([raw[8], raw[9], raw[10], raw[11]]) as usize,
            12,
        ),
        2 | 3 => return Err("a truncated .npy header".into()),
        v => return Err(format!(".npy version {v} is not one of 1, 2, 3")),
    };
    let header = raw
        .get(start..start + len)
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or("a truncated or non-text .npy header")?;
    let value_of = |key: &str| -> std::result::Result<&str, String> {
        let at = header
            .find(&format!("'{key}':"))
            .ok_or(format!("the header has no `{key}`"))?;
        Ok(header[at + key.len() + 3..].trim_start())
    };
    let descr = value_of("descr")?;
    let descr = descr
        .strip_prefix('\'')
        .and_then(|d| d.split('\'').next())
        .ok_or("`descr` is not a string")?
        .to_owned();
    if value_of("fortran_order")?.starts_with("True") {
        return Err("Fortran-ordered arrays are not read: save it C-ordered".into());
    }
    let shape = value_of("shape")?;
    let inner = shape
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .ok_or("`shape` is not a tuple")?;
    let shape = inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| format!("shape entry `{s}`")))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let item = match descr.get(1..) {
        Some("f4" | "u4" | "i4") => 4,
        Some("f8" | "u8" | "i8") => 8,
        Some("u2" | "i2") => 2,
        Some("u1" | "i1" | "b1") => 1,
        _ => return Err(format!("dtype `{descr}` is not read")),
    };
    if item > 1 && descr.starts_with('>') {
        return Err(format!("big-endian dtype `{descr}` is not read"));
    }
    let data = &raw[start + len..];
    let bytes = (shape.iter())
        .try_fold(item, |acc: usize, &d| acc.checked_mul(d))
        .ok_or(format!("shape {shape:?} is too large"))?;
    if data.len() != bytes {
        return Err(format!(
            "{} data bytes for shape {shape:?} of `{descr}` ({bytes} expected)",
            data.len()
        ));
    }
    Ok(Npy {
        descr,
        shape,
        data: data.to_vec(),
    })
}

/// A `.npy` file: version 1.0, the header padded so the data starts at a multiple of 64.
fn npy_bytes(descr: &str, shape: &[usize], data: &[u8]) -> Vec<u8> {
    let dims = match shape {
        [one] => format!("({one},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {dims}, }}");
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat(unpadded.next_multiple_of(64) - unpadded));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

fn le_bytes<T: bytemuck::Pod>(values: &[T]) -> Vec<u8> {
    // x86-64 and aarch64, the targets this crate runs on, are little-endian.
    const { assert!(cfg!(target_endian = "little")) };
    bytemuck::cast_slice(values).to_vec()
}

/// Little-endian integers of any width, widened to `i128` (which holds them all).
fn widen<const N: usize, T: Into<i128>>(bytes: &[u8], f: fn([u8; N]) -> T) -> Vec<i128> {
    from_le(bytes, f).into_iter().map(Into::into).collect()
}

fn from_le<const N: usize, T>(bytes: &[u8], f: fn([u8; N]) -> T) -> Vec<T> {
    bytes
        .chunks_exact(N)
        .map(|c| f(c.try_into().expect("chunks of N")))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npy_round_trip_and_alignment() {
        let data: Vec<u8> = le_bytes(&[1.5f32, -2.0, 3.25, 0.0, 7.0, 8.0]);
        let npy = npy_bytes("<f4", &[2, 3], &data);
        let header_end = npy.len() - data.len();
        assert_eq!(header_end % 64, 0);
        assert_eq!(npy[header_end - 1], b'\n');
        let back = parse_npy(&npy).unwrap();
        assert_eq!(back.descr, "<f4");
        assert_eq!(back.shape, vec![2, 3]);
        assert_eq!(back.data, data);
        let one = parse_npy(&npy_bytes("|b1", &[4], &[0, 1, 1, 0])).unwrap();
        assert_eq!(one.shape, vec![4]);
        let scalar = parse_npy(&npy_bytes("<i8", &[], &le_bytes(&[5i64]))).unwrap();
        assert!(scalar.shape.is_empty());
    }

    #[test]
    fn bad_npy_is_refused_with_its_reason() {
        let good = npy_bytes("<f4", &[2], &le_bytes(&[1.0f32, 2.0]));
        assert!(
            parse_npy(&good[..good.len() - 1])
                .unwrap_err()
                .contains("data bytes")
        );
        assert!(
            parse_npy(b"PK\x03\x04 not npy")
                .unwrap_err()
                .contains("magic")
        );
        let mut fortran = good.clone();
        let at = good.windows(5).position(|w| w == b"False").unwrap();
        fortran[at..at + 5].copy_from_slice(b"True ");
        assert!(parse_npy(&fortran).unwrap_err().contains("Fortran"));
        let odd = npy_bytes("<c8", &[1], &[0; 8]);
        assert!(parse_npy(&odd).unwrap_err().contains("<c8"));
    }

    /// An archive of `.npy` entries, as `np.savez` writes one.
    fn archive(dir: &Path, entries: &[(&str, &str, Vec<usize>, Vec<u8>)]) -> std::path::PathBuf {
        let path = dir.join("a.npz");
        let mut zip = zip::ZipWriter::new(std::fs::File::create(&path).unwrap());
        for (name, descr, shape, data) in entries {
            zip.start_file(
                format!("{name}.npy"),
                zip::write::SimpleFileOptions::default(),
            )
            .unwrap();
            zip.write_all(&npy_bytes(descr, shape, data)).unwrap();
        }
        zip.finish().unwrap();
        path
    }

    #[test]
    fn misshapen_rewards_and_offsets_and_huge_shapes_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let spec = madt_envs::make_env("smac:3m").unwrap().spec().clone();
        let rewards = ("rewards", "<f4", vec![2, 1], le_bytes(&[0.0f32, 1.0]));
        let path = archive(dir.path(), &[rewards]);
        let err = import(&path, Some(&spec), &dir.path().join("out"), 1 << 20).unwrap_err();
        assert!(err.to_string().contains("expected [T]"), "{err}");
        let rewards = ("rewards", "<f4", vec![2], le_bytes(&[0.0f32, 1.0]));
        let t = 2;
        let (n, o, s) = (3, spec.obs_dim(), spec.state_dim);
        let a = spec.n_actions().unwrap();
        let entries = [
            rewards,
            (
                "observations",
                "<f4",
                vec![t, n, o],
                le_bytes(&vec![0f32; t * n * o]),
            ),
            ("states", "<f4", vec![t, s], le_bytes(&vec![0f32; t * s])),
            ("costs", "<f4", vec![t, 4], le_bytes(&vec![0f32; t * 4])),
            ("terminals", "|b1", vec![t], vec![0, 1]),
            ("timeouts", "|b1", vec![t], vec![0, 0]),
            ("actions", "<u4", vec![t, n], le_bytes(&vec![1u32; t * n])),
            ("action_masks", "|i1", vec![t, n, a], vec![1; t * n * a]),
            ("episode_starts", "<i8", vec![1, 2], le_bytes(&[0i64, 2])),
        ];
        let path = archive(dir.path(), &entries);
        let err = import(&path, Some(&spec), &dir.path().join("out"), 1 << 20).unwrap_err();
        assert!(err.to_string().contains("expected [E + 1]"), "{err}");
        // A header whose shape overflows the address space.
        let mut huge = npy_bytes("<f8", &[1 << 40, 1 << 40], &[]);
        assert!(parse_npy(&huge).unwrap_err().contains("too large"));
        huge.truncate(11);
        huge[6] = 2;
        assert!(parse_npy(&huge).unwrap_err().contains("truncated"));
    }

    #[test]
    fn flags_and_indices_convert_or_name_the_bad_value() {
        let file = Path::new("x.npz");
        let floats = Npy {
            descr: "<f8".into(),
            shape: vec![3],
            data: le_bytes(&[0.0f64, 1.0, 1.0]),
        };
        assert_eq!(floats.flags(file, "terminals").unwrap(), vec![0, 1, 1]);
        let half = Npy {
            descr: "<f4".into(),
            shape: vec![1],
            data: le_bytes(&[0.5f32]),
        };
        let err = half.flags(file, "terminals").unwrap_err().to_string();
        assert!(err.contains("x.npz") && err.contains("0.5"), "{err}");
        let negative = Npy {
            descr: "<i8".into(),
            shape: vec![2],
            data: le_bytes(&[3i64, -1]),
        };
        let err = negative.indices(file, "actions").unwrap_err().to_string();
        assert!(err.contains("-1 at 1"), "{err}");
        let signed = Npy {
            descr: "|i1".into(),
            shape: vec![2],
            data: vec![1, 0xFF],
        };
        assert_eq!(signed.integers(file, "m").unwrap(), vec![1, -1]);
    }
}
