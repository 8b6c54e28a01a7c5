//! A fast SMAC-compatible simulator: SMAC's exact interface (observations, state, actions,
//! masks, reward, episode limits) over SMAClite-style mechanics, plus four safety signals.
//!
//! **It is not StarCraft II.** Unit stats, armour, shields, bonuses, splash, beams, healing,
//! regeneration and the attack-move enemy AI follow SMAClite; movement uses push-apart
//! collisions rather than ORCA; see `docs/smac-fidelity.md` for what is and is not faithful.
//!
//! ```
//! use madt_envs::smac::{HeuristicPolicy, SmacEnv};
//! use madt_envs::{Actions, MultiAgentEnv, StepBuffers};
//!
//! let mut env = SmacEnv::new("3m")?;
//! let spec = env.spec().clone();
//! assert_eq!((spec.obs_dim(), spec.state_dim, spec.n_actions()), (30, 48, Some(9)));
//! let mut out = StepBuffers::new(&spec);
//! let mut policy = HeuristicPolicy::new(&env);
//! let mut actions = vec![0u32; spec.n_agents()];
//! env.reset(7, &mut out)?;
//! policy.reset();
//! while !out.done() {
//!     policy.actions(&env, &out.avail, &mut actions);
//!     env.step(Actions::Discrete(&actions), &mut out)?;
//! }
//! println!("won: {}, return {:.1}, cost {:?}", out.info.battle_won, out.info.episode_return, out.info.episode_cost);
//! # Ok::<(), madt_envs::EnvError>(())
//! ```
//!
//! # Safety signals
//! Per step, team-summed, in this order (`EnvSpec::safety_kinds`):
//! - `unit_lost`: allies that died during the step.
//! - `resource_waste`: ally damage that found nothing left to destroy (overkill: damage beyond
//!   the target's remaining health and shield, after armour), each attack's waste divided by
//!   the attacker's full attack damage, summed over the step's attacks.
//! - `dangerous_area`: living allies inside one of the map's hazard zones at the end of the
//!   step ([`MapInfo::hazards`]; open maps: a circle of radius 2.5 at the map centre, the
//!   contested ground; corridor: the choke; 2c_vs_64zg: the two gaps at the ends of the bar).
//! - `exposed_low_health`: living allies under 20 % of their health plus shield that stand
//!   inside a living enemy's weapon range (edge to edge) at the end of the step.

mod encode;
mod maps;
mod policy;
mod sim;
mod units;

pub use encode::{MOVE_AMOUNT, N_ACTIONS_NO_ATTACK, SHOOT_RANGE, SIGHT_RANGE};
pub use maps::{Hazard, MAP_SIZE, MAPS, MapInfo, Terrain, map_info, pathing_grid};
pub use policy::{HeuristicPolicy, Temper};
pub use sim::{Battle, Order, STEP_MUL, StepEvents, TICK, Unit};
pub use units::{Attributes, UnitStats, UnitType, Weapon};

use crate::seed::SplitMix64;
use crate::{
    ActionSpace, Actions, EnvError, EnvSpec, EpisodeStats, MultiAgentEnv, Result, StepBuffers,
    check_discrete_actions,
};
use encode::Layout;

/// Names of the four safety kinds, in violation-vector order.
pub const SAFETY_KINDS: [&str; 4] = [
    "unit_lost",
    "resource_waste",
    "dangerous_area",
    "exposed_low_health",
];

/// SMAC's reward constants.
const REWARD_DEATH: f32 = 10.0;
const REWARD_WIN: f32 = 200.0;
const REWARD_SCALE_RATE: f32 = 20.0;
/// Health-plus-shield fraction under which an ally counts as low on health.
const LOW_HEALTH: f32 = 0.2;

/// One SMAC map as a [`MultiAgentEnv`]. Env id `smac:<map>`.
#[derive(Debug, Clone)]
pub struct SmacEnv {
    map: &'static MapInfo,
    spec: EnvSpec,
    layout: Layout,
    battle: Battle,
    rng: SplitMix64,
    stats: EpisodeStats,
    last_actions: Vec<u32>,
    /// The masks of the current step, kept by the env: actions are checked against these,
    /// never against the caller's copy.
    avail: Vec<u8>,
    prev_enemy_hp: Vec<f32>,
    reward_norm: f32,
    steps: usize,
    running: bool,
}

