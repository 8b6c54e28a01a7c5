//! [`MaMujocoEnv`]: one MaMuJoCo task stepped by MuJoCo through mujoco-rs.

use std::path::PathBuf;
use std::sync::Arc;

use mujoco_rs::prelude::{MjData, MjModel};

use super::robots::{Dynamics, Robot, Source};
use super::{AgentLayout, Task};
use crate::seed::SplitMix64;
use crate::{
    Actions, EnvError, EnvSpec, EpisodeStats, MultiAgentEnv, Result, StepBuffers,
    check_continuous_actions,
};

/// Folder of Gymnasium's MJCF files: `$SO2_MADT_MUJOCO_ASSETS`, else the workspace's
/// `vendor/mujoco/assets` that `scripts/setup-mujoco.sh` fills.
pub fn assets_dir() -> PathBuf {
    std::env::var_os("SO2_MADT_MUJOCO_ASSETS").map_or_else(assets_dir_default, PathBuf::from)
}

/// The workspace's `vendor/mujoco/assets`, whatever `$SO2_MADT_MUJOCO_ASSETS` says.
pub fn assets_dir_default() -> PathBuf {
    PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../vendor/mujoco/assets"
    ))
}

/// A multi-agent MuJoCo task (see the [module docs](super)).
pub struct MaMujocoEnv {
    task: &'static Task,
    spec: EnvSpec,
    dynamics: Dynamics,
    layouts: Vec<AgentLayout>,
    state: Vec<Source>,
    data: MjData<Arc<MjModel>>,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
    dt: f64,
    stats: EpisodeStats,
    speed: f64,
    running: bool,
}

impl std::fmt::Debug for MaMujocoEnv {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MaMujocoEnv")
            .field("id", &self.spec.id)
            .finish_non_exhaustive()
    }
}

impl MaMujocoEnv {
    /// The environment of `mamujoco:<Robot>-<conf>`, its model loaded from [`assets_dir`].
    pub fn from_id(id: &str) -> Result<Self> {
        let task = Task::from_id(id)?;
        // SAFETY: mj_version only reads a constant of the loaded library.
        let linked = unsafe { mujoco_rs::mujoco_c::mj_version() } as u32;
        if linked != mujoco_rs::mujoco_c::mjVERSION_HEADER {
            return Err(EnvError::MujocoUnavailable(format!(
                "the loaded libmujoco is version {linked}, these bindings need {}: run \
                 scripts/setup-mujoco.sh and rebuild",
                mujoco_rs::mujoco_c::mjVERSION_HEADER
            )));
        }
        let path = assets_dir().join(task.robot.xml_file());
        if !path.is_file() {
            return Err(EnvError::MujocoUnavailable(format!(
                "{} not found: run scripts/setup-mujoco.sh (or set SO2_MADT_MUJOCO_ASSETS)",
                path.display()
            )));
        }
        let model = MjModel::from_xml(&path)
            .map_err(|e| EnvError::Physics(format!("loading {}: {e}", path.display())))?;
        let m = model.ffi();
        let found = (
            m.nq as usize,
            m.nv as usize,
            m.nu as usize,
            m.nbody as usize,
        );
        let (nq, nv) = task.robot.dofs();
        let expected = (nq, nv, task.robot.joints().len(), task.robot.n_bodies());
        if found != expected {
            return Err(EnvError::Physics(format!(
                "{} has (nq, nv, nu, nbody) = {found:?}, {} needs {expected:?}: \
                 not Gymnasium 1.4's file?",
                path.display(),
                task.robot.name()
            )));
        }
        let dynamics = task.robot.dynamics();
        let dt = m.opt.timestep * dynamics.frame_skip as f64;
        let model = Arc::new(model);
        let data = MjData::try_new(model).map_err(|e| EnvError::Physics(e.to_string()))?;
        Ok(Self {
            task,
            spec: task.spec(),
            dynamics,
            layouts: task.layouts(),
            state: task.robot.state_sources(),
            init_qpos: data.qpos().to_vec(),
            init_qvel: data.qvel().to_vec(),
            data,
            dt,
            stats: EpisodeStats::new(1),
            speed: 0.0,
            running: false,
        })
    }

