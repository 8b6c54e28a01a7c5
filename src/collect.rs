//! Collecting offline datasets: behaviour policies at several qualities, recorded on a
//! `VecEnv` into the dataset format of `madt-data`.

use std::path::PathBuf;

use anyhow::{Context, bail};
use madt_data::{
    ActionsMut, Behaviour, BehaviourPolicy, DatasetHeader, DatasetWriter, Manifest, record,
};
use madt_envs::seed::{SplitMix64, derive_seed};
use madt_envs::smac::{HeuristicPolicy, SmacEnv, Temper};
use madt_envs::{ActionSpace, Actions, MultiAgentEnv, StepBuffers, VecEnv, random_valid_actions};
use madt_ppo::ActionMode;
use serde::{Deserialize, Serialize};

use crate::env_factory::EnvFactory;
use crate::mappo::TrainedPolicy;

/// Data quality: the behaviour policy's per-agent chance of a random valid action (for
/// continuous actions, a uniform draw from the action box) instead of its own (`good` 0.05, `medium` 0.3, `poor` 0.7); `mixed` draws the level, and for scripted
/// policies the temper too, per episode, so the data spans returns and safety costs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Quality {
    /// epsilon 0.7.
    Poor,
    /// epsilon 0.3.
    Medium,
    /// epsilon 0.05.
    Good,
    /// A per-episode mixture of the three (and of cautious and reckless tempers).
    Mixed,
}

impl Quality {
    const LEVELS: [f32; 3] = [0.05, 0.3, 0.7];

    fn epsilon(self, rng: &mut SplitMix64) -> f32 {
        match self {
            Quality::Poor => 0.7,
            Quality::Medium => 0.3,
            Quality::Good => 0.05,
            Quality::Mixed => Self::LEVELS[rng.below(3)],
        }
    }

    /// The epsilon the manifest records: the level, or the levels `mixed` draws from.
    fn epsilon_json(self) -> serde_json::Value {
        match self {
            Quality::Mixed => serde_json::json!(Self::LEVELS),
            q => serde_json::json!(q.epsilon(&mut SplitMix64::new(0))),
        }
    }

    /// Its name as the manifest stores it.
    pub fn name(self) -> &'static str {
        match self {
            Quality::Poor => "poor",
            Quality::Medium => "medium",
            Quality::Good => "good",
            Quality::Mixed => "mixed",
        }
    }
}

/// A behaviour policy by name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum PolicyName {
    /// SMAC's heuristic ([`Temper::Plain`]).
    Heuristic,
    /// The heuristic that avoids hazards and pulls low-health units back.
    Cautious,
    /// The heuristic that ignores hazards and keeps low-health units engaged.
    Reckless,
    /// The heuristic that waits for the enemy to come into range and avoids hazards.
    Patient,
    /// Uniformly random valid actions.
    Random,
    /// A saved Decision Transformer checkpoint.
    Checkpoint(PathBuf),
    /// The actors of a `train` checkpoint (MAPPO, MAPPO-L or HAPPO, discrete or continuous
    /// actions), sampling their actions; with several checkpoints (`mappo:DIR,DIR,...`), one
    /// drawn per episode (data mixed by checkpoint, as D4RL's replay datasets are).
    Mappo(Vec<PathBuf>),
}

impl std::str::FromStr for PolicyName {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "heuristic" => Ok(Self::Heuristic),
            "cautious" => Ok(Self::Cautious),
            "reckless" => Ok(Self::Reckless),
            "patient" => Ok(Self::Patient),
            "random" => Ok(Self::Random),
            _ => match (s.strip_prefix("checkpoint:"), s.strip_prefix("mappo:")) {
                (Some(dir), _) if !dir.is_empty() => Ok(Self::Checkpoint(dir.into())),
                (_, Some(dirs)) if !dirs.split(',').any(str::is_empty) => {
                    Ok(Self::Mappo(dirs.split(',').map(PathBuf::from).collect()))
                }
                _ => Err(format!(
                    "unknown policy `{s}`: use heuristic, cautious, reckless, patient, \
                     random, checkpoint:DIR or mappo:DIR[,DIR...]"
                )),
            },
        }
    }
}

/// What to collect.
#[derive(Debug, Clone)]
pub struct CollectConfig {
    /// Environment id (`smac:<map>`).
    pub env: String,
    /// Behaviour policy.
    pub policy: PolicyName,
    /// Quality level.
    pub quality: Quality,
    /// Episodes to record.
    pub episodes: usize,
    /// Base seed of episodes and of the policy's randomness.
    pub seed: u64,
    /// Environments stepped together.
    pub envs: usize,
    /// Shards close after this many bytes of arrays.
    pub shard_bytes: usize,
    /// Output directory.
    pub out: PathBuf,
}

