//! The Decision Transformer's pipeline on an environment defined in the tests, through the
//! env factories and never the id registry: record a dataset, pre-train on it, fine-tune and
//! evaluate. PPO's ratio starts at 1 on the custom env too.

use crate::games::{CueGame, MirrorGame, STEPS};
use madt_data::{ActionsMut, Behaviour, BehaviourPolicy, DatasetHeader, DatasetWriter, record};
use madt_envs::seed::SplitMix64;
use madt_envs::{MultiAgentEnv, StepBuffers};
use so2_madt::collect::{CollectConfig, Quality, collect_on};
use so2_madt::evaluate::{EvalConfig, evaluate_on};
use so2_madt::finetune::{FinetuneConfig, finetune_on};
use so2_madt::pretrain::{PretrainConfig, pretrain};

fn make() -> anyhow::Result<Box<dyn MultiAgentEnv>> {
    Ok(Box::new(CueGame::new()))
}

/// The cue game's behaviour data: each agent plays its part of the optimum (agent 0 the cue,
/// agent 1 the next) with probability 0.7, else one of the three available actions.
struct Noisy {
    rng: SplitMix64,
}

impl BehaviourPolicy<Box<dyn MultiAgentEnv>> for Noisy {
    fn begin_episode(&mut self, _: usize, _: &Box<dyn MultiAgentEnv>) {}

    fn act(
        &mut self,
        _: usize,
        _: &Box<dyn MultiAgentEnv>,
        b: &StepBuffers,
        out: ActionsMut<'_>,
    ) -> madt_data::Result<()> {
        let out = out.discrete("noisy")?;
        let cue = b.obs_of(0).iter().position(|&x| x == 1.0).unwrap_or(0);
        for (a, slot) in out.iter_mut().enumerate() {
            *slot = if self.rng.below(10) < 7 {
                ((cue + a) % 3) as u32
            } else {
                self.rng.below(3) as u32
            };
        }
        Ok(())
    }
}

/// The mirror game's behaviour data: each agent plays its part of the optimum (agent 0 the cue,
/// agent 1 its opposite) off by a uniform error in `[-0.9, 0.9]`, clamped to the box: wide
/// enough that the pre-trained policy draws actions outside it.
struct NoisyMirror {
    rng: SplitMix64,
}

impl BehaviourPolicy<Box<dyn MultiAgentEnv>> for NoisyMirror {
    fn begin_episode(&mut self, _: usize, _: &Box<dyn MultiAgentEnv>) {}

    fn act(
        &mut self,
        _: usize,
        _: &Box<dyn MultiAgentEnv>,
        b: &StepBuffers,
        out: ActionsMut<'_>,
    ) -> madt_data::Result<()> {
        let ActionsMut::Continuous(out) = out else {
            panic!("the mirror game's actions are continuous")
        };
        let cue = b.obs_of(0)[0];
        out[0] = (cue + self.rng.uniform(-0.9, 0.9)).clamp(-1.0, 1.0);
        out[1] = (-cue + self.rng.uniform(-0.9, 0.9)).clamp(-1.0, 1.0);
        Ok(())
    }
}

/// Records 64 episodes of `policy` on `make`'s env into `dir/data` and pre-trains a small DT
/// on them (`budget`: the `[budget]` table's line) into `dir/pre`; returns its checkpoint.
fn record_and_pretrain(
    dir: &std::path::Path,
    make: &(dyn Fn() -> anyhow::Result<Box<dyn MultiAgentEnv>> + Sync),
    mut policy: impl BehaviourPolicy<Box<dyn MultiAgentEnv>>,
    behaviour: Behaviour,
    budget: &str,
) -> std::path::PathBuf {
    let data = dir.join("data");
    let mut vec = so2_madt::env_factory::vec_env(make, 2, 1).unwrap();
    let header = DatasetHeader {
        env_spec: vec.spec().clone(),
        quality: "medium".into(),
        behaviour,
        seed: 1,
    };
    let mut writer = DatasetWriter::create(&data, header, 1 << 20).unwrap();
    record(&mut vec, &mut policy, 64, |episode| writer.push(&episode)).unwrap();
    writer.finish().unwrap();
    let text = format!(
        "dataset = \"{}\"\nout = \"{}\"\n[budget]\n{budget}\n[model]\nd_model = 16\n\
         n_layers = 1\nn_heads = 2\ncontext_len = 3\nmax_timestep = 16\n[sampler]\n\
         rtg_scale = 0.125\n[train]\nepochs = 8\nbatch_size = 16\nlr = 3e-3\nwarmup_steps = 10\n[eval]\nepisodes = 0\n",
        data.display(),
        dir.join("pre").display()
    );
    let config: PretrainConfig =
        so2_madt::config::from_table(toml::from_str(&text).unwrap()).unwrap();
    pretrain(&config, false, None, &indicatif::ProgressBar::hidden()).unwrap();
    dir.join("pre/checkpoint")
}