    /// The task this environment runs.
    pub fn task(&self) -> &'static Task {
        self.task
    }

    /// Seconds of simulated time per step (`timestep * frame_skip`).
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// The speed the velocity cost compared with its threshold at the last step (`|vx|`, Ant:
    /// `sqrt(vx^2 + vy^2)`; 0 after a reset).
    pub fn speed(&self) -> f64 {
        self.speed
    }

    /// Starts an episode from exactly `qpos` and `qvel` (no reset noise), as Gymnasium's
    /// `set_state` after `mj_resetData`: for fixed initial states and parity tests.
    pub fn reset_to(&mut self, qpos: &[f64], qvel: &[f64], out: &mut StepBuffers) -> Result<()> {
        out.check(&self.spec)?;
        let (nq, nv) = self.task.robot.dofs();
        if qpos.len() != nq || qvel.len() != nv || !qpos.iter().chain(qvel).all(|v| v.is_finite()) {
            return Err(EnvError::InvalidInitialState(format!(
                "{} needs {nq} finite qpos and {nv} finite qvel values, got {} and {}",
                self.spec.id,
                qpos.len(),
                qvel.len()
            )));
        }
        self.data.reset();
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.start_episode(out);
        Ok(())
    }

    /// Finishes a reset once `qpos` and `qvel` hold the initial state.
    fn start_episode(&mut self, out: &mut StepBuffers) {
        self.data.forward();
        self.stats.reset();
        self.speed = 0.0;
        self.running = true;
        out.reward = 0.0;
        out.violations.fill(0.0);
        out.terminated = false;
        out.truncated = false;
        self.write_observations(out);
        self.stats.write(&mut out.info);
    }

    /// The torso's planar position whose change per `dt` is the velocity Gymnasium rewards:
    /// the root slide joint's `qpos[0]`, or for Ant the torso body's `xpos[:2]`.
    fn position(&self) -> [f64; 2] {
        match self.task.robot {
            Robot::Ant => {
                let p = self.data.xpos()[1];
                [p[0], p[1]]
            }
            _ => [self.data.qpos()[0], 0.0],
        }
    }

    fn healthy(&self) -> bool {
        let qpos = self.data.qpos();
        let qvel = self.data.qvel();
        let (z, angle) = (qpos[1], qpos[2]);
        match self.task.robot {
            Robot::HalfCheetah => true,
            Robot::Walker2d => 0.8 < z && z < 2.0 && -1.0 < angle && angle < 1.0,
            Robot::Hopper => {
                let state_ok = qpos[2..]
                    .iter()
                    .chain(qvel)
                    .all(|v| -100.0 < *v && *v < 100.0);
                state_ok && 0.7 < z && -0.2 < angle && angle < 0.2
            }
            Robot::Ant => {
                qpos.iter().chain(qvel).all(|v| v.is_finite()) && (0.2..=1.0).contains(&qpos[2])
            }
        }
    }

    fn write_observations(&self, out: &mut StepBuffers) {
        let (qpos, qvel, cfrc) = (self.data.qpos(), self.data.qvel(), self.data.cfrc_ext());
        let read = |s: &Source| -> f32 {
            (match *s {
                Source::Qpos(i) => qpos[i],
                Source::Qvel(i) => qvel[i],
                Source::QvelClipped(i) => qvel[i].clamp(-10.0, 10.0),
                Source::ContactForce { body, component } => cfrc[body][component].clamp(-1.0, 1.0),
            }) as f32
        };
        for (agent, layout) in self.layouts.iter().enumerate() {
            let row = out.obs_of_mut(agent);
            for (dst, s) in row.iter_mut().zip(&layout.obs) {
                *dst = read(s);
            }
            row[layout.obs.len()..].fill(0.0);
        }
        for (dst, s) in out.state.iter_mut().zip(&self.state) {
            *dst = read(s);
        }
    }
}

