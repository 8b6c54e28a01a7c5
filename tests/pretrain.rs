//! The offline stage: the loss reaches every parameter, runs resume exactly, bad numbers stop
//! a run with a clear message, and `pretrain`/`evaluate` work through the binary.

use std::path::{Path, PathBuf};

use crate::common::so2_madt;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use so2_madt::collect::{CollectConfig, PolicyName, Quality, collect};
use so2_madt::credit::AgentOrder;
use so2_madt::data::{Batch, Dataset, WindowSampler};
use so2_madt::model::{AgentMode, decision_transformer};
use so2_madt::pretrain::{
    BatchTensors, LossConfig, PretrainConfig, offline_loss, pretrain, window_orders,
};
use so2_madt::safety::SafetyPenalty;

fn root(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("so2-madt-pretrain-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn dataset(dir: &Path) -> PathBuf {
    let out = dir.join("data");
    collect(
        &CollectConfig {
            env: "smac:3m".into(),
            policy: PolicyName::Heuristic,
            quality: Quality::Mixed,
            episodes: 24,
            seed: 5,
            envs: 4,
            shard_bytes: 1 << 20,
            out: out.clone(),
        },
        |_, _| {},
    )
    .unwrap();
    out
}

fn tiny(dataset: &Path, out: &Path) -> PretrainConfig {
    let text = include_str!("common/tiny-pretrain.toml")
        .replace("@DATASET@", &dataset.display().to_string())
        .replace("@OUT@", &out.display().to_string())
        .replace("@BATCH@", "16");
    so2_madt::config::from_table(toml::from_str(&text).unwrap()).unwrap()
}

fn hidden() -> indicatif::ProgressBar {
    indicatif::ProgressBar::hidden()
}

#[test]
fn every_parameter_gets_a_gradient_from_the_offline_loss() -> anyhow::Result<()> {
    let dir = root("grads");
    let data_dir = dataset(&dir);
    let data = Dataset::open(&data_dir)?;
    for mode in [AgentMode::Joint, AgentMode::Independent] {
        let mut cfg = tiny(&data_dir, &dir.join("run"));
        cfg.model.agent_mode = mode;
        let spec = cfg.safety_spec(&data.manifest().env_spec.safety_kinds)?;
        let sampler = WindowSampler::new(&data, &spec, cfg.sampler_config())?;
        let mut batch = Batch::default();
        let ends: Vec<u32> = sampler.epoch(0, 0).into_iter().take(16).collect();
        sampler.fill(&ends, &mut batch);
        let varmap = VarMap::new();
        let task = so2_madt::policy::task_of(&data.manifest().env_spec)?;
        let model = decision_transformer(
            &cfg.model,
            &task,
            VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu),
        )?;
        so2_madt::model::reinitialise(&varmap, 11)?;
        let dims = *data.dims();
        let orders = window_orders(&model, &batch, &dims, spec.limits(), &Device::Cpu)?;
        assert_eq!(orders.len(), 16);
        let x = BatchTensors::new(&batch, &dims, spec.limits(), &orders, &Device::Cpu)?;
        let penalty = SafetyPenalty::new(&spec, &Device::Cpu)?;
        // A tiny budget so the penalty is active and must carry a gradient too.
        let limits = Tensor::new(spec.limits(), &Device::Cpu)?;
        let lambda = [1.0f32; 4];
        let loss = offline_loss(
            &model,
            &x,
            &LossConfig::default(),
            Some((&penalty, &lambda)),
            &limits,
        )?;
        assert!(loss.total.to_scalar::<f32>()?.is_finite());
        let grads = loss.total.backward()?;
        for (name, var, _) in model.param_groups(&varmap) {
            let g = grads
                .get(var.as_tensor())
                .unwrap_or_else(|| panic!("{mode:?}: no gradient for {name}"));
            let norm = g.sqr()?.sum_all()?.to_scalar::<f32>()?;
            assert!(
                norm.is_finite() && norm > 0.0,
                "{mode:?}: {name} has gradient norm {norm}"
            );
        }
    }
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}