/// The continuous pipeline on the mirror game: pre-training with the Gaussian head, then
/// fine-tuning from sampled episodes with the KL anchor and the cost term. PPO's ratio starts at
/// 1: the update scores the actions as drawn, not as clamped to the box.
#[test]
fn the_continuous_dt_pipeline_runs_on_an_env_defined_here() {
    let make = || -> anyhow::Result<Box<dyn MultiAgentEnv>> { Ok(Box::new(MirrorGame::new())) };
    let dir = tempfile::tempdir().unwrap();
    let policy = NoisyMirror {
        rng: SplitMix64::new(5),
    };
    let behaviour = Behaviour {
        policy: "noisy-mirror".into(),
        params: serde_json::json!({ "error": 0.9 }),
    };
    let pretrained = record_and_pretrain(dir.path(), &make, policy, behaviour, "miss = 3.0");
    let bar = indicatif::ProgressBar::hidden();

    let text = format!(
        "checkpoint = \"{}\"\nout = \"{}\"\niterations = 3\nenvs = 2\nepisodes_per_env = 2\n\
         hidden = 16\n[ppo]\ncritic_warmup_iterations = 1\nminibatch_size = 16\n\
         actor_lr = 1e-4\nanchor_coef = 0.5\n[eval]\nepisodes = 4\nevery_iterations = 3\n\
         [lagrangian]\nmultiplier = {{ init = 0.5, max = 10.0, rule = \"gradient_ascent\", lr = 1.0 }}\n",
        pretrained.display(),
        dir.path().join("ft").display()
    );
    let config: FinetuneConfig =
        so2_madt::config::from_table(toml::from_str(&text).unwrap()).unwrap();
    let summary = finetune_on(&config, false, &bar, &make).unwrap();
    assert_eq!(summary.env_steps, 3 * 4 * STEPS as u64);
    let (before, after) = (summary.before.unwrap(), summary.after.unwrap());
    // The data's error costs about 0.4 a step (a return of about 4.8 in 8 steps); a policy of
    // means 0 and std 1 about -1.6 a step. Greedy, the model plays the data's means.
    assert!(
        before.return_mean > 6.0,
        "pre-trained return {}",
        before.return_mean
    );
    assert!(after.return_mean.is_finite() && after.episodes == 4);
    let metrics = std::fs::read_to_string(dir.path().join("ft/metrics.jsonl")).unwrap();
    let trained: Vec<serde_json::Value> = metrics
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["first_ratio_error"].is_number())
        .collect();
    assert_eq!(
        trained.len(),
        2,
        "the iterations after the critic's warm-up"
    );
    for line in &trained {
        let e = line["first_ratio_error"].as_f64().unwrap();
        assert!(e < 1e-5, "PPO's ratio is off 1 by {e}: {line}");
        let kl = line["kl_to_pretrained"].as_f64().unwrap();
        assert!(kl.is_finite() && kl >= 0.0, "{line}");
        assert_eq!(line["lambda"].as_array().unwrap().len(), 1, "{line}");
    }

    // A narrowed head: the rollouts play near the means (the pre-trained head's spread costs
    // about 0.3 a step: measured, 3.5 against 6.1 over the 8 steps), and the update scores
    // the actions under the same narrowed policy. With the scale at 1 the two runs are one.
    let narrow = text.replace("[ppo]\n", "[ppo]\naction_std_scale = 0.1\n");
    let mut narrow: FinetuneConfig =
        so2_madt::config::from_table(toml::from_str(&narrow).unwrap()).unwrap();
    narrow.out = dir.path().join("ft-narrow");
    finetune_on(&narrow, false, &bar, &make).unwrap();
    let lines = |run: &str| -> Vec<serde_json::Value> {
        std::fs::read_to_string(dir.path().join(run).join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .filter(|v: &serde_json::Value| v["kind"] == "train")
            .collect()
    };
    let (wide, narrowed) = (lines("ft"), lines("ft-narrow"));
    let first_return = |l: &[serde_json::Value]| l[0]["return_mean"].as_f64().unwrap();
    assert!(
        first_return(&narrowed) > first_return(&wide) + 1.0,
        "sampled returns of the pre-trained policy, narrowed {} and as trained {}",
        first_return(&narrowed),
        first_return(&wide)
    );
    for line in narrowed
        .iter()
        .filter(|l| l["first_ratio_error"].is_number())
    {
        let e = line["first_ratio_error"].as_f64().unwrap();
        assert!(e < 1e-5, "PPO's ratio is off 1 by {e}: {line}");
    }
}

