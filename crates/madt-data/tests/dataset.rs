//! The dataset format: round trips, atomic layout, and every kind of corruption refused.

mod common;

use madt_data::{DataError, Dataset, DatasetStats, format};
use proptest::prelude::*;
use sha2::{Digest, Sha256};

#[test]
fn round_trip_across_shards() {
    let (env, episodes) = common::episodes("3m", 20, 1);
    let dir = common::tempdir("round-trip");
    let m = common::write(&dir, &env, &episodes, 40_000);
    assert!(m.shards.len() > 1, "small shards split the data");
    assert_eq!(
        (m.episodes, m.steps),
        (20, episodes.iter().map(|e| e.len()).sum())
    );
    let data = Dataset::open(&dir).unwrap();
    assert_eq!(data.len(), 20);
    for (i, e) in episodes.iter().enumerate() {
        assert_eq!(&data.episode(i), e, "episode {i}");
    }
    assert!(!dir.join("manifest.tmp").exists());
    let stats = DatasetStats::compute(&data, None).unwrap();
    assert_eq!(stats.episodes, 20);
    assert!((stats.episode_return.mean - m.measured.return_mean).abs() < 1e-9);
    // Recording is deterministic by seed.
    assert_eq!(common::episodes("3m", 20, 1).1, episodes);
    assert_ne!(common::episodes("3m", 20, 2).1, episodes);
    // A directory with a dataset is not overwritten.
    let header = madt_data::DatasetHeader {
        env_spec: data.manifest().env_spec.clone(),
        quality: "x".into(),
        behaviour: data.manifest().behaviour.clone(),
        seed: 0,
    };
    assert!(matches!(
        madt_data::DatasetWriter::create(&dir, header, 1 << 20),
        Err(DataError::InvalidConfig(_))
    ));
}

fn corrupt_field(result: Result<Dataset, DataError>) -> (String, String) {
    match result {
        Err(DataError::Corrupt { file, field, .. }) => (
            file.file_name().unwrap().to_string_lossy().into_owned(),
            field,
        ),
        Err(other) => (String::new(), format!("{other}")),
        Ok(_) => panic!("a corrupt dataset was accepted"),
    }
}

/// Rewrites shard 0 with `edit` applied to its tensors and fixes the manifest's checksum, so
/// only the semantic checks stand between the edit and acceptance.
fn rewrite_shard(
    dir: &std::path::Path,
    edit: impl FnOnce(&mut Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)>),
) {
    let path = dir.join(format::shard_name(0));
    let bytes = std::fs::read(&path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut tensors: Vec<_> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    edit(&mut tensors);
    let views: Vec<_> = tensors
        .iter()
        .map(|(n, d, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap(),
            )
        })
        .collect();
    let out = safetensors::serialize(views, None).unwrap();
    std::fs::write(&path, &out).unwrap();
    let mpath = dir.join(format::MANIFEST);
    let mut m: madt_data::Manifest =
        serde_json::from_slice(&std::fs::read(&mpath).unwrap()).unwrap();
    m.shards[0].sha256 = Sha256::digest(&out)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    std::fs::write(&mpath, serde_json::to_vec(&m).unwrap()).unwrap();
}

