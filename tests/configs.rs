//! Every config shipped in `configs/` parses as the run config its name says (unknown keys
//! are errors), so a typo there fails here rather than at the start of a long run.

use so2_madt::bc::BcConfig;
use so2_madt::bcq::BcqConfig;
use so2_madt::coma::ComaConfig;
use so2_madt::config::load;
use so2_madt::finetune::FinetuneConfig;
use so2_madt::maddpg::MaddpgConfig;
use so2_madt::mappo::MappoConfig;
use so2_madt::pretrain::PretrainConfig;
use so2_madt::qmix::QmixConfig;

#[test]
fn shipped_configs_parse() -> anyhow::Result<()> {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/configs");
    let mut seen = 0;
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if name.starts_with("pretrain-") {
            load::<PretrainConfig>(&path, &[])?;
        } else if name.starts_with("finetune-") {
            load::<FinetuneConfig>(&path, &[])?;
        } else if name.starts_with("mappo-") {
            load::<MappoConfig>(&path, &[])?;
        } else if name.starts_with("bcq-") {
            load::<BcqConfig>(&path, &[])?.validate()?;
        } else if name.starts_with("bc-") {
            load::<BcConfig>(&path, &[])?.validate()?;
        } else if name.starts_with("maddpg-") {
            load::<MaddpgConfig>(&path, &[])?.validate()?;
        } else if name.starts_with("coma-") {
            load::<ComaConfig>(&path, &[])?.validate()?;
        } else if name.starts_with("qmix-") {
            load::<QmixConfig>(&path, &[])?.validate()?;
        } else if name.starts_with("rmappo-") {
            let config = load::<MappoConfig>(&path, &[])?;
            assert!(
                config.recurrent.is_some(),
                "{name}: rMAPPO without [recurrent]"
            );
        } else {
            panic!("{name}: no run config named like that");
        }
        seen += 1;
    }
    assert!(seen >= 4, "only {seen} configs");
    Ok(())
}