#[test]
fn the_dt_pipeline_runs_on_an_env_defined_here() {
    let dir = tempfile::tempdir().unwrap();
    let policy = Noisy {
        rng: SplitMix64::new(7),
    };
    let behaviour = Behaviour {
        policy: "noisy".into(),
        params: serde_json::json!({ "p": 0.7 }),
    };
    let pretrained = record_and_pretrain(dir.path(), &make, policy, behaviour, "miss = 4.0");
    let bar = indicatif::ProgressBar::hidden();

    let text = format!(
        "checkpoint = \"{}\"\nout = \"{}\"\niterations = 3\nenvs = 2\nepisodes_per_env = 2\n\
         hidden = 16\n[ppo]\ncritic_warmup_iterations = 1\nminibatch_size = 16\n\
         actor_lr = 1e-4\n[eval]\nepisodes = 4\nevery_iterations = 3\n",
        pretrained.display(),
        dir.path().join("ft").display()
    );
    let config: FinetuneConfig =
        so2_madt::config::from_table(toml::from_str(&text).unwrap()).unwrap();
    // Environments other than the one pre-trained on are refused.
    let smac = so2_madt::env_factory::registry("smac:3m");
    let e = finetune_on(&config, false, &bar, &smac)
        .unwrap_err()
        .to_string();
    assert!(e.contains("pre-trained on test:cue-game"), "{e}");
    // A standard deviation's scale has nothing to scale on discrete actions.
    let mut scaled = config.clone();
    scaled.ppo.action_std_scale = 0.5;
    let e = finetune_on(&scaled, false, &bar, &make)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("action_std_scale") && e.contains("discrete"),
        "{e}"
    );
    scaled.ppo.action_std_scale = 0.0;
    let e = finetune_on(&scaled, false, &bar, &make)
        .unwrap_err()
        .to_string();
    assert!(e.contains("action_std_scale must be > 0"), "{e}");
    let summary = finetune_on(&config, false, &bar, &make).unwrap();
    assert_eq!(summary.env_steps, 3 * 4 * STEPS as u64);
    let after = summary.after.expect("a final evaluation");
    assert!(after.return_mean.is_finite() && after.episodes == 4);
    let metrics = std::fs::read_to_string(dir.path().join("ft/metrics.jsonl")).unwrap();
    let ratios: Vec<f64> = metrics
        .lines()
        .filter_map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            v["first_ratio_error"].as_f64()
        })
        .collect();
    assert_eq!(ratios.len(), 2, "the iterations after the critic's warm-up");
    assert!(ratios.iter().all(|e| *e < 1e-5), "{ratios:?}");

    let eval = |checkpoint: std::path::PathBuf| {
        evaluate_on(
            &EvalConfig {
                checkpoint,
                env: "test:cue-game".into(),
                episodes: 8,
                envs: 2,
                seed: 9,
                target_return: None,
                budgets: None,
                sample: Some(false),
            },
            &make,
            |_, _| {},
        )
        .unwrap()
    };
    // The acting loop refuses rows out of range or given twice, and buffers that do not match.
    let spec = CueGame::new().spec().clone();
    let task = so2_madt::policy::task_of(&spec).unwrap();
    let (model, _) =
        so2_madt::model::load_checkpoint(&pretrained, Some(&task), &candle_core::Device::Cpu)
            .unwrap();
    let conditioning = so2_madt::policy::Conditioning::load(&pretrained).unwrap();
    let actor = so2_madt::policy::DtActor::new(&model, conditioning, 2, 0).unwrap();
    let e = actor
        .with_std_scale(0.0)
        .err()
        .expect("a scale of 0")
        .to_string();
    assert!(e.contains("> 0"), "{e}");
    let conditioning = so2_madt::policy::Conditioning::load(&pretrained).unwrap();
    let mut actor = so2_madt::policy::DtActor::new(&model, conditioning, 2, 0).unwrap();
    let b = StepBuffers::new(&spec);
    assert!(actor.begin_episode(2).is_err() && actor.order(2).is_err());
    actor.begin_episode(0).unwrap();
    assert!(actor.act(&[0, 0], &[&b, &b]).is_err());
    assert!(actor.act(&[3], &[&b]).is_err());
    assert!(actor.act(&[0], &[&b, &b]).is_err());
    let before = eval(pretrained);
    let tuned = eval(dir.path().join("ft/checkpoint"));
    assert_eq!((before.episodes, tuned.episodes), (8, 8));
    // The data plays the optimum's part with probability 0.7 per agent (about 5.1 of the
    // optimum's 8 an episode, uniform play 8/9): conditioned on a high return, the model
    // plays better than its data.
    assert!(
        before.return_mean >= 6.0,
        "pre-trained return {}",
        before.return_mean
    );
    // Another registry-free env id than the checkpoint's is refused.
    let other = EvalConfig {
        env: "smac:3m".into(),
        checkpoint: dir.path().join("ft/checkpoint"),
        episodes: 1,
        envs: 1,
        seed: 0,
        target_return: None,
        budgets: None,
        sample: None,
    };
    assert!(evaluate_on(&other, &make, |_, _| {}).is_err());

    // The fine-tuned policy records a dataset on the same env, read back whole.
    let collect = |policy: &str, env: &str, out: &str| CollectConfig {
        env: env.into(),
        policy: policy.parse().unwrap(),
        quality: Quality::Good,
        episodes: 6,
        seed: 3,
        envs: 2,
        shard_bytes: 1 << 20,
        out: dir.path().join(out),
    };
    let checkpoint = format!("checkpoint:{}", dir.path().join("ft/checkpoint").display());
    let manifest = collect_on(
        &collect(&checkpoint, "test:cue-game", "own"),
        &make,
        |_, _| {},
    )
    .unwrap();
    assert_eq!(manifest.episodes, 6);
    let read = madt_data::Dataset::open(dir.path().join("own")).unwrap();
    assert_eq!(
        (read.len(), read.manifest().env_id.as_str()),
        (6, "test:cue-game")
    );
    assert_eq!(read.manifest().behaviour.policy, "checkpoint");
    // Another id than the env's, and the simulator's scripted policies, are refused.
    let wrong = collect_on(&collect(&checkpoint, "smac:3m", "wrong"), &make, |_, _| {});
    assert!(wrong.unwrap_err().to_string().contains("test:cue-game"));
    let scripted = collect_on(
        &collect("heuristic", "test:cue-game", "s"),
        &make,
        |_, _| {},
    );
    assert!(scripted.unwrap_err().to_string().contains("scripted"));
    let none = CollectConfig {
        episodes: 0,
        ..collect(&checkpoint, "test:cue-game", "none")
    };
    let e = collect_on(&none, &make, |_, _| {}).unwrap_err().to_string();
    assert!(e.contains("at least 1"), "{e}");
}