/// The SMAC behaviour policies with epsilon-random noise, one scripted policy per env.
struct SmacBehaviour {
    scripted: Vec<HeuristicPolicy>,
    tempers: Option<[Temper; 2]>,
    rng: Vec<SplitMix64>,
    epsilon: Vec<f32>,
    quality: Quality,
    random: bool,
    n_actions: usize,
}

impl BehaviourPolicy<SmacEnv> for SmacBehaviour {
    fn begin_episode(&mut self, i: usize, env: &SmacEnv) {
        self.epsilon[i] = self.quality.epsilon(&mut self.rng[i]);
        if let Some(tempers) = self.tempers {
            self.scripted[i] = HeuristicPolicy::with_temper(env, tempers[self.rng[i].below(2)]);
        }
        self.scripted[i].reset();
    }

    fn act(
        &mut self,
        i: usize,
        env: &SmacEnv,
        buffers: &StepBuffers,
        out: ActionsMut<'_>,
    ) -> madt_data::Result<()> {
        let out = out.discrete("a SMAC behaviour policy")?;
        let rng = &mut self.rng[i];
        if self.random {
            random_valid_actions(&buffers.avail, self.n_actions, rng, out);
            return Ok(());
        }
        self.scripted[i].actions(env, &buffers.avail, out);
        explore(out, &buffers.avail, self.n_actions, self.epsilon[i], rng);
        Ok(())
    }
}

/// Replaces each agent's action by a random valid one with probability `epsilon`.
fn explore(out: &mut [u32], avail: &[u8], n_actions: usize, epsilon: f32, rng: &mut SplitMix64) {
    for (a, action) in out.iter_mut().enumerate() {
        if rng.next_f32() < epsilon {
            let row = &avail[a * n_actions..(a + 1) * n_actions];
            random_valid_actions(row, n_actions, rng, std::slice::from_mut(action));
        }
    }
}

/// A trained MAPPO, MAPPO-L or HAPPO policy sampling its actions, one environment at a time,
/// with the quality's epsilon-random actions on top (the way SMAC's offline datasets are made
/// from trained policies): a random valid action for a discrete agent, a uniform draw from
/// the action box for a continuous one.
struct MappoBehaviour {
    policies: Vec<TrainedPolicy>,
    /// The policy each env's episode plays.
    playing: Vec<usize>,
    rng: Vec<SplitMix64>,
    epsilon: Vec<f32>,
    quality: Quality,
    n_agents: usize,
    n_actions: usize,
    /// Each agent's action box (continuous actions).
    boxes: Vec<(usize, f32, f32)>,
}

impl MappoBehaviour {
    fn act_one(&mut self, i: usize, b: &StepBuffers, out: ActionsMut<'_>) -> anyhow::Result<()> {
        let rng = &mut self.rng[i];
        let acted = self.policies[self.playing[i]].act(
            &b.obs,
            &b.avail,
            self.n_agents,
            ActionMode::Sample,
            rng,
        )?;
        match (acted, out) {
            (Actions::Discrete(a), ActionsMut::Discrete(out)) => {
                out.copy_from_slice(a);
                explore(out, &b.avail, self.n_actions, self.epsilon[i], rng);
            }
            (Actions::Continuous(a), ActionsMut::Continuous(out)) => {
                out.copy_from_slice(a);
                let mut at = 0;
                for &(dim, low, high) in &self.boxes {
                    if rng.next_f32() < self.epsilon[i] {
                        for x in &mut out[at..at + dim] {
                            *x = rng.uniform(low, high);
                        }
                    }
                    at += dim;
                }
            }
            _ => bail!("the policy's actions are not of the environment's kind"),
        }
        Ok(())
    }
}

impl<E: MultiAgentEnv> BehaviourPolicy<E> for MappoBehaviour {
    fn begin_episode(&mut self, i: usize, _env: &E) {
        self.epsilon[i] = self.quality.epsilon(&mut self.rng[i]);
        // One checkpoint draws nothing: its datasets stay those of before several were taken.
        if self.policies.len() > 1 {
            self.playing[i] = self.rng[i].below(self.policies.len());
        }
    }