#[test]
fn apm_orders_are_permutations_and_uniform_without_cross_attention() -> anyhow::Result<()> {
    let dir = root("orders");
    let data_dir = dataset(&dir);
    let data = Dataset::open(&data_dir)?;
    let cfg = tiny(&data_dir, &dir.join("run"));
    let spec = cfg.safety_spec(&data.manifest().env_spec.safety_kinds)?;
    let sampler = WindowSampler::new(&data, &spec, cfg.sampler_config())?;
    let mut batch = Batch::default();
    let ends: Vec<u32> = sampler.epoch(1, 0).into_iter().take(16).collect();
    sampler.fill(&ends, &mut batch);
    let task = so2_madt::policy::task_of(&data.manifest().env_spec)?;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let model = decision_transformer(&cfg.model, &task, vb)?;
    so2_madt::model::reinitialise(&varmap, 3)?;
    let orders = window_orders(&model, &batch, data.dims(), spec.limits(), &Device::Cpu)?;
    for o in &orders {
        let mut s = o.as_slice().to_vec();
        s.sort();
        assert_eq!(s, vec![0, 1, 2]);
    }
    let mut independent = cfg.model.clone();
    independent.agent_mode = AgentMode::Independent;
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
    let model = decision_transformer(&independent, &task, vb)?;
    let orders = window_orders(&model, &batch, data.dims(), spec.limits(), &Device::Cpu)?;
    assert!(orders.iter().all(|o| *o == AgentOrder::identity(3)));
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}

fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The metrics lines without their wall-clock field.
fn metrics(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().remove("tokens_per_s");
            v
        })
        .collect()
}

#[test]
fn a_resumed_run_equals_an_uninterrupted_one() -> anyhow::Result<()> {
    let dir = root("resume");
    let data = dataset(&dir);
    let (a, b) = (dir.join("a"), dir.join("b"));
    let progress = hidden();
    let straight = pretrain(&tiny(&data, &a), false, None, &progress)?;
    assert_eq!((straight.epochs, straight.steps), (2, 12));

    // Interrupted after the first epoch, then resumed.
    let config = tiny(&data, &b);
    let half = pretrain(&config, false, Some(1), &progress)?;
    assert_eq!((half.epochs, half.steps), (1, 6));
    let resumed = pretrain(&config, true, None, &progress)?;
    assert_eq!((resumed.epochs, resumed.steps), (2, 12));
    for file in ["model.safetensors", "optimizer.safetensors", "trainer.json"] {
        let (x, y) = (
            read(&a.join("checkpoint").join(file)),
            read(&b.join("checkpoint").join(file)),
        );
        // The trainer state names its run directory, which differs.
        if file == "trainer.json" {
            let strip = |bytes: &[u8]| {
                let mut v: serde_json::Value = serde_json::from_slice(bytes).unwrap();
                v["config"].as_object_mut().unwrap().remove("out");
                v
            };
            assert_eq!(strip(&x), strip(&y));
        } else {
            assert!(x == y, "{file} differs after resuming");
        }
    }
    assert_eq!(metrics(&a), metrics(&b));
    assert_eq!(metrics(&a).len(), 12);

    // Starting again over an existing run is refused; resuming with another config too.
    let e = pretrain(&config, false, None, &progress).unwrap_err();
    assert!(format!("{e:#}").contains("--resume"), "{e:#}");
    let mut other = tiny(&data, &b);
    other.train.lr *= 2.0;
    let e = pretrain(&other, true, None, &progress).unwrap_err();
    assert!(format!("{e:#}").contains("train.lr"), "{e:#}");
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}

#[test]
fn a_non_finite_loss_stops_the_run_and_keeps_the_last_checkpoint() -> anyhow::Result<()> {
    let dir = root("nan");
    let data = dataset(&dir);
    let run = dir.join("run");
    let mut config = tiny(&data, &run);
    // Returns-to-go scaled past f32's range make the Q and value losses infinite.
    config.sampler.rtg_scale = 3e38;
    let e = pretrain(&config, false, None, &hidden()).unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("not finite") || msg.contains("loss is inf"),
        "{msg}"
    );
    assert!(
        msg.contains("last good checkpoint") && msg.contains("none yet"),
        "{msg}"
    );
    assert!(!run.join("checkpoint").exists());
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}

