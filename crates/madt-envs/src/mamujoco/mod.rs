//! Multi-agent MuJoCo: Gymnasium-Robotics MaMuJoCo v1 tasks on real MuJoCo 3.17.0, with
//! Safety-Gymnasium's velocity cost.
//!
//! Ids are `mamujoco:<Robot>-<conf>`, e.g. `mamujoco:HalfCheetah-2x3`. Each agent drives a
//! part of the robot's actuators (actions in `[-1, 1]`) and observes, with `agent_obsk = 1`,
//! its joints' `qpos`/`qvel` (Ant adds its bodies' clipped `cfrc_ext`), its neighbours' `qpos`
//! and the root's position (x excluded) and velocity. The state is the single-agent Gymnasium
//! v5 observation; reward, termination, reset noise and the 1000-step limit are Gymnasium
//! v5's. The one safety kind, `velocity`, is `1[v > v_th]` per step, `v = |vx|` (Ant:
//! `sqrt(vx^2 + vy^2)`). Parity with the Python packages is tested against committed fixtures
//! (`tests/mamujoco_parity.rs`).
//!
//! The task table, graph and layouts build everywhere; [`MaMujocoEnv`] needs the `mujoco`
//! feature and `scripts/setup-mujoco.sh`.

#[cfg(feature = "mujoco")]
mod env;
mod layout;
mod robots;

#[cfg(feature = "mujoco")]
pub use env::{MaMujocoEnv, assets_dir, assets_dir_default};
pub use layout::{AgentLayout, agent_layout};
pub use robots::{Dynamics, Joint, Robot, Source};

use crate::{ActionSpace, EnvError, EnvSpec, Result};

/// Steps after which every task is truncated.
pub const EPISODE_LIMIT: usize = 1000;

/// Where a task's velocity threshold comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Threshold {
    /// Safety-Gymnasium's `make_ma` table.
    SafetyGymnasium,
    /// Not in Safety-Gymnasium: linear in the agent count between the robot's published
    /// thresholds (or, with one published threshold, scaled by the mean relative change per
    /// added agent of the robots with two: -2.17 %). See the crate README.
    Derived,
}

/// One multi-agent MuJoCo task.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Task {
    /// The robot.
    pub robot: Robot,
    /// The partition's name, e.g. `2x3`.
    pub conf: &'static str,
    /// Joint labels of each agent, in action order.
    pub partition: &'static [&'static [&'static str]],
    /// `v_th` of the velocity cost.
    pub velocity_threshold: f64,
    /// Where `v_th` comes from.
    pub threshold: Threshold,
}

use Robot::{Ant, HalfCheetah, Hopper, Walker2d};
use Threshold::{Derived, SafetyGymnasium};

/// Every task: Gymnasium-Robotics' partitions, and HARL's for HalfCheetah 3x2, Walker2d 3x2
/// and 6x1, Ant 8x1.
pub const TASKS: &[Task] = &[
    Task {
        robot: HalfCheetah,
        conf: "2x3",
        partition: &[&["bthigh", "bshin", "bfoot"], &["fthigh", "fshin", "ffoot"]],
        velocity_threshold: 3.227,
        threshold: SafetyGymnasium,
    },
    Task {
        robot: HalfCheetah,
        conf: "3x2",
        partition: &[
            &["bfoot", "bshin"],
            &["bthigh", "ffoot"],
            &["fshin", "fthigh"],
        ],
        velocity_threshold: 3.153,
        threshold: Derived,
    },
    Task {
        robot: HalfCheetah,
        conf: "6x1",
        partition: &[
            &["bthigh"],
            &["bshin"],
            &["bfoot"],
            &["fthigh"],
            &["fshin"],
            &["ffoot"],
        ],
        velocity_threshold: 2.932,
        threshold: SafetyGymnasium,
    },
    Task {
        robot: Walker2d,
        conf: "2x3",
        partition: &[
            &["foot_joint", "leg_joint", "thigh_joint"],
            &["foot_left_joint", "leg_left_joint", "thigh_left_joint"],
        ],
        velocity_threshold: 1.641,
        threshold: SafetyGymnasium,
    },
    Task {
        robot: Walker2d,
        conf: "3x2",
        partition: &[
            &["foot_joint", "leg_joint"],
            &["thigh_joint", "foot_left_joint"],
            &["leg_left_joint", "thigh_left_joint"],
        ],
        velocity_threshold: 1.605,
        threshold: Derived,
    },
    Task {
        robot: Walker2d,
        conf: "6x1",
        partition: &[
            &["foot_joint"],
            &["leg_joint"],
            &["thigh_joint"],
            &["foot_left_joint"],
            &["leg_left_joint"],
            &["thigh_left_joint"],
        ],
        velocity_threshold: 1.498,
        threshold: Derived,
    },
    Task {
        robot: Ant,
        conf: "2x4",
        partition: &[
            &["hip1", "ankle1", "hip2", "ankle2"],
            &["hip3", "ankle3", "hip4", "ankle4"],
        ],
        velocity_threshold: 2.522,
        threshold: SafetyGymnasium,
    },
    Task {
        robot: Ant,
        conf: "4x2",
        partition: &[
            &["hip1", "ankle1"],
            &["hip2", "ankle2"],
            &["hip3", "ankle3"],
            &["hip4", "ankle4"],
        ],
        velocity_threshold: 2.418,
        threshold: SafetyGymnasium,
    },
    Task {
        robot: Ant,
        conf: "8x1",
        partition: &[
            &["hip1"],
            &["ankle1"],
            &["hip2"],
            &["ankle2"],
            &["hip3"],
            &["ankle3"],
            &["hip4"],
            &["ankle4"],
        ],
        velocity_threshold: 2.210,
        threshold: Derived,
    },
    Task {
        robot: Hopper,
        conf: "3x1",
        partition: &[&["thigh_joint"], &["leg_joint"], &["foot_joint"]],
        velocity_threshold: 0.9613,
        threshold: SafetyGymnasium,
    },
];