    fn act(
        &mut self,
        i: usize,
        _env: &E,
        buffers: &StepBuffers,
        out: ActionsMut<'_>,
    ) -> madt_data::Result<()> {
        self.act_one(i, buffers, out)
            .map_err(|e| madt_data::DataError::Policy(format!("MAPPO policy in env {i}: {e:#}")))
    }
}

/// A collection needs at least one episode and one env.
fn check_counts(config: &CollectConfig) -> anyhow::Result<()> {
    if config.episodes == 0 || config.envs == 0 {
        bail!("--episodes and --envs must be at least 1");
    }
    Ok(())
}

/// Records a dataset; `progress(episodes_done, env_steps)` is called after each episode.
pub fn collect(
    config: &CollectConfig,
    progress: impl FnMut(usize, usize),
) -> anyhow::Result<Manifest> {
    if matches!(
        config.policy,
        PolicyName::Checkpoint(_) | PolicyName::Mappo(_)
    ) {
        return collect_on(config, &crate::env_factory::registry(&config.env), progress);
    }
    check_counts(config)?;
    if config.env.ends_with(madt_envs::GLOBAL_SUFFIX) {
        bail!(
            "the scripted policies play the SMAC-compatible simulator itself, not `{}`: collect \
             with checkpoint:DIR or mappo:DIR there",
            config.env
        );
    }
    if !config.env.starts_with("smac:") {
        bail!(
            "the scripted policies are written for the SMAC-compatible simulator (`smac:<map>`); \
             `{}` needs --policy checkpoint:DIR",
            config.env
        );
    }
    if config.quality == Quality::Mixed
        && matches!(
            config.policy,
            PolicyName::Cautious | PolicyName::Reckless | PolicyName::Patient
        )
    {
        bail!(
            "--quality mixed draws the temper of every episode (cautious or reckless), which \
             would replace the one --policy names: use --policy heuristic with it, or another \
             quality"
        );
    }
    let (temper, random, policy_name) = match &config.policy {
        PolicyName::Heuristic => (Temper::Plain, false, "heuristic"),
        PolicyName::Cautious => (Temper::Cautious, false, "cautious"),
        PolicyName::Reckless => (Temper::Reckless, false, "reckless"),
        PolicyName::Patient => (Temper::Patient, false, "patient"),
        PolicyName::Random => (Temper::Plain, true, "random"),
        PolicyName::Checkpoint(_) | PolicyName::Mappo(_) => unreachable!("handled above"),
    };
    let envs = (0..config.envs)
        .map(|_| SmacEnv::from_id(&config.env))
        .collect::<Result<Vec<_>, _>>()?;
    let threads = config
        .envs
        .min(std::thread::available_parallelism().map_or(1, |n| n.get()));
    let mut vec = VecEnv::new(envs, config.seed, threads)?;
    let spec = vec.spec().clone();
    let n_actions = spec.n_actions().context("SMAC actions are discrete")?;
    let mixed_tempers = (config.quality == Quality::Mixed && !random)
        .then_some([Temper::Cautious, Temper::Reckless]);
    let mut policy = SmacBehaviour {
        scripted: (0..config.envs)
            .map(|i| HeuristicPolicy::with_temper(vec.env(i), temper))
            .collect(),
        tempers: mixed_tempers,
        rng: (0..config.envs)
            .map(|i| SplitMix64::new(derive_seed(config.seed, 0xB0, i as u64)))
            .collect(),
        epsilon: vec![0.0; config.envs],
        quality: config.quality,
        random,
        n_actions,
    };
    let header = DatasetHeader {
        env_spec: spec,
        quality: config.quality.name().to_owned(),
        behaviour: Behaviour {
            policy: policy_name.to_owned(),
            params: serde_json::json!({
                "epsilon": config.quality.epsilon_json(),
                "tempers": mixed_tempers.map(|t| t.map(|t| format!("{t:?}").to_lowercase())),
                "envs": config.envs,
            }),
        },
        seed: config.seed,
    };
    write_dataset(config, header, &mut vec, &mut policy, progress)
}

/// [`collect`] with a learned policy (`checkpoint:DIR` or `mappo:DIR`) on the environments
/// `make_env` makes (their spec's id must be `config.env`): a user's own environment records
/// datasets without the id registry. The scripted policies are the simulator's own and need
/// [`collect`].
pub fn collect_on(
    config: &CollectConfig,
    make_env: EnvFactory<'_>,
    progress: impl FnMut(usize, usize),
) -> anyhow::Result<Manifest> {
    check_counts(config)?;
    let mut vec = crate::env_factory::vec_env(make_env, config.envs, config.seed)?;
    anyhow::ensure!(
        vec.spec().id == config.env,
        "collecting on {}, but the environments made are {}",
        config.env,
        vec.spec().id
    );
    match &config.policy {
        PolicyName::Checkpoint(dir) => collect_from_checkpoint(config, dir, &mut vec, progress),
        PolicyName::Mappo(dirs) => collect_from_mappo(config, dirs, &mut vec, progress),
        scripted => bail!(
            "--policy {scripted:?} is one of the SMAC-compatible simulator's scripted policies: \
             collect_on takes checkpoint:DIR or mappo:DIR"
        ),
    }
}

