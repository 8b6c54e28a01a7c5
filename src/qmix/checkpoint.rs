//! A QMIX checkpoint directory: the agents' network and the mixer and their targets, the
//! optimiser's moments, the episode replay and the trainer's state (its config, env steps,
//! the sampling stream, the environments' running episodes and the agents' recurrent states
//! in them), everything a run needs to go on with `--resume` as if never stopped. This
//! module owns every file name in it.

use std::path::Path;

use anyhow::Context;
use madt_envs::{EnvSpec, VecEnvState};
use madt_model::kernels::GruNet;
use serde::{Deserialize, Serialize};

use super::QmixConfig;
use super::replay::{Episode, EpisodeBuffer, EpisodeDims};
use super::update::Learner;
use crate::evaluate::EpisodeTally;
use crate::mappo::Trunk;
use crate::run_dir::RngState;

/// The trainer state.
pub(crate) const TRAINER_STATE: &str = "qmix.json";
/// The optimiser's moments, `qmix.m` and `qmix.v`.
const OPTIMIZER: &str = "optimizer.safetensors";
/// The episode replay ([`EpisodeBuffer::save`]).
const REPLAY: &str = "replay.safetensors";
/// The networks and their targets.
const AGENT: &str = "agent.safetensors";
const TARGET_AGENT: &str = "target-agent.safetensors";
const MIXER: &str = "mixer.safetensors";
const TARGET_MIXER: &str = "target-mixer.safetensors";

/// `qmix.json`.
#[derive(Debug, Serialize, Deserialize)]
struct TrainerState {
    config: QmixConfig,
    env_steps: u64,
    optimizer_steps: u64,
    run: RunState,
}

/// What the training loop carries from one step to the next besides the networks.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub(super) struct RunState {
    pub gradient_steps: u64,
    /// Episodes ended, and how many had when the last gradient step and target copy came.
    pub episodes: u64,
    pub episodes_at_update: u64,
    pub episodes_at_target: u64,
    /// When the next train line is due, and the episodes it will count so far.
    pub next_log: u64,
    pub tally: EpisodeTally,
    /// The exploration and sampling stream, where it stands.
    pub rng: RngState,
    /// The environments' running episodes, as the VecEnv and as the replay will keep them.
    pub envs: VecEnvState,
    pub running: Vec<Episode>,
    /// The agents' recurrent states in them, `[E, N, H]`.
    pub hidden: Vec<f32>,
    /// The replay's next slot.
    pub replay_next: usize,
}

/// Refuses a trainer state at `path` whose running episodes and recurrent states (`width`
/// values) are not those of `envs` environments, or whose episodes do not fit `dims`.
pub(crate) fn check_running(
    path: &Path,
    (running, hidden): (&[Episode], &[f32]),
    envs: usize,
    width: usize,
    dims: &EpisodeDims,
) -> anyhow::Result<()> {
    anyhow::ensure!(
        running.len() == envs && hidden.len() == width,
        "{}: {} running episodes and {} recurrent-state values for {envs} environments",
        path.display(),
        running.len(),
        hidden.len(),
    );
    if let Some(i) = running.iter().position(|e| !e.fits(dims)) {
        anyhow::bail!(
            "{}: running episode {i} ({} steps) does not fit the env's sizes {dims:?}",
            path.display(),
            running[i].steps()
        );
    }
    Ok(())
}

pub(crate) fn save_net(net: &GruNet, path: &Path) -> anyhow::Result<()> {
    Trunk::Gru(net.clone()).save(&[], path)
}

pub(crate) fn load_net(net: &mut GruNet, path: &Path) -> anyhow::Result<()> {
    let mut trunk = Trunk::Gru(net.clone());
    trunk
        .load(&mut [], path)
        .with_context(|| format!("{}", path.display()))?;
    if let Trunk::Gru(loaded) = trunk {
        *net = loaded;
    }
    Ok(())
}

fn trainer_state(dir: &Path) -> anyhow::Result<TrainerState> {
    let resume = "train --algo qmix --resume";
    crate::run_dir::read_trainer_state(dir, TRAINER_STATE, "QMIX", resume)
}

/// The config of the QMIX checkpoint in `dir`.
pub(super) fn trained_config(dir: &Path) -> anyhow::Result<QmixConfig> {
    Ok(trainer_state(dir)?.config)
}

/// The file of the agents' network in the checkpoint `dir`.
pub(super) fn agent_file(dir: &Path) -> std::path::PathBuf {
    dir.join(AGENT)
}