#[test]
fn each_defect_is_named() {
    let (env, episodes) = common::episodes("3m", 6, 3);
    let fresh = |name: &str| {
        let dir = common::tempdir(name);
        common::write(&dir, &env, &episodes, 1 << 30);
        dir
    };
    let shard = format::shard_name(0);
    let tensor = |t: &mut Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)>, name: &str| {
        t.iter().position(|x| x.0 == name).unwrap()
    };

    let dir = fresh("nan");
    rewrite_shard(&dir, |t| {
        let i = tensor(t, "reward");
        t[i].3[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    assert_eq!(
        corrupt_field(Dataset::open(&dir)),
        (shard.clone(), "reward".into())
    );

    let dir = fresh("missing");
    rewrite_shard(&dir, |t| {
        let i = tensor(t, "violations");
        t.remove(i);
    });
    assert_eq!(
        corrupt_field(Dataset::open(&dir)),
        (shard.clone(), "violations".into())
    );

    let dir = fresh("offsets");
    rewrite_shard(&dir, |t| {
        let i = tensor(t, "episode_offsets");
        t[i].3[8..16].copy_from_slice(&0u64.to_le_bytes());
    });
    assert_eq!(
        corrupt_field(Dataset::open(&dir)),
        (shard.clone(), "episode_offsets".into())
    );

    let dir = fresh("dtype");
    rewrite_shard(&dir, |t| {
        let i = tensor(t, "actions");
        t[i].1 = safetensors::Dtype::I32;
    });
    assert_eq!(
        corrupt_field(Dataset::open(&dir)),
        (shard.clone(), "actions".into())
    );

    let dir = fresh("masked");
    rewrite_shard(&dir, |t| {
        let i = tensor(t, "actions");
        t[i].3[0..4].copy_from_slice(&0u32.to_le_bytes()); // no-op is masked for a living agent
    });
    assert_eq!(
        corrupt_field(Dataset::open(&dir)),
        (shard.clone(), "actions".into())
    );

    let dir = fresh("extra");
    rewrite_shard(&dir, |t| {
        t.push(("secret".into(), safetensors::Dtype::U8, vec![1], vec![0]))
    });
    assert_eq!(
        corrupt_field(Dataset::open(&dir)),
        (shard.clone(), "secret".into())
    );

    let dir = fresh("checksum");
    let mut bytes = std::fs::read(dir.join(&shard)).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(dir.join(&shard), bytes).unwrap();
    assert_eq!(
        corrupt_field(Dataset::open(&dir)),
        (shard.clone(), "sha256".into())
    );

    let dir = fresh("schema");
    let mpath = dir.join(format::MANIFEST);
    let text = std::fs::read_to_string(&mpath)
        .unwrap()
        .replace("\"schema_version\": 1", "\"schema_version\": 7");
    std::fs::write(&mpath, text).unwrap();
    assert_eq!(
        corrupt_field(Dataset::open(&dir)),
        ("manifest.json".into(), "schema_version".into())
    );

    let dir = fresh("counts");
    let mpath = dir.join(format::MANIFEST);
    let mut m: madt_data::Manifest =
        serde_json::from_slice(&std::fs::read(&mpath).unwrap()).unwrap();
    m.steps += 1;
    std::fs::write(&mpath, serde_json::to_vec(&m).unwrap()).unwrap();
    assert_eq!(
        corrupt_field(Dataset::open(&dir)),
        ("manifest.json".into(), "episodes".into())
    );

    let dir = fresh("gone");
    std::fs::remove_file(dir.join(&shard)).unwrap();
    assert!(matches!(Dataset::open(&dir), Err(DataError::Io { .. })));
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    /// Random byte flips and truncations of a shard or the manifest: never a panic, never a
    /// silent acceptance of changed shard bytes.
    #[test]
    fn corruption_is_always_refused(which in 0..2usize, flips in prop::collection::vec((any::<prop::sample::Index>(), 1u8..=255), 0..4), cut in any::<Option<prop::sample::Index>>()) {
        prop_assume!(!flips.is_empty() || cut.is_some());
        let (env, episodes) = common::episodes("3m", 3, 9);
        let dir = common::tempdir(&format!("fuzz-{which}-{}", flips.len()));
        common::write(&dir, &env, &episodes, 1 << 30);
        let path = if which == 0 { dir.join(format::shard_name(0)) } else { dir.join(format::MANIFEST) };
        let mut bytes = std::fs::read(&path).unwrap();
        let original = bytes.clone();
        for (at, x) in &flips {
            let i = at.index(bytes.len());
            bytes[i] ^= x;
        }
        if let Some(at) = cut {
            bytes.truncate(at.index(bytes.len()));
        }
        std::fs::write(&path, &bytes).unwrap();
        let result = std::panic::catch_unwind(|| Dataset::open(&dir));
        prop_assert!(result.is_ok(), "the reader panicked");
        let opened = result.unwrap();
        if which == 0 && bytes != original {
            prop_assert!(opened.is_err(), "a changed shard was accepted");
        }
        if let Ok(data) = opened {
            // A manifest edit that still parses and validates must describe the same data.
            prop_assert_eq!(data.len(), 3);
            for (i, e) in episodes.iter().enumerate() {
                prop_assert_eq!(&data.episode(i), e);
            }
        }
    }
}
