//! The four robots: their MJCF file, Gymnasium v5 dynamics constants, and the joint graph that
//! Gymnasium-Robotics' `obsk.get_parts_and_edges` defines for them.

use crate::{EnvError, Result};

/// A MuJoCo robot of Gymnasium's v5 locomotion tasks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Robot {
    /// `half_cheetah.xml`: planar, never terminates.
    HalfCheetah,
    /// `walker2d_v5.xml`: planar biped, terminates when it falls.
    Walker2d,
    /// `ant.xml`: quadruped, terminates when the torso leaves `[0.2, 1.0]`.
    Ant,
    /// `hopper.xml`: planar one-legged, terminates when unhealthy.
    Hopper,
}

/// A hinge joint driven by one actuator: one node of the MaMuJoCo graph.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Joint {
    /// Gymnasium-Robotics' node label (observations at one graph distance are sorted by it).
    pub label: &'static str,
    /// Index into `qpos`.
    pub qpos: usize,
    /// Index into `qvel`.
    pub qvel: usize,
    /// Index into `ctrl`.
    pub actuator: usize,
    /// Bodies whose `cfrc_ext` the joint observes (Ant only).
    pub bodies: &'static [usize],
}

/// One scalar of an observation: where in MuJoCo's data it comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// `qpos[i]`.
    Qpos(usize),
    /// `qvel[i]`.
    Qvel(usize),
    /// `clip(qvel[i], -10, 10)`, as Walker2d's and Hopper's observations clip velocities.
    QvelClipped(usize),
    /// `clip(cfrc_ext[body][component], -1, 1)`, Ant's contact forces.
    ContactForce {
        /// Body index.
        body: usize,
        /// Component `0..6`.
        component: usize,
    },
}

/// Gymnasium v5 constants of one robot's task.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dynamics {
    /// Physics steps per environment step.
    pub frame_skip: usize,
    /// Weight of `sum(a^2)` subtracted from the reward.
    pub ctrl_cost_weight: f64,
    /// Weight of `sum(clip(cfrc_ext, -1, 1)^2)` subtracted from the reward (Ant).
    pub contact_cost_weight: f64,
    /// Reward for each step the robot is healthy (0 for HalfCheetah).
    pub healthy_reward: f64,
    /// Scale of the reset noise.
    pub reset_noise_scale: f64,
    /// Whether the velocity reset noise is `scale * N(0, 1)` (else `U(-scale, scale)`).
    pub gaussian_qvel_noise: bool,
}

impl Robot {
    /// The robot named `name` (`HalfCheetah`, `Walker2d`, `Ant`, `Hopper`).
    pub fn from_name(name: &str) -> Result<Self> {
        Ok(match name {
            "HalfCheetah" => Robot::HalfCheetah,
            "Walker2d" => Robot::Walker2d,
            "Ant" => Robot::Ant,
            "Hopper" => Robot::Hopper,
            _ => {
                return Err(EnvError::UnknownEnv {
                    id: format!("mamujoco:{name}"),
                    known: "HalfCheetah, Walker2d, Ant, Hopper".into(),
                });
            }
        })
    }