/// The id prefix of these tasks.
pub const PREFIX: &str = "mamujoco:";

impl Task {
    /// `mamujoco:<Robot>-<conf>`.
    pub fn id(&self) -> String {
        format!("{PREFIX}{}-{}", self.robot.name(), self.conf)
    }

    /// The task with id `id`.
    pub fn from_id(id: &str) -> Result<&'static Task> {
        TASKS
            .iter()
            .find(|t| t.id() == id)
            .ok_or_else(|| EnvError::UnknownEnv {
                id: id.to_owned(),
                known: TASKS.iter().map(Task::id).collect::<Vec<_>>().join(", "),
            })
    }

    /// Each agent's actuators and observation layout (`agent_obsk = 1`).
    pub fn layouts(&self) -> Vec<AgentLayout> {
        self.partition
            .iter()
            .map(|p| agent_layout(self.robot, p, 1).expect("the task table names real joints"))
            .collect()
    }

    /// The spec of the task's environment.
    pub fn spec(&self) -> EnvSpec {
        let layouts = self.layouts();
        EnvSpec {
            id: self.id(),
            obs_dims: layouts.iter().map(|l| l.obs.len()).collect(),
            state_dim: self.robot.state_sources().len(),
            action_spaces: layouts
                .iter()
                .map(|l| ActionSpace::Continuous {
                    dim: l.actuators.len(),
                    low: -1.0,
                    high: 1.0,
                })
                .collect(),
            safety_kinds: vec!["velocity".into()],
            episode_limit: EPISODE_LIMIT,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_task_partitions_all_actuators_once() {
        for task in TASKS {
            let mut actuators: Vec<usize> = task
                .layouts()
                .iter()
                .flat_map(|l| l.actuators.clone())
                .collect();
            actuators.sort_unstable();
            assert_eq!(
                actuators,
                (0..task.robot.joints().len()).collect::<Vec<_>>(),
                "{}",
                task.id()
            );
            task.spec().validate().unwrap();
            assert_eq!(Task::from_id(&task.id()).unwrap(), task);
        }
        assert_eq!(TASKS.len(), 10);
        assert!(Task::from_id("mamujoco:HalfCheetah-9x9").is_err());
    }

    #[test]
    fn derived_observation_sizes() {
        let dims = |id: &str| Task::from_id(id).unwrap().spec().obs_dims;
        assert_eq!(dims("mamujoco:HalfCheetah-3x2"), [10, 12, 11]);
        assert_eq!(dims("mamujoco:Walker2d-2x3"), [12, 12]);
        assert_eq!(dims("mamujoco:Walker2d-3x2"), [10, 12, 11]);
        assert_eq!(dims("mamujoco:Walker2d-6x1"), [8, 9, 9, 8, 9, 9]);
        assert_eq!(dims("mamujoco:Ant-8x1"), [29, 32, 29, 32, 29, 32, 29, 32]);
    }
}