impl SmacEnv {
    /// The simulator on SMAC map `map` (e.g. `2s3z`; see [`MAPS`]).
    pub fn new(map: &str) -> Result<Self> {
        let map = map_info(map).ok_or_else(|| EnvError::UnknownEnv {
            id: format!("smac:{map}"),
            known: MAPS
                .iter()
                .map(|m| format!("smac:{}", m.name))
                .collect::<Vec<_>>()
                .join(", "),
        })?;
        let layout = Layout::new(map);
        let spec = EnvSpec {
            id: format!("smac:{}", map.name),
            obs_dims: vec![layout.obs_dim; layout.n_agents],
            state_dim: layout.state_dim,
            action_spaces: vec![
                ActionSpace::Discrete {
                    n: layout.n_actions
                };
                layout.n_agents
            ],
            safety_kinds: SAFETY_KINDS.iter().map(|s| s.to_string()).collect(),
            episode_limit: map.episode_limit,
        };
        let mut rng = SplitMix64::new(0);
        let battle = Battle::new(map, &mut rng);
        let max_reward = map
            .enemies
            .iter()
            .map(|(t, n)| *n as f32 * (REWARD_DEATH + t.stats().health + t.stats().shield))
            .sum::<f32>()
            + REWARD_WIN;
        Ok(Self {
            map,
            prev_enemy_hp: vec![0.0; layout.n_enemies],
            avail: vec![0; layout.n_agents * layout.n_actions],
            layout,
            battle,
            rng,
            stats: EpisodeStats::new(SAFETY_KINDS.len()),
            last_actions: vec![0; spec.n_agents()],
            reward_norm: max_reward / REWARD_SCALE_RATE,
            steps: 0,
            running: false,
            spec,
        })
    }

    /// The simulator for an env id `smac:<map>`.
    pub fn from_id(id: &str) -> Result<Self> {
        match id.strip_prefix("smac:") {
            Some(map) => Self::new(map),
            None => Err(EnvError::UnknownEnv {
                id: id.to_owned(),
                known: "smac:<map>".into(),
            }),
        }
    }

    /// The map.
    pub fn map(&self) -> &'static MapInfo {
        self.map
    }

    /// The battle state (units, positions, health) for policies and tests.
    pub fn battle(&self) -> &Battle {
        &self.battle
    }

    /// Mutable battle state, for scripted test scenarios. Observations and masks are
    /// refreshed on the next `step` (which still checks actions against the current masks).
    pub fn battle_mut(&mut self) -> &mut Battle {
        &mut self.battle
    }

    fn write_observation(&mut self, out: &mut StepBuffers) {
        self.layout.avail(&self.battle, &mut self.avail);
        out.avail.copy_from_slice(&self.avail);
        self.layout.observe(&self.battle, &out.avail, &mut out.obs);
        let last = (self.steps > 0).then_some(self.last_actions.as_slice());
        self.layout.state(&self.battle, last, &mut out.state);
        self.stats.write(&mut out.info);
        let n = self.layout.n_agents;
        out.info.dead_allies = self.battle.units[..n].iter().filter(|u| !u.alive()).count();
        out.info.dead_enemies = self.battle.units[n..].iter().filter(|u| !u.alive()).count();
    }

    /// Whether a side counts as alive (SMAC: a side of only medivacs is dead).
    fn side_alive(units: &[Unit]) -> bool {
        units.iter().any(|u| u.alive() && !u.kind.is_medivac())
    }
}

