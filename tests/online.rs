//! The online stage: MAPPO and MAPPO-L through the binary, and SO2-MADT fine-tuning from a
//! pre-trained checkpoint, resumed exactly.

use std::path::{Path, PathBuf};

use crate::common::{so2_madt, so2_madt_with};
use so2_madt::collect::{CollectConfig, PolicyName, Quality, collect};
use so2_madt::finetune::{FinetuneConfig, finetune};
use so2_madt::pretrain::{PretrainConfig, pretrain};

fn root(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("so2-madt-online-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn lines(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn mappo_and_mappo_l_run_through_the_binary() {
    let dir = root("mappo");
    let config = dir.join("mappo.toml");
    std::fs::write(
        &config,
        format!(
            "env = \"smac:3m\"\nout = \"{}\"\ntotal_env_steps = 1600\nenvs = 4\nrollout_steps = 50\n\
             hidden = 16\n[lagrangian]\nbudget = {{ dangerous_area = 0.01 }}\n\
             multiplier = {{ init = 0.0, rule = \"gradient_ascent\", lr = 0.5 }}\n\
             [eval]\nevery_steps = 800\nepisodes = 4\n",
            dir.join("run").display()
        ),
    )
    .unwrap();
    let c = config.to_str().unwrap();
    let (ok, out, err) = so2_madt(&["train-mappo", "--config", c, "--json"], None);
    assert!(ok, "{err}");
    let summary: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(summary["env_steps"], 1600);
    let m = lines(&dir.join("run/metrics.jsonl"));
    assert!(m.iter().any(|l| l["kind"] == "eval"));
    assert!(
        m.iter().all(|l| l["lambda"].as_array().unwrap().is_empty()),
        "plain MAPPO"
    );
    assert!(dir.join("run/checkpoint/actor.safetensors").exists());

    // The trained actor records datasets (`collect --policy mappo:DIR`), the same for the same
    // seed, and only for the map it was trained on.
    let policy = format!("mappo:{}", dir.join("run/checkpoint").display());
    let collect_into = |env: &str, out: &str| {
        let out = dir.join(out);
        let args = [
            "collect",
            "--env",
            env,
            "--policy",
            &policy,
            "--quality",
            "mixed",
            "--episodes",
            "6",
            "--envs",
            "2",
            "--seed",
            "3",
            "--out",
        ];
        let mut args: Vec<&str> = args.to_vec();
        args.push(out.to_str().unwrap());
        so2_madt(&args, None)
    };
    let info = |name: &str| {
        let d = dir.join(name);
        let (ok, out, err) = so2_madt(&["dataset", "info", d.to_str().unwrap(), "--json"], None);
        assert!(ok, "{err}");
        serde_json::from_str::<serde_json::Value>(out.trim()).unwrap()
    };
    for name in ["data-a", "data-b"] {
        let (ok, _, err) = collect_into("smac:3m", name);
        assert!(ok, "{err}");
    }
    let (a, b) = (info("data-a"), info("data-b"));
    assert_eq!(a["episodes"], 6, "{a}");
    assert_eq!(a, b);
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("data-a/manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["behaviour"]["policy"], "mappo", "{manifest}");
    let (ok, _, err) = collect_into("smac:8m", "data-8m");
    assert!(!ok && err.contains("trained on smac:3m"), "{err}");
    let (ok, _, err) = so2_madt(
        &[
            "collect",
            "--env",
            "smac:3m",
            "--policy",
            &format!("mappo:{}", dir.display()),
            "--out",
            dir.join("data-none").to_str().unwrap(),
        ],
        None,
    );
    assert!(!ok && err.contains("not a train-mappo checkpoint"), "{err}");

    // Training again into the same directory is refused, and leaves the run as it was.
    let before = std::fs::read(dir.join("run/metrics.jsonl")).unwrap();
    let (ok, _, err) = so2_madt(&["train-mappo", "--config", c], None);
    assert!(!ok && err.contains("already holds a run"), "{err}");
    assert_eq!(
        std::fs::read(dir.join("run/metrics.jsonl")).unwrap(),
        before
    );

    // MAPPO-L: far over its tiny budget, the multiplier rises above 0.
    let run_l = format!("out=\"{}\"", dir.join("run-l").display());
    let (ok, _, err) = so2_madt(
        &[
            "train-mappo",
            "--config",
            c,
            "--lagrangian",
            "--set",
            "total_env_steps=3200",
            "--set",
            &run_l,
        ],
        None,
    );
    assert!(ok, "{err}");
    let m = lines(&dir.join("run-l/metrics.jsonl"));
    let last = m.iter().rev().find(|l| l["kind"] == "train").unwrap();
    assert!(last["lambda"][0].as_f64().unwrap() > 0.0, "{last}");

    // A constraint on a kind the env does not have is refused with its name.
    let (ok, _, err) = so2_madt(
        &[
            "train-mappo",
            "--config",
            c,
            "--lagrangian",
            "--set",
            "lagrangian.budget={ fuel = 1.0 }",
        ],
        None,
    );
    assert!(!ok && err.contains("fuel"), "{err}");

    // So is an entropy target that is not a positive number of nats.
    let (ok, _, err) = so2_madt(
        &[
            "train-mappo",
            "--config",
            c,
            "--set",
            "ppo.entropy_target=-1.0",
        ],
        None,
    );
    assert!(!ok && err.contains("ppo.entropy_target"), "{err}");

    // rMAPPO from the same config: recurrent networks, their weights under their names, and a
    // checkpoint `collect` refuses (its actor keeps a state per episode).
    let rnn = dir.join("rnn");
    let (ok, out, err) = so2_madt(
        &[
            "train",
            "--algo",
            "rmappo",
            "--config",
            c,
            "--set",
            &format!("out=\"{}\"", rnn.display()),
            "--json",
        ],
        None,
    );
    assert!(ok, "{err}");
    let summary: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(summary["env_steps"], 1600);
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(rnn.join("checkpoint/mappo.json")).unwrap()).unwrap();
    assert_eq!(state["config"]["recurrent"]["chunk_length"], 10, "{state}");
    let m = lines(&rnn.join("metrics.jsonl"));
    assert!(m.iter().any(|l| l["kind"] == "eval"));
    let (ok, _, err) = so2_madt(
        &[
            "collect",
            "--env",
            "smac:3m",
            "--policy",
            &format!("mappo:{}", rnn.join("checkpoint").display()),
            "--out",
            dir.join("data-rnn").to_str().unwrap(),
        ],
        None,
    );
    assert!(!ok && err.contains("recurrent"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A checkpoint loads only as it was written: a flipped byte or a missing file is refused by
/// name, one without its manifest only on request.
#[test]
fn checkpoints_are_loaded_only_as_written() {
    let dir = root("manifest");
    let ckpt = pretrained(&dir);
    let evaluate = |vars: &[(&str, &str)]| {
        let args = [
            "evaluate",
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--episodes",
            "2",
        ];
        so2_madt_with(&args, None, vars)
    };
    let (ok, _, err) = evaluate(&[]);
    assert!(ok, "{err}");
    let weights = ckpt.join("model.safetensors");
    let bytes = std::fs::read(&weights).unwrap();
    let mut flipped = bytes.clone();
    flipped[bytes.len() / 2] ^= 0x01;
    std::fs::write(&weights, &flipped).unwrap();
    let (ok, _, err) = evaluate(&[]);
    assert!(
        !ok && err.contains("model.safetensors") && err.contains("sha256"),
        "{err}"
    );
    std::fs::write(&weights, &bytes).unwrap();
    let manifest = ckpt.join(so2_madt::run_dir::MANIFEST);
    std::fs::remove_file(&manifest).unwrap();
    let (ok, _, err) = evaluate(&[]);
    assert!(
        !ok && err.contains(so2_madt::run_dir::ALLOW_UNVERIFIED_VAR),
        "{err}"
    );
    let (ok, _, err) = evaluate(&[(so2_madt::run_dir::ALLOW_UNVERIFIED_VAR, "1")]);
    assert!(ok && err.contains("unverified"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

fn pretrained(dir: &Path) -> PathBuf {
    pretrained_as(dir, "none")
}

/// [`pretrained`] with a pre-training ablation (`none`, `madt`, ...).
fn pretrained_as(dir: &Path, ablation: &str) -> PathBuf {
    let data = dir.join("data");
    collect(
        &CollectConfig {
            env: "smac:3m".into(),
            policy: PolicyName::Heuristic,
            quality: Quality::Good,
            episodes: 16,
            seed: 2,
            envs: 4,
            shard_bytes: 1 << 20,
            out: data.clone(),
        },
        |_, _| {},
    )
    .unwrap();
    let text = format!(
        "dataset = \"{}\"\nout = \"{}\"\nablation = \"{ablation}\"\n[budget]\nunit_lost = 2.0\nresource_waste = 1.0\n\
         dangerous_area = 10.0\nexposed_low_health = 4.0\n[model]\nd_model = 16\nn_layers = 1\n\
         n_heads = 2\ncontext_len = 3\nmax_timestep = 64\n[train]\nepochs = 1\nbatch_size = 16\n\
         max_steps_per_epoch = 4\n[eval]\nepisodes = 0\n",
        data.display(),
        dir.join("pre").display()
    );
    let config: PretrainConfig =
        so2_madt::config::from_table(toml::from_str(&text).unwrap()).unwrap();
    pretrain(&config, false, None, &indicatif::ProgressBar::hidden()).unwrap();
    dir.join("pre/checkpoint")
}

/// `bench train --algo finetune`: the loop's throughput from a pre-trained checkpoint, and the
/// arguments it refuses.
#[test]
fn bench_train_measures_finetuning() {
    use so2_madt::cli::{Algo, BenchTrainArgs, LearnerArgs, bench_train};
    let dir = root("bench-finetune");
    let ckpt = pretrained(&dir);
    let args = |algo: Algo, env: Option<&str>, checkpoint: Option<PathBuf>| BenchTrainArgs {
        learner: LearnerArgs {
            algo,
            env: env.map(str::to_owned),
            config: None,
            set: vec![
                "envs=2".into(),
                "episodes_per_env=1".into(),
                "hidden=16".into(),
                "ppo.critic_warmup_iterations=1".into(),
                "ppo.minibatch_size=16".into(),
            ],
        },
        steps: 60,
        checkpoint,
        json: true,
    };
    let r = bench_train(&args(Algo::Finetune, None, Some(ckpt.clone()))).unwrap();
    assert_eq!(r.env, "smac:3m");
    assert!(r.env_steps >= 60 && r.env_steps_per_s > 0.0 && r.rollout_env_steps_per_s > 0.0);
    assert!(r.update_ms > 0.0 && r.update_gflop_per_s.is_none());
    let err = |a: BenchTrainArgs| bench_train(&a).unwrap_err().to_string();
    let e = err(args(Algo::Finetune, Some("smac:2s3z"), Some(ckpt.clone())));
    assert!(e.contains("trained on smac:3m"), "{e}");
    let e = err(args(Algo::Finetune, None, Some(dir.clone())));
    assert!(e.contains("not a pre-training checkpoint"), "{e}");
    let e = err(args(Algo::Mappo, None, Some(ckpt)));
    assert!(e.contains("--checkpoint is for --algo finetune"), "{e}");
}

/// MADT online, the paper's MADT baseline: the MADT ablation (independent agents, no STG)
/// fine-tuned by the same online stage without the APM's weights and the cost term. Its PPO
/// ratio starts at 1 (the independent sequences' windows are the decoder's); with the APM's
/// weights asked for it is refused, saying how to run it.
#[test]
fn madt_online_fine_tunes_the_madt_ablation() {
    let dir = root("finetune-madt");
    let ckpt = pretrained_as(&dir, "madt");
    let config = |apm: bool| -> FinetuneConfig {
        let text = format!(
            "checkpoint = \"{}\"\nout = \"{}\"\niterations = 3\nenvs = 2\nepisodes_per_env = 1\n\
             hidden = 16\n[ppo]\ncritic_warmup_iterations = 1\nminibatch_size = 16\n\
             apm_weights = {apm}\n[eval]\nepisodes = 2\nevery_iterations = 3\n",
            ckpt.display(),
            dir.join(format!("ft-{apm}")).display()
        );
        so2_madt::config::from_table(toml::from_str(&text).unwrap()).unwrap()
    };
    let bar = indicatif::ProgressBar::hidden();
    let err = format!("{:#}", finetune(&config(true), false, &bar).unwrap_err());
    assert!(err.contains("ppo.apm_weights=false"), "{err}");
    let summary = finetune(&config(false), false, &bar).unwrap();
    assert_eq!(summary.iterations, 3);
    let errors: Vec<f64> = lines(&dir.join("ft-false/metrics.jsonl"))
        .iter()
        .filter_map(|l| l["first_ratio_error"].as_f64())
        .collect();
    assert_eq!(
        errors.len(),
        2,
        "the two iterations after the critic's warm-up"
    );
    assert!(errors.iter().all(|e| *e < 1e-5), "{errors:?}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn finetuning_runs_and_resumes_exactly() {
    let dir = root("finetune");
    let ckpt = pretrained(&dir);
    let config = |out: &str, iterations: u64| -> FinetuneConfig {
        let text = format!(
            "checkpoint = \"{}\"\nout = \"{}\"\niterations = {iterations}\nenvs = 2\n\
             episodes_per_env = 1\nhidden = 16\n[ppo]\ncritic_warmup_iterations = 1\n\
             minibatch_size = 16\nactor_lr = 1e-4\n[eval]\nepisodes = 2\nevery_iterations = 2\n\
             [lagrangian]\nbound_scale = 0.001\n",
            ckpt.display(),
            dir.join(out).display()
        );
        so2_madt::config::from_table(toml::from_str(&text).unwrap()).unwrap()
    };
    let bar = indicatif::ProgressBar::hidden();
    let mut bad = config("bad", 1);
    bad.lagrangian.as_mut().unwrap().kinds = vec!["fuel".into()];
    let err = finetune(&bad, false, &bar).unwrap_err().to_string();
    assert!(err.contains("`fuel` is not a safety kind"), "{err}");
    let straight = finetune(&config("a", 3), false, &bar).unwrap();
    assert_eq!(straight.iterations, 3);
    assert!(straight.before.is_some() && straight.after.is_some());
    finetune(&config("b", 2), false, &bar).unwrap();
    let resumed = finetune(&config("b", 3), true, &bar).unwrap();
    assert_eq!(resumed.env_steps, straight.env_steps);
    // The update's windows recompute the log-probabilities the decoder acted with: the
    // RTG/STG/window alignment of the training windows is the decoder's.
    let mut checked = 0;
    for line in lines(&dir.join("a/metrics.jsonl")) {
        if let Some(e) = line["first_ratio_error"].as_f64() {
            assert!(e < 1e-5, "PPO's ratio is off 1 by {e}: {line}");
            checked += 1;
        }
    }
    assert_eq!(checked, 2, "the two iterations after the critic's warm-up");
    for file in [
        "model.safetensors",
        "critic.safetensors",
        "cost-critics.safetensors",
        "actor-optimizer.safetensors",
        "critic-optimizer.safetensors",
    ] {
        let read = |run: &str| std::fs::read(dir.join(run).join("checkpoint").join(file)).unwrap();
        assert!(read("a") == read("b"), "{file} differs after resuming");
    }
    // The default, reward-only fine-tuning resumes exactly too, and saves no cost critics.
    let plain = |out: &str, iterations: u64| FinetuneConfig {
        lagrangian: None,
        ..config(out, iterations)
    };
    finetune(&plain("c", 3), false, &bar).unwrap();
    finetune(&plain("d", 2), false, &bar).unwrap();
    finetune(&plain("d", 3), true, &bar).unwrap();
    for file in [
        "model.safetensors",
        "critic.safetensors",
        "actor-optimizer.safetensors",
        "critic-optimizer.safetensors",
    ] {
        let read = |run: &str| std::fs::read(dir.join(run).join("checkpoint").join(file)).unwrap();
        assert!(
            read("c") == read("d"),
            "{file} differs after resuming without the cost term"
        );
    }
    assert!(!dir.join("c/checkpoint/cost-critics.safetensors").exists());
    // A bound far below what the heuristic-trained policy costs: every multiplier rises.
    let train: Vec<_> = lines(&dir.join("a/metrics.jsonl"))
        .into_iter()
        .filter(|l| l["kind"] == "train")
        .collect();
    let lambda = train.last().unwrap()["lambda"].as_array().unwrap().clone();
    assert_eq!(lambda.len(), 4, "one multiplier per budgeted kind");
    assert!(
        lambda.iter().any(|l| l.as_f64().unwrap() > 0.0),
        "{lambda:?}"
    );
    // As a chance constraint each multiplier follows the fraction of episodes over its kind's
    // budget (rate 0, step 1: after one iteration of two episodes lambda is 0, 0.5 or 1).
    let mut chance = config("chance", 1);
    let l = chance.lagrangian.as_mut().unwrap();
    l.over_budget_rate = Some(1.5);
    let err = finetune(&chance, false, &bar).unwrap_err().to_string();
    assert!(err.contains("over_budget_rate"), "{err}");
    let l = chance.lagrangian.as_mut().unwrap();
    l.over_budget_rate = Some(0.0);
    l.multiplier = so2_madt::safety::MultiplierConfig::gradient_ascent(0.0, 1.0);
    finetune(&chance, false, &bar).unwrap();
    let line = lines(&dir.join("chance/metrics.jsonl"))
        .into_iter()
        .find(|l| l["kind"] == "train")
        .unwrap();
    let budgets = [2.0, 1.0, 10.0, 4.0];
    for (k, v) in budgets.iter().enumerate() {
        let (lambda, cost) = (
            line["lambda"][k].as_f64().unwrap(),
            line["cost_mean"][k].as_f64().unwrap(),
        );
        assert!([0.0, 0.5, 1.0].contains(&lambda), "{line}");
        if cost > *v {
            assert!(
                lambda > 0.0,
                "kind {k}: some episode is over budget: {line}"
            );
        }
        if cost == 0.0 {
            assert_eq!(lambda, 0.0, "kind {k}: no episode is over budget: {line}");
        }
    }
    // Jointly, one multiplier follows the fraction of episodes over any budget: after one
    // iteration it is exactly the fraction not within budget.
    let mut negative = config("negative", 1);
    negative.lagrangian.as_mut().unwrap().anchor_per_lambda = -1.0;
    let err = finetune(&negative, false, &bar).unwrap_err().to_string();
    assert!(err.contains("anchor_per_lambda must be >= 0"), "{err}");
    for bad_anchor in [-0.5, f64::NAN] {
        let mut c = config("bad-anchor", 1);
        c.ppo.anchor_coef = bad_anchor;
        let err = finetune(&c, false, &bar).unwrap_err().to_string();
        assert!(err.contains("ppo.anchor_coef must be >= 0"), "{err}");
    }
    // The KL to the reference is measured where the loss has it, and null where its
    // coefficient is 0 (the reference policy is then not run).
    let mut unanchored = config("unanchored", 2);
    unanchored.ppo.anchor_coef = 0.0;
    unanchored.lagrangian.as_mut().unwrap().anchor_per_lambda = 0.0;
    finetune(&unanchored, false, &bar).unwrap();
    let mut anchored = 0;
    for run in ["a", "unanchored"] {
        for line in lines(&dir.join(run).join("metrics.jsonl")) {
            let trains_actor = line["kind"] == "train" && line["iteration"].as_u64() > Some(1);
            let kl = line["kl_to_pretrained"].as_f64();
            if trains_actor && line["anchor_coef"].as_f64() > Some(0.0) {
                assert!(kl.is_some_and(|kl| kl >= 0.0), "{run}: {line}");
                anchored += 1;
            } else {
                assert!(line["kl_to_pretrained"].is_null(), "{run}: {line}");
            }
        }
    }
    assert_eq!(anchored, 2, "run a's two actor iterations");
    let mut joint = config("joint", 1);
    joint.lagrangian.as_mut().unwrap().joint = true;
    let err = finetune(&joint, false, &bar).unwrap_err().to_string();
    assert!(err.contains("needs over_budget_rate"), "{err}");
    let l = joint.lagrangian.as_mut().unwrap();
    l.over_budget_rate = Some(0.0);
    l.multiplier = so2_madt::safety::MultiplierConfig::gradient_ascent(0.0, 1.0);
    finetune(&joint, false, &bar).unwrap();
    let line = lines(&dir.join("joint/metrics.jsonl"))
        .into_iter()
        .find(|l| l["kind"] == "train")
        .unwrap();
    let lambda = line["lambda"].as_array().unwrap();
    assert_eq!(lambda.len(), 1, "{line}");
    let within = line["within_budget"].as_f64().unwrap();
    assert!(within < 1.0, "some episode is over budget: {line}");
    assert!(
        (lambda[0].as_f64().unwrap() - (1.0 - within)).abs() < 1e-12,
        "{line}"
    );
    let critics = candle_core::safetensors::load(
        dir.join("joint/checkpoint/cost-critics.safetensors"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    assert!(
        critics.keys().all(|n| n.starts_with("over_budget.")),
        "one critic for the joint constraint: {:?}",
        critics.keys()
    );
    // With greedy_episodes, the multipliers follow greedy episodes of the current policy (the
    // pre-trained one on the first iteration, the last checkpoint after it, each iteration
    // with its own seed), and the anchor is at least anchor_per_lambda times their sum.
    let greedy = |out: &str, iterations: u64| {
        let mut c = config(out, iterations);
        let l = c.lagrangian.as_mut().unwrap();
        (l.greedy_episodes, l.anchor_per_lambda) = (8, 10.0);
        l.multiplier = so2_madt::safety::MultiplierConfig::gradient_ascent(0.0, 1.0);
        // No warm-up: the second iteration's policy is not the pre-trained one.
        c.ppo.critic_warmup_iterations = 0;
        c
    };
    let greedy_costs = |policy: &Path, iteration: u64| {
        so2_madt::evaluate::evaluate(
            &so2_madt::evaluate::EvalConfig {
                checkpoint: policy.to_path_buf(),
                env: "smac:3m".into(),
                episodes: 8,
                envs: 2,
                seed: so2_madt::envs::seed::derive_seed(0, 0xE5, iteration),
                target_return: None,
                budgets: None,
                sample: Some(false),
            },
            |_, _| {},
        )
        .unwrap()
        .cost_mean
    };
    let before = greedy_costs(&ckpt, 0);
    finetune(&greedy("greedy", 1), false, &bar).unwrap();
    let after_one = greedy_costs(&dir.join("greedy/checkpoint"), 1);
    assert!(
        std::fs::read(ckpt.join("model.safetensors")).unwrap()
            != std::fs::read(dir.join("greedy/checkpoint/model.safetensors")).unwrap()
    );
    finetune(&greedy("greedy", 2), true, &bar).unwrap();
    let train: Vec<_> = lines(&dir.join("greedy/metrics.jsonl"))
        .into_iter()
        .filter(|l| l["kind"] == "train")
        .collect();
    assert_eq!(train.len(), 2);
    let mut previous = [0.0; 4];
    for (line, costs) in train.iter().zip([&before, &after_one]) {
        let mut sum = 0.0;
        for (k, v) in budgets.iter().enumerate() {
            // Gradient ascent at rate 1 on the mean cost against the bound, in budget units.
            let measured = costs[k].1 / v;
            let expected = (previous[k] + measured - 0.001).max(0.0);
            let lambda = line["lambda"][k].as_f64().unwrap();
            assert!(
                (line["constraint"][k].as_f64().unwrap() - measured).abs() < 1e-9,
                "kind {k}: {line} vs {costs:?}"
            );
            assert!(
                (lambda - expected).abs() < 1e-9,
                "kind {k}: {line} vs {costs:?}"
            );
            previous[k] = lambda;
            sum += lambda;
        }
        let anchor = line["anchor_coef"].as_f64().unwrap();
        // The schedule: 0.5, decaying by a tenth per actor iteration.
        let scheduled = if line["iteration"] == 1 { 0.5 } else { 0.45 };
        assert!(
            (anchor - (10.0 * sum).max(scheduled)).abs() < 1e-9,
            "{line}"
        );
    }
    assert!(
        previous.iter().sum::<f64>() > 0.05,
        "greedy episodes cost: {before:?}"
    );
    // ... and the resumed run is the uninterrupted one.
    finetune(&greedy("greedy-straight", 2), false, &bar).unwrap();
    for file in ["model.safetensors", "cost-critics.safetensors"] {
        let read = |run: &str| std::fs::read(dir.join(run).join("checkpoint").join(file)).unwrap();
        assert!(
            read("greedy") == read("greedy-straight"),
            "{file} differs after resuming"
        );
    }
    // With anchor_to_feasible, the anchor's reference follows the last policy that met every
    // constraint: with a bound no policy can miss, the policy each iteration measured ...
    let tensors = |file: PathBuf| {
        let mut t: Vec<_> = candle_core::safetensors::load(file, &candle_core::Device::Cpu)
            .unwrap()
            .into_iter()
            .map(|(name, t)| (name, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
            .collect();
        t.sort_by(|a, b| a.0.cmp(&b.0));
        t
    };
    let anchored = |out: &str, iterations: u64, bound_scale: f64| {
        let mut c = config(out, iterations);
        c.ppo.critic_warmup_iterations = 0;
        let l = c.lagrangian.as_mut().unwrap();
        (l.anchor_to_feasible, l.bound_scale) = (true, bound_scale);
        c
    };
    finetune(&anchored("feasible", 1, 100.0), false, &bar).unwrap();
    let after_one = tensors(dir.join("feasible/checkpoint/model.safetensors"));
    finetune(&anchored("feasible", 2, 100.0), true, &bar).unwrap();
    let reference = tensors(dir.join("feasible/checkpoint/anchor-reference.safetensors"));
    assert!(
        reference == after_one,
        "the reference is the policy after one iteration"
    );
    let train: Vec<_> = lines(&dir.join("feasible/metrics.jsonl"))
        .into_iter()
        .filter(|l| l["kind"] == "train")
        .map(|l| l["anchor_reference"].as_u64().unwrap())
        .collect();
    assert_eq!(train, [0, 1]);
    finetune(&anchored("feasible-straight", 2, 100.0), false, &bar).unwrap();
    for file in ["model.safetensors", "anchor-reference.safetensors"] {
        let read = |run: &str| std::fs::read(dir.join(run).join("checkpoint").join(file)).unwrap();
        assert!(
            read("feasible") == read("feasible-straight"),
            "{file} differs after resuming"
        );
    }
    // ... and with one every episode misses, the pre-trained policy.
    finetune(&anchored("infeasible", 2, 0.001), false, &bar).unwrap();
    assert!(
        tensors(dir.join("infeasible/checkpoint/anchor-reference.safetensors"))
            == tensors(ckpt.join("model.safetensors"))
    );
    // The actor moved away from the pre-trained weights (after the critic's warm-up).
    let pre = std::fs::read(ckpt.join("model.safetensors")).unwrap();
    assert!(pre != std::fs::read(dir.join("a/checkpoint/model.safetensors")).unwrap());
    // The fine-tuned checkpoint is a checkpoint like any other: evaluate takes it.
    let a = dir.join("a/checkpoint");
    let (ok, out, err) = so2_madt(
        &[
            "evaluate",
            "--checkpoint",
            a.to_str().unwrap(),
            "--episodes",
            "2",
            "--envs",
            "1",
            "--json",
        ],
        None,
    );
    assert!(ok, "{err}");
    assert!(out.contains("\"win_rate\""));
    std::fs::remove_dir_all(&dir).unwrap();
}