    /// The name used in env ids.
    pub fn name(self) -> &'static str {
        match self {
            Robot::HalfCheetah => "HalfCheetah",
            Robot::Walker2d => "Walker2d",
            Robot::Ant => "Ant",
            Robot::Hopper => "Hopper",
        }
    }

    /// Gymnasium's MJCF file name.
    pub fn xml_file(self) -> &'static str {
        match self {
            Robot::HalfCheetah => "half_cheetah.xml",
            Robot::Walker2d => "walker2d_v5.xml",
            Robot::Ant => "ant.xml",
            Robot::Hopper => "hopper.xml",
        }
    }

    /// Gymnasium v5 defaults.
    pub fn dynamics(self) -> Dynamics {
        match self {
            Robot::HalfCheetah => Dynamics {
                frame_skip: 5,
                ctrl_cost_weight: 0.1,
                contact_cost_weight: 0.0,
                healthy_reward: 0.0,
                reset_noise_scale: 0.1,
                gaussian_qvel_noise: true,
            },
            Robot::Walker2d | Robot::Hopper => Dynamics {
                frame_skip: 4,
                ctrl_cost_weight: 1e-3,
                contact_cost_weight: 0.0,
                healthy_reward: 1.0,
                reset_noise_scale: 5e-3,
                gaussian_qvel_noise: false,
            },
            Robot::Ant => Dynamics {
                frame_skip: 5,
                ctrl_cost_weight: 0.5,
                contact_cost_weight: 5e-4,
                healthy_reward: 1.0,
                reset_noise_scale: 0.1,
                gaussian_qvel_noise: true,
            },
        }
    }

    /// `(nq, nv)` of the robot's model.
    pub fn dofs(self) -> (usize, usize) {
        match self {
            Robot::HalfCheetah | Robot::Walker2d => (9, 9),
            Robot::Ant => (15, 14),
            Robot::Hopper => (6, 6),
        }
    }

    /// Bodies of the model (world body included), for the contact-force observations.
    pub fn n_bodies(self) -> usize {
        match self {
            Robot::HalfCheetah | Robot::Walker2d => 8,
            Robot::Ant => 14,
            Robot::Hopper => 5,
        }
    }

    /// The actuated joints.
    pub fn joints(self) -> &'static [Joint] {
        match self {
            Robot::HalfCheetah => &HALF_CHEETAH,
            Robot::Walker2d => &WALKER2D,
            Robot::Ant => &ANT,
            Robot::Hopper => &HOPPER,
        }
    }

    /// Pairs (or, for Ant's hips, groups) of joints that are neighbours in the graph.
    pub fn hyperedges(self) -> &'static [&'static [&'static str]] {
        match self {
            Robot::HalfCheetah => &[
                &["bfoot", "bshin"],
                &["bshin", "bthigh"],
                &["bthigh", "fthigh"],
                &["fthigh", "fshin"],
                &["fshin", "ffoot"],
            ],
            Robot::Walker2d => &[
                &["foot_joint", "leg_joint"],
                &["leg_joint", "thigh_joint"],
                &["foot_left_joint", "leg_left_joint"],
                &["leg_left_joint", "thigh_left_joint"],
                &["thigh_joint", "thigh_left_joint"],
            ],
            Robot::Ant => &[
                &["ankle4", "hip4"],
                &["ankle1", "hip1"],
                &["ankle2", "hip2"],
                &["ankle3", "hip3"],
                &["hip4", "hip1", "hip2", "hip3"],
            ],
            Robot::Hopper => &[&["foot_joint", "leg_joint"], &["leg_joint", "thigh_joint"]],
        }
    }

    /// What every agent observes of the root, in Gymnasium-Robotics' order (category-major:
    /// the root's positions, x excluded, then its velocities).
    pub fn global_sources(self) -> Vec<Source> {
        match self {
            Robot::HalfCheetah | Robot::Walker2d => {
                vec![
                    Source::Qpos(1),
                    Source::Qpos(2),
                    Source::Qvel(0),
                    Source::Qvel(1),
                    Source::Qvel(2),
                ]
            }
            Robot::Hopper => vec![
                Source::Qpos(1),
                Source::Qpos(2),
                Source::QvelClipped(0),
                Source::QvelClipped(1),
                Source::QvelClipped(2),
            ],
            Robot::Ant => (2..7)
                .map(Source::Qpos)
                .chain((0..6).map(Source::Qvel))
                .collect(),
        }
    }

    /// The single-agent Gymnasium v5 observation, which is the global state.
    pub fn state_sources(self) -> Vec<Source> {
        let (nq, nv) = self.dofs();
        match self {
            Robot::HalfCheetah => (1..nq)
                .map(Source::Qpos)
                .chain((0..nv).map(Source::Qvel))
                .collect(),
            Robot::Walker2d | Robot::Hopper => (1..nq)
                .map(Source::Qpos)
                .chain((0..nv).map(Source::QvelClipped))
                .collect(),
            Robot::Ant => (2..nq)
                .map(Source::Qpos)
                .chain((0..nv).map(Source::Qvel))
                .chain((1..self.n_bodies()).flat_map(|body| {
                    (0..6).map(move |component| Source::ContactForce { body, component })
                }))
                .collect(),
        }
    }

    /// Whether agents observe their joints' velocities clipped to `[-10, 10]` (Hopper).
    pub fn clips_local_qvel(self) -> bool {
        self == Robot::Hopper
    }

    /// Whether agents observe their joints' bodies' contact forces (Ant).
    pub fn observes_contact_forces(self) -> bool {
        self == Robot::Ant
    }

    /// The joint labelled `label`.
    pub fn joint(self, label: &str) -> Option<&'static Joint> {
        self.joints().iter().find(|j| j.label == label)
    }
}

const fn joint(label: &'static str, qpos: usize, qvel: usize, actuator: usize) -> Joint {
    Joint {
        label,
        qpos,
        qvel,
        actuator,
        bodies: &[],
    }
}

const HALF_CHEETAH: [Joint; 6] = [
    joint("bthigh", 3, 3, 0),
    joint("bshin", 4, 4, 1),
    joint("bfoot", 5, 5, 2),
    joint("fthigh", 6, 6, 3),
    joint("fshin", 7, 7, 4),
    joint("ffoot", 8, 8, 5),
];

const WALKER2D: [Joint; 6] = [
    joint("thigh_joint", 3, 3, 0),
    joint("leg_joint", 4, 4, 1),
    joint("foot_joint", 5, 5, 2),
    joint("thigh_left_joint", 6, 6, 3),
    joint("leg_left_joint", 7, 7, 4),
    joint("foot_left_joint", 8, 8, 5),
];

const HOPPER: [Joint; 3] = [
    joint("thigh_joint", 3, 3, 0),
    joint("leg_joint", 4, 4, 1),
    joint("foot_joint", 5, 5, 2),
];

// Ant's bodies: 1 torso; legs 2-4 front left (leg, aux, ankle), 5-7 front right, 8-10 back,
// 11-13 right back. A hip sees the torso and its leg, an ankle its leg's three bodies.
const ANT: [Joint; 8] = [
    Joint {
        bodies: &[1, 2],
        ..joint("hip1", 7, 6, 2)
    },
    Joint {
        bodies: &[2, 3, 4],
        ..joint("ankle1", 8, 7, 3)
    },
    Joint {
        bodies: &[1, 5],
        ..joint("hip2", 9, 8, 4)
    },
    Joint {
        bodies: &[5, 6, 7],
        ..joint("ankle2", 10, 9, 5)
    },
    Joint {
        bodies: &[1, 8],
        ..joint("hip3", 11, 10, 6)
    },
    Joint {
        bodies: &[8, 9, 10],
        ..joint("ankle3", 12, 11, 7)
    },
    Joint {
        bodies: &[1, 11],
        ..joint("hip4", 13, 12, 0)
    },
    Joint {
        bodies: &[11, 12, 13],
        ..joint("ankle4", 14, 13, 1)
    },
];