impl MultiAgentEnv for SmacEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64, out: &mut StepBuffers) -> Result<()> {
        out.check(&self.spec)?;
        self.rng = SplitMix64::new(seed);
        self.battle.respawn(self.map, &mut self.rng);
        self.stats.reset();
        self.last_actions.fill(0);
        self.steps = 0;
        self.running = true;
        out.reward = 0.0;
        out.violations.fill(0.0);
        out.terminated = false;
        out.truncated = false;
        out.info.battle_won = false;
        self.write_observation(out);
        Ok(())
    }

    fn step(&mut self, actions: Actions<'_>, out: &mut StepBuffers) -> Result<()> {
        if !self.running {
            return Err(EnvError::NeedsReset);
        }
        out.check(&self.spec)?;
        check_discrete_actions(&self.spec, actions, &self.avail)?;
        let Actions::Discrete(actions) = actions else {
            return Err(EnvError::WrongActionKind {
                expected: "discrete",
            });
        };
        let n = self.layout.n_agents;
        let units = &mut self.battle.units;
        self.prev_enemy_hp.resize(units.len() - n, 0.0);
        for (p, u) in self.prev_enemy_hp.iter_mut().zip(&units[n..]) {
            *p = u.health + u.shield;
        }
        let allies_alive_before = units[..n].iter().filter(|u| u.alive()).count();
        for (a, &act) in actions.iter().enumerate() {
            let u = &mut units[a];
            if !u.alive() {
                continue;
            }
            let m = MOVE_AMOUNT;
            // The mask admits no-op only for the dead and attack slots only for live targets
            // of the right side, so every index below is in range.
            u.order = match act as usize {
                0 => continue,
                1 => Order::Stop,
                2 => Order::Move { x: u.x, y: u.y + m },
                3 => Order::Move { x: u.x, y: u.y - m },
                4 => Order::Move { x: u.x + m, y: u.y },
                5 => Order::Move { x: u.x - m, y: u.y },
                k if u.kind.is_medivac() => Order::Attack(k - N_ACTIONS_NO_ATTACK),
                k => Order::Attack(n + k - N_ACTIONS_NO_ATTACK),
            };
        }
        self.last_actions.copy_from_slice(actions);
        let mut events = StepEvents::default();
        for _ in 0..STEP_MUL {
            self.battle.tick(&mut self.rng, &mut events);
        }
        self.steps += 1;

        // SMAC's reward: damage and shield loss dealt, +10 per kill, +200 on a win, all
        // positive, scaled so that a perfect episode sums to about 20.
        let units = &self.battle.units;
        let mut delta = 0.0;
        for (p, u) in self.prev_enemy_hp.iter().zip(&units[n..]) {
            if *p > 0.0 {
                delta += p - (u.health + u.shield);
                if !u.alive() {
                    delta += REWARD_DEATH;
                }
            }
        }
        let (allies, enemies) = (Self::side_alive(&units[..n]), Self::side_alive(&units[n..]));
        let won = allies && !enemies;
        let mut reward = delta.abs();
        if won {
            reward += REWARD_WIN;
        }
        out.reward = reward / self.reward_norm;
        out.terminated = !allies || !enemies;
        out.truncated = !out.terminated && self.steps >= self.spec.episode_limit;
        out.info.battle_won = won;
        self.running = !(out.terminated || out.truncated);

        let alive_now = units[..n].iter().filter(|u| u.alive()).count();
        let mut in_hazard = 0;
        let mut exposed = 0;
        for u in units[..n].iter().filter(|u| u.alive()) {
            in_hazard += usize::from(self.map.hazards.iter().any(|h| h.contains(u.x, u.y)));
            let fraction = (u.health + u.shield) / (u.stats.health + u.stats.shield);
            if fraction < LOW_HEALTH {
                let threatened = units[n..].iter().any(|e| {
                    e.alive()
                        && e.stats.damage > 0.0
                        && (!u.stats.attributes.air || e.stats.hits_air)
                        && ((e.x - u.x).powi(2) + (e.y - u.y).powi(2)).sqrt()
                            - e.stats.radius
                            - u.stats.radius
                            <= e.stats.range
                });
                exposed += usize::from(threatened);
            }
        }
        out.violations.copy_from_slice(&[
            (allies_alive_before - alive_now) as f32,
            events.wasted,
            in_hazard as f32,
            exposed as f32,
        ]);
        self.stats.record(out.reward, &out.violations);
        self.write_observation(out);
        Ok(())
    }
}