/// Replaces `dir` with the learner's networks, optimiser, the replay and the run's state
/// after `env_steps` steps, atomically.
pub(super) fn save(
    learner: &Learner,
    buffer: &EpisodeBuffer,
    dir: &Path,
    spec: &EnvSpec,
    config: &QmixConfig,
    env_steps: u64,
    run: RunState,
) -> anyhow::Result<()> {
    crate::run_dir::replace_dir(dir, Some(spec), |tmp| {
        save_net(&learner.agent, &tmp.join(AGENT))?;
        save_net(&learner.target_agent, &tmp.join(TARGET_AGENT))?;
        learner.mixer.save(&tmp.join(MIXER))?;
        learner.target_mixer.save(&tmp.join(TARGET_MIXER))?;
        crate::run_dir::save_moments(&tmp.join(OPTIMIZER), &[("qmix".into(), &learner.opt)])?;
        buffer.save(&tmp.join(REPLAY))?;
        let state = TrainerState {
            config: config.clone(),
            env_steps,
            optimizer_steps: learner.opt.steps(),
            run,
        };
        crate::run_dir::write_json(&tmp.join(TRAINER_STATE), &state)
    })
}

/// Loads a checkpoint [`save`] wrote into `learner` (built for `config` and environments of
/// `spec`); returns the replay, the env steps and the run state to go on from. The
/// checkpoint's config must be `config` but for `total_env_steps` (which may be raised to
/// extend a run).
pub(super) fn resume(
    learner: &mut Learner,
    dims: EpisodeDims,
    dir: &Path,
    spec: &EnvSpec,
    config: &QmixConfig,
) -> anyhow::Result<(EpisodeBuffer, u64, RunState)> {
    crate::run_dir::verify(dir)?;
    crate::run_dir::check_env(dir, spec)?;
    let state = trainer_state(dir)?;
    let same = QmixConfig {
        total_env_steps: config.total_env_steps,
        ..state.config.clone()
    };
    crate::run_dir::ensure_same_config(dir, &same, config, "total_env_steps")?;
    let run = state.run;
    let width = config.envs * dims.agents * learner.agent.hidden();
    let running = (&run.running[..], &run.hidden[..]);
    check_running(&dir.join(TRAINER_STATE), running, config.envs, width, &dims)?;
    load_net(&mut learner.agent, &dir.join(AGENT))?;
    load_net(&mut learner.target_agent, &dir.join(TARGET_AGENT))?;
    learner.mixer.load(&dir.join(MIXER))?;
    learner.target_mixer.load(&dir.join(TARGET_MIXER))?;
    crate::run_dir::load_moments(
        &dir.join(OPTIMIZER),
        [("qmix".to_owned(), &mut learner.opt)],
        &[state.optimizer_steps],
    )?;
    let buffer = EpisodeBuffer::load(dims, config.buffer_size, &dir.join(REPLAY), run.replay_next)?;
    Ok((buffer, state.env_steps, run))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A trainer state's running episodes must be the environments' and of the env's sizes:
    /// a miscounted one, or one whose action is beyond the env's, is refused with the file.
    #[test]
    fn running_episodes_of_another_shape_are_refused() {
        let dims = EpisodeDims {
            agents: 2,
            obs: 1,
            state: 1,
            actions: 3,
            limit: 4,
        };
        let start = Episode {
            obs: vec![0.5; 2],
            state: vec![0.0],
            avail: vec![1; 6],
            ..Episode::default()
        };
        let mut stepped = start.clone();
        stepped.actions = vec![2, 1];
        stepped.rewards = vec![1.0];
        stepped.obs.extend([0.0; 2]);
        stepped.state.push(0.0);
        stepped.avail.extend([1; 6]);
        let path = Path::new("ckpt/qmix.json");
        let ok = [start.clone(), stepped.clone()];
        check_running(path, (&ok, &[0.0; 8]), 2, 8, &dims).unwrap();
        let e = check_running(path, (&ok[..1], &[0.0; 8]), 2, 8, &dims).unwrap_err();
        assert!(format!("{e:#}").contains("1 running episodes"), "{e:#}");
        stepped.actions[0] = 3;
        let beyond = [start, stepped];
        let e = check_running(path, (&beyond, &[0.0; 8]), 2, 8, &dims).unwrap_err();
        assert!(
            format!("{e:#}").contains("ckpt/qmix.json: running episode 1"),
            "{e:#}"
        );
    }
}
