//! Per-agent observation layouts: Gymnasium-Robotics MaMuJoCo v1's `build_obs`, resolved once
//! into a list of [`Source`]s per agent so that each step is a plain gather.

use std::collections::BTreeSet;

use super::robots::{Joint, Robot, Source};
use crate::{EnvError, Result};

/// What one agent controls and observes.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentLayout {
    /// Actuator index of each of the agent's action dimensions, in action order.
    pub actuators: Vec<usize>,
    /// Where each observation value comes from.
    pub obs: Vec<Source>,
}

/// Joints at graph distance exactly `0..=k` from `partition`, each distance sorted by label
/// (`obsk.get_joints_at_kdist`).
fn joints_by_distance(
    robot: Robot,
    partition: &[&'static Joint],
    k: usize,
) -> Vec<Vec<&'static Joint>> {
    let mut explored: BTreeSet<&str> = partition.iter().map(|j| j.label).collect();
    let mut frontier = explored.clone();
    let mut levels = vec![frontier.clone()];
    for _ in 0..k {
        let mut next = BTreeSet::new();
        for edge in robot.hyperedges() {
            if edge.iter().any(|l| frontier.contains(l)) {
                next.extend(edge.iter().filter(|l| !explored.contains(*l)));
            }
        }
        explored.extend(next.iter().copied());
        levels.push(next.clone());
        frontier = next;
    }
    levels
        .into_iter()
        .map(|labels| {
            labels
                .into_iter()
                .map(|l| {
                    robot
                        .joint(l)
                        .expect("hyperedges name only the robot's joints")
                })
                .collect()
        })
        .collect()
}

/// The layout of an agent controlling `partition` (joint labels, in action order) with
/// `agent_obsk = k`: its joints' positions and velocities (and, for Ant, their bodies'
/// clipped contact forces, each body once), then the positions of the joints at distance
/// `1..=k`, then the root's global observations.
pub fn agent_layout(robot: Robot, partition: &[&str], k: usize) -> Result<AgentLayout> {
    let joints = partition
        .iter()
        .map(|label| {
            robot.joint(label).ok_or_else(|| {
                EnvError::InvalidSpec(format!("{} has no joint `{label}`", robot.name()))
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let mut obs = Vec::new();
    let mut bodies_seen = BTreeSet::new();
    for (distance, level) in joints_by_distance(robot, &joints, k).iter().enumerate() {
        for joint in level {
            obs.push(Source::Qpos(joint.qpos));
            if distance > 0 {
                continue;
            }
            obs.push(if robot.clips_local_qvel() {
                Source::QvelClipped(joint.qvel)
            } else {
                Source::Qvel(joint.qvel)
            });
            if robot.observes_contact_forces() {
                for &body in joint.bodies {
                    if bodies_seen.insert(body) {
                        obs.extend(
                            (0..6).map(|component| Source::ContactForce { body, component }),
                        );
                    }
                }
            }
        }
    }
    obs.extend(robot.global_sources());
    Ok(AgentLayout {
        actuators: joints.iter().map(|j| j.actuator).collect(),
        obs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dims(robot: Robot, parts: &[&[&str]]) -> Vec<usize> {
        parts
            .iter()
            .map(|p| agent_layout(robot, p, 1).unwrap().obs.len())
            .collect()
    }

    #[test]
    fn observation_sizes_match_gymnasium_robotics() {
        let hc = Robot::HalfCheetah;
        assert_eq!(
            dims(
                hc,
                &[&["bthigh", "bshin", "bfoot"], &["fthigh", "fshin", "ffoot"]]
            ),
            [12, 12]
        );
        assert_eq!(
            dims(
                hc,
                &[
                    &["bthigh"],
                    &["bshin"],
                    &["bfoot"],
                    &["fthigh"],
                    &["fshin"],
                    &["ffoot"]
                ]
            ),
            [9, 9, 8, 9, 9, 8]
        );
        let ant = Robot::Ant;
        assert_eq!(
            dims(
                ant,
                &[
                    &["hip1", "ankle1", "hip2", "ankle2"],
                    &["hip3", "ankle3", "hip4", "ankle4"]
                ]
            ),
            [63, 63]
        );
        assert_eq!(
            dims(
                ant,
                &[
                    &["hip1", "ankle1"],
                    &["hip2", "ankle2"],
                    &["hip3", "ankle3"],
                    &["hip4", "ankle4"]
                ]
            ),
            [42; 4]
        );
        assert_eq!(dims(ant, &[&["hip1"], &["ankle1"]]), [29, 32]);
        assert_eq!(
            dims(
                Robot::Hopper,
                &[&["thigh_joint"], &["leg_joint"], &["foot_joint"]]
            ),
            [8, 9, 8]
        );
        assert_eq!(Robot::Ant.state_sources().len(), 105);
        assert_eq!(Robot::Walker2d.state_sources().len(), 17);
    }

    #[test]
    fn local_joints_come_sorted_by_label_then_neighbours_then_root() {
        let l = agent_layout(Robot::HalfCheetah, &["bthigh", "bshin", "bfoot"], 1).unwrap();
        assert_eq!(l.actuators, [0, 1, 2]);
        // bfoot (q5), bshin (q4), bthigh (q3), then the neighbour fthigh (q6), then the root.
        assert_eq!(
            l.obs[..7],
            [
                Source::Qpos(5),
                Source::Qvel(5),
                Source::Qpos(4),
                Source::Qvel(4),
                Source::Qpos(3),
                Source::Qvel(3),
                Source::Qpos(6),
            ]
        );
        assert!(agent_layout(Robot::HalfCheetah, &["knee"], 1).is_err());
    }

    #[test]
    fn ant_bodies_are_observed_once() {
        let l = agent_layout(Robot::Ant, &["hip1", "ankle1"], 1).unwrap();
        let forces: Vec<_> = l
            .obs
            .iter()
            .filter_map(|s| match s {
                Source::ContactForce { body, component: 0 } => Some(*body),
                _ => None,
            })
            .collect();
        // ankle1 sorts first: its leg's three bodies, then hip1 adds only the torso.
        assert_eq!(forces, [2, 3, 4, 1]);
    }
}