impl MultiAgentEnv for MaMujocoEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, out: &mut StepBuffers) -> Result<()> {
        out.check(&self.spec)?;
        let mut rng = SplitMix64::new(seed);
        let scale = self.dynamics.reset_noise_scale;
        let uniform = |rng: &mut SplitMix64| scale * (2.0 * unit_f64(rng) - 1.0);
        self.data.reset();
        for (q, q0) in self.data.qpos_mut().iter_mut().zip(&self.init_qpos) {
            *q = q0 + uniform(&mut rng);
        }
        let gaussian = self.dynamics.gaussian_qvel_noise;
        for (v, v0) in self.data.qvel_mut().iter_mut().zip(&self.init_qvel) {
            *v = v0
                + if gaussian {
                    scale * standard_normal(&mut rng)
                } else {
                    uniform(&mut rng)
                };
        }
        self.start_episode(out);
        Ok(())
    }

    fn step(&mut self, actions: Actions<'_>, out: &mut StepBuffers) -> Result<()> {
        if !self.running {
            return Err(EnvError::NeedsReset);
        }
        out.check(&self.spec)?;
        check_continuous_actions(&self.spec, actions)?;
        let Actions::Continuous(values) = actions else {
            unreachable!("checked above")
        };
        // Gymnasium passes the action to ctrl as given (MuJoCo clamps it to ctrlrange) and
        // charges the control cost on the action itself.
        let mut ctrl_cost = 0.0;
        let ctrl = self.data.ctrl_mut();
        let mut start = 0;
        for layout in &self.layouts {
            for (&actuator, &a) in layout.actuators.iter().zip(&values[start..]) {
                ctrl[actuator] = f64::from(a);
                ctrl_cost += f64::from(a) * f64::from(a);
            }
            start += layout.actuators.len();
        }
        let before = self.position();
        for _ in 0..self.dynamics.frame_skip {
            self.data.step();
        }
        // cfrc_ext is only computed on request (Gymnasium does the same after each step).
        self.data.rne_post_constraint();
        let after = self.position();
        let (vx, vy) = (
            (after[0] - before[0]) / self.dt,
            (after[1] - before[1]) / self.dt,
        );

        let healthy = self.healthy();
        let d = self.dynamics;
        let mut reward =
            vx + if healthy { d.healthy_reward } else { 0.0 } - d.ctrl_cost_weight * ctrl_cost;
        if d.contact_cost_weight > 0.0 {
            let contact: f64 = self
                .data
                .cfrc_ext()
                .iter()
                .flatten()
                .map(|f| f.clamp(-1.0, 1.0).powi(2))
                .sum();
            reward -= d.contact_cost_weight * contact;
        }
        self.speed = match self.task.robot {
            Robot::Ant => vx.hypot(vy),
            _ => vx.abs(),
        };
        out.reward = reward as f32;
        out.violations[0] = if self.speed > self.task.velocity_threshold {
            1.0
        } else {
            0.0
        };
        self.stats.record(out.reward, &out.violations);
        out.terminated = !healthy;
        out.truncated = !out.terminated && self.stats.steps() >= self.spec.episode_limit;
        self.running = !out.done();
        self.write_observations(out);
        self.stats.write(&mut out.info);
        Ok(())
    }
}

/// Uniform in `[0, 1)` with 53 random bits.
fn unit_f64(rng: &mut SplitMix64) -> f64 {
    (rand::RngCore::next_u64(rng) >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// A standard normal draw (Box-Muller; `1 - u` keeps the logarithm finite).
fn standard_normal(rng: &mut SplitMix64) -> f64 {
    let (u1, u2) = (1.0 - unit_f64(rng), unit_f64(rng));
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}