#[test]
fn pretrain_and_evaluate_through_the_binary() -> anyhow::Result<()> {
    let dir = root("cli");
    let data = dataset(&dir);
    let run = dir.join("run");
    let config = dir.join("config.toml");
    std::fs::write(
        &config,
        format!(
            "dataset = \"{}\"\nout = \"{}\"\n[budget]\nunit_lost = 2.0\nresource_waste = 1.0\n\
             dangerous_area = 10.0\nexposed_low_health = 4.0\n[model]\nd_model = 16\nn_layers = 1\n\
             n_heads = 2\ncontext_len = 3\nmax_timestep = 64\n",
            data.display(),
            run.display()
        ),
    )?;
    let c = config.to_str().unwrap();
    let small = [
        "--set",
        "train.epochs=1",
        "--set",
        "train.max_steps_per_epoch=3",
        "--set",
        "eval.episodes=4",
        "--set",
        "eval.envs=2",
    ];
    // A misspelt key is an error naming it.
    let mut args = vec!["pretrain", "--config", c, "--set", "train.epocs=1"];
    let (ok, _, err) = so2_madt(&args, None);
    assert!(!ok && err.contains("epocs"), "{err}");
    args.truncate(3);
    args.extend(small);
    args.push("--json");
    let (ok, out, err) = so2_madt(&args, None);
    assert!(ok, "{err}");
    let summary: serde_json::Value = serde_json::from_str(out.trim())?;
    assert_eq!(summary["steps"], 3);
    assert_eq!(summary["eval"]["episodes"], 4);
    for file in [
        "config.json",
        "metrics.jsonl",
        "eval.json",
        "checkpoint/conditioning.json",
    ] {
        assert!(run.join(file).exists(), "{file}");
    }
    let ckpt = run.join("checkpoint");
    let ckpt = ckpt.to_str().unwrap();
    let (ok, out, err) = so2_madt(
        &[
            "evaluate",
            "--checkpoint",
            ckpt,
            "--episodes",
            "3",
            "--envs",
            "1",
            "--budget",
            "unit_lost=0.5",
            "--json",
        ],
        None,
    );
    assert!(ok, "{err}");
    let report: serde_json::Value = serde_json::from_str(out.trim())?;
    assert_eq!(report["env"], "smac:3m");
    assert_eq!(report["episodes"], 3);
    assert_eq!(report["budgets"][0][1], 0.5);
    assert!(report["win_rate"].as_f64().unwrap() <= 1.0);
    // Per kind, the fraction of episodes over budget, in thirds here; every episode within
    // budget is within each kind's, and one over budget is over some kind's.
    let over: Vec<f64> = report["over_budget"]
        .as_array()
        .unwrap()
        .iter()
        .zip(report["budgets"].as_array().unwrap())
        .map(|(o, b)| {
            assert_eq!(o[0], b[0]);
            o[1].as_f64().unwrap()
        })
        .collect();
    assert_eq!(over.len(), report["budgets"].as_array().unwrap().len());
    assert!(
        over.iter()
            .all(|o| (0.0..=1.0).contains(o) && (o * 3.0 - (o * 3.0).round()).abs() < 1e-9),
        "{report}"
    );
    let within = report["within_budget"].as_f64().unwrap();
    assert!(
        within <= 1.0 - over.iter().cloned().fold(0.0, f64::max) + 1e-9,
        "{report}"
    );
    assert!(within >= 1.0 - over.iter().sum::<f64>() - 1e-9, "{report}");
    // Another map is refused by the env spec the manifest records; an unknown kind is refused.
    let (ok, _, err) = so2_madt(
        &["evaluate", "--checkpoint", ckpt, "--env", "smac:8m"],
        None,
    );
    assert!(
        !ok && err.contains("trained on smac:3m, not smac:8m"),
        "{err}"
    );
    let (ok, _, err) = so2_madt(
        &["evaluate", "--checkpoint", ckpt, "--budget", "fuel=1"],
        None,
    );
    assert!(!ok && err.contains("fuel"), "{err}");
    std::fs::remove_dir_all(&dir)?;
    Ok(())
}
