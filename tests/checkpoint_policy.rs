//! `collect --policy checkpoint:DIR`: a saved Decision Transformer records a valid dataset.

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use so2_madt::collect::{CollectConfig, PolicyName, Quality, collect};
use so2_madt::data::Dataset;
use so2_madt::envs::MultiAgentEnv;
use so2_madt::envs::smac::SmacEnv;
use so2_madt::model::{DtConfig, decision_transformer, save_checkpoint};
use so2_madt::policy::{CONDITIONING, Conditioning, task_of};

#[test]
fn a_checkpoint_records_a_dataset() -> anyhow::Result<()> {
    let root = std::env::temp_dir().join(format!("so2-madt-ckpt-policy-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (ckpt, out) = (root.join("ckpt"), root.join("data"));
    let env = SmacEnv::new("3m")?;
    let task = task_of(env.spec())?;
    let varmap = VarMap::new();
    let config = DtConfig {
        d_model: 16,
        n_layers: 1,
        n_heads: 2,
        context_len: 4,
        max_timestep: 64,
        ..DtConfig::so2_base()
    };
    let model = decision_transformer(
        &config,
        &task,
        VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
    )?;
    save_checkpoint(&ckpt, &model, &varmap)?;
    // A checkpoint directory made outside the commands is sealed with its manifest.
    so2_madt::run_dir::write_manifest(&ckpt, None)?;
    let collect_config = CollectConfig {
        env: "smac:3m".into(),
        policy: PolicyName::Checkpoint(ckpt.clone()),
        quality: Quality::Good,
        episodes: 6,
        seed: 1,
        envs: 2,
        shard_bytes: 1 << 20,
        out: out.clone(),
    };
    // Without its conditioning the checkpoint cannot act, and says so.
    let e = collect(&collect_config, |_, _| {}).unwrap_err();
    assert!(format!("{e:#}").contains(CONDITIONING), "{e:#}");
    let conditioning = Conditioning {
        target_return: 20.0,
        rtg_scale: 0.1,
        budgets: [
            "unit_lost",
            "resource_waste",
            "dangerous_area",
            "exposed_low_health",
        ]
        .iter()
        .map(|k| (k.to_string(), 3.0))
        .collect(),
        stg_scale: vec![3.0; 4],
        apm_order: true,
        sample: true,
    };
    std::fs::write(ckpt.join(CONDITIONING), serde_json::to_vec(&conditioning)?)?;
    so2_madt::run_dir::write_manifest(&ckpt, None)?;
    let manifest = collect(&collect_config, |_, _| {})?;
    assert_eq!(manifest.episodes, 6);
    assert_eq!(manifest.behaviour.policy, "checkpoint");
    let data = Dataset::open(&out)?;
    assert_eq!(data.len(), 6);
    // A checkpoint for another map is refused.
    let other = CollectConfig {
        env: "smac:8m".into(),
        out: root.join("other"),
        ..collect_config
    };
    assert!(format!("{:#}", collect(&other, |_, _| {}).unwrap_err()).contains("does not fit"));
    // A byte flipped in the weights is refused, naming the file.
    let weights = ckpt.join("model.safetensors");
    let mut bytes = std::fs::read(&weights)?;
    let middle = bytes.len() / 2;
    bytes[middle] ^= 0x10;
    std::fs::write(&weights, &bytes)?;
    let again = CollectConfig {
        out: root.join("again"),
        ..other
    };
    let again = CollectConfig {
        env: "smac:3m".into(),
        ..again
    };
    let e = format!("{:#}", collect(&again, |_, _| {}).unwrap_err());
    assert!(
        e.contains("model.safetensors") && e.contains("sha256"),
        "{e}"
    );
    std::fs::remove_dir_all(&root)?;
    Ok(())
}