/// Records a dataset with a saved Decision Transformer on any environment.
fn collect_from_checkpoint(
    config: &CollectConfig,
    dir: &std::path::Path,
    vec: &mut VecEnv<Box<dyn MultiAgentEnv>>,
    progress: impl FnMut(usize, usize),
) -> anyhow::Result<Manifest> {
    let spec = vec.spec().clone();
    let mut policy = crate::policy::CheckpointPolicy::load(dir, &spec, config.envs, config.seed)?;
    let conditioning = std::fs::read_to_string(dir.join(crate::policy::CONDITIONING))?;
    let header = DatasetHeader {
        env_spec: spec,
        quality: config.quality.name().to_owned(),
        behaviour: Behaviour {
            policy: "checkpoint".to_owned(),
            params: serde_json::json!({
                "checkpoint": dir.display().to_string(),
                "conditioning": serde_json::from_str::<serde_json::Value>(&conditioning)?,
                "envs": config.envs,
            }),
        },
        seed: config.seed,
    };
    write_dataset(config, header, vec, &mut policy, progress)
}

/// Records a dataset with trained MAPPO, MAPPO-L or HAPPO policies (discrete or continuous
/// actions, their input statistics applied), one drawn per episode.
fn collect_from_mappo(
    config: &CollectConfig,
    dirs: &[PathBuf],
    vec: &mut VecEnv<Box<dyn MultiAgentEnv>>,
    progress: impl FnMut(usize, usize),
) -> anyhow::Result<Manifest> {
    let spec = vec.spec().clone();
    let boxes = spec
        .action_spaces
        .iter()
        .filter_map(|a| match *a {
            ActionSpace::Continuous { dim, low, high } => Some((dim, low, high)),
            ActionSpace::Discrete { .. } => None,
        })
        .collect();
    anyhow::ensure!(!dirs.is_empty(), "mappo: names no checkpoint");
    let mut policy = MappoBehaviour {
        policies: dirs
            .iter()
            .map(|dir| crate::mappo::load_policy(dir, &spec))
            .collect::<anyhow::Result<_>>()?,
        playing: vec![0; config.envs],
        rng: (0..config.envs)
            .map(|i| SplitMix64::new(derive_seed(config.seed, 0xB1, i as u64)))
            .collect(),
        epsilon: vec![0.0; config.envs],
        quality: config.quality,
        n_agents: spec.n_agents(),
        n_actions: spec.n_actions().unwrap_or(0),
        boxes,
    };
    let header = DatasetHeader {
        env_spec: spec,
        quality: config.quality.name().to_owned(),
        behaviour: Behaviour {
            policy: "mappo".to_owned(),
            params: match dirs {
                [dir] => serde_json::json!({
                    "checkpoint": dir.display().to_string(),
                    "epsilon": config.quality.epsilon_json(),
                    "envs": config.envs,
                }),
                _ => serde_json::json!({
                    "checkpoints": dirs.iter().map(|d| d.display().to_string()).collect::<Vec<_>>(),
                    "epsilon": config.quality.epsilon_json(),
                    "envs": config.envs,
                }),
            },
        },
        seed: config.seed,
    };
    write_dataset(config, header, vec, &mut policy, progress)
}

/// Records `config.episodes` episodes with `policy` into a new dataset.
fn write_dataset<E: madt_envs::MultiAgentEnv, P: BehaviourPolicy<E>>(
    config: &CollectConfig,
    header: DatasetHeader,
    envs: &mut VecEnv<E>,
    policy: &mut P,
    mut progress: impl FnMut(usize, usize),
) -> anyhow::Result<Manifest> {
    let mut writer = DatasetWriter::create(&config.out, header, config.shard_bytes)?;
    let mut steps = 0;
    record(envs, policy, config.episodes, |episode| {
        steps += episode.len();
        writer.push(&episode)?;
        progress(writer.episodes(), steps);
        Ok(())
    })?;
    Ok(writer.finish()?)
}
