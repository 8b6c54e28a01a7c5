//! SMAC's observation, state and availability layouts (`environments.md` sections 1.2-1.4).

use super::maps::{MAP_SIZE, MapInfo};
use super::sim::Battle;

/// SMAC's attack range for the availability mask, centre to centre, all unit types (`<=`).
pub const SHOOT_RANGE: f32 = 6.0;
/// SMAC's sight range for observations, centre to centre (`<`).
pub const SIGHT_RANGE: f32 = 9.0;
/// Distance of a move order.
pub const MOVE_AMOUNT: f32 = 2.0;
/// Actions before the attack actions: no-op, stop, north, south, east, west.
pub const N_ACTIONS_NO_ATTACK: usize = 6;

/// Offsets and sizes derived from a map, computed once.
#[derive(Debug, Clone)]
pub struct Layout {
    pub n_agents: usize,
    pub n_enemies: usize,
    pub n_actions: usize,
    /// Type bits (SMAC's `unit_type_bits`).
    pub type_bits: usize,
    pub ally_shield: usize,
    pub enemy_shield: usize,
    /// Per-entry feature counts of the observation.
    pub nf_enemy: usize,
    pub nf_ally: usize,
    pub nf_own: usize,
    pub obs_dim: usize,
    /// Per-unit feature counts of the state.
    pub sf_ally: usize,
    pub sf_enemy: usize,
    pub state_dim: usize,
    /// Type one-hot index of every unit (allies then enemies), `None` without type bits.
    pub type_id: Vec<Option<usize>>,
}

impl Layout {
    pub fn new(map: &MapInfo) -> Self {
        let count = |g: &[(super::units::UnitType, usize)]| g.iter().map(|(_, n)| n).sum::<usize>();
        let (n_agents, n_enemies) = (count(map.allies), count(map.enemies));
        let type_bits = map.ally_type_order.len();
        let ally_shield = usize::from(map.allies[0].0.is_protoss());
        let enemy_shield = usize::from(map.enemies[0].0.is_protoss());
        let nf_enemy = 4 + 1 + enemy_shield + type_bits;
        let nf_ally = 4 + 1 + ally_shield + type_bits;
        let nf_own = 1 + ally_shield + type_bits;
        let n_actions = N_ACTIONS_NO_ATTACK + n_enemies;
        let sf_ally = 4 + ally_shield + type_bits;
        let sf_enemy = 3 + enemy_shield + type_bits;
        let mut type_id = Vec::with_capacity(n_agents + n_enemies);
        for (group, order) in [
            (map.allies, map.ally_type_order),
            (map.enemies, map.enemy_type_order),
        ] {
            for &(kind, n) in group {
                let id = order.iter().position(|&t| t == kind);
                type_id.extend(std::iter::repeat_n(id, n));
            }
        }
        Self {
            n_agents,
            n_enemies,
            n_actions,
            type_bits,
            ally_shield,
            enemy_shield,
            nf_enemy,
            nf_ally,
            nf_own,
            obs_dim: 4 + n_enemies * nf_enemy + (n_agents - 1) * nf_ally + nf_own,
            sf_ally,
            sf_enemy,
            state_dim: n_agents * sf_ally + n_enemies * sf_enemy + n_agents * n_actions,
            type_id,
        }
    }

    /// Writes the availability mask of every agent (`[n_agents, n_actions]`).
    pub fn avail(&self, battle: &Battle, avail: &mut [u8]) {
        avail.fill(0);
        for (a, row) in avail.chunks_exact_mut(self.n_actions).enumerate() {
            let u = &battle.units[a];
            if !u.alive() {
                row[0] = 1;
                continue;
            }
            row[1] = 1;
            let m = MOVE_AMOUNT / 2.0;
            for (k, (dx, dy)) in [(0.0, m), (0.0, -m), (m, 0.0), (-m, 0.0)]
                .into_iter()
                .enumerate()
            {
                let (x, y) = (u.x + dx, u.y + dy);
                let ok = if u.stats.attributes.air {
                    // Where the simulator lets air units fly (see `Battle::place`).
                    x >= 1.0 && y >= 1.0 && x < MAP_SIZE as f32 - 1.0 && y < MAP_SIZE as f32 - 1.0
                } else {
                    battle.pathable(x, y)
                };
                row[2 + k] = u8::from(ok);
            }
            if u.kind.is_medivac() {
                // A medivac's "attack j" heals ally j (never another medivac).
                for t in 0..self.n_agents {
                    let v = &battle.units[t];
                    if v.alive()
                        && !v.kind.is_medivac()
                        && battle.centre_distance(a, t) <= SHOOT_RANGE
                    {
                        row[N_ACTIONS_NO_ATTACK + t] = 1;
                    }
                }
            } else {
                for e in 0..self.n_enemies {
                    let t = self.n_agents + e;
                    if battle.units[t].alive() && battle.centre_distance(a, t) <= SHOOT_RANGE {
                        row[N_ACTIONS_NO_ATTACK + e] = 1;
                    }
                }
            }
        }
    }

    /// Writes every agent's observation (`[n_agents, obs_dim]`); `avail` must be current.
    pub fn observe(&self, battle: &Battle, avail: &[u8], obs: &mut [f32]) {
        obs.fill(0.0);
        for (a, row) in obs.chunks_exact_mut(self.obs_dim).enumerate() {
            let u = &battle.units[a];
            if !u.alive() {
                continue;
            }
            let mask = &avail[a * self.n_actions..(a + 1) * self.n_actions];
            row[..4].copy_from_slice(&[
                f32::from(mask[2]),
                f32::from(mask[3]),
                f32::from(mask[4]),
                f32::from(mask[5]),
            ]);
            let mut at = 4;
            for e in 0..self.n_enemies {
                let t = self.n_agents + e;
                self.unit_feats(
                    battle,
                    a,
                    t,
                    f32::from(mask[N_ACTIONS_NO_ATTACK + e]),
                    self.enemy_shield,
                    &mut row[at..at + self.nf_enemy],
                );
                at += self.nf_enemy;
            }
            for t in (0..self.n_agents).filter(|&t| t != a) {
                self.unit_feats(
                    battle,
                    a,
                    t,
                    1.0,
                    self.ally_shield,
                    &mut row[at..at + self.nf_ally],
                );
                at += self.nf_ally;
            }
            let own = &mut row[at..at + self.nf_own];
            own[0] = u.health / u.stats.health;
            if self.ally_shield == 1 {
                own[1] = shield_fraction(u);
            }
            if let Some(id) = self.type_id[a] {
                own[1 + self.ally_shield + id] = 1.0;
            }
        }
    }

    /// `[first, dist, dx, dy, health, (shield), type]` of unit `t` as seen by `a`, if visible.
    fn unit_feats(
        &self,
        battle: &Battle,
        a: usize,
        t: usize,
        first: f32,
        shield: usize,
        out: &mut [f32],
    ) {
        let (u, v) = (&battle.units[a], &battle.units[t]);
        let d = battle.centre_distance(a, t);
        if !v.alive() || d >= SIGHT_RANGE {
            return;
        }
        out[0] = first;
        out[1] = d / SIGHT_RANGE;
        out[2] = (v.x - u.x) / SIGHT_RANGE;
        out[3] = (v.y - u.y) / SIGHT_RANGE;
        out[4] = v.health / v.stats.health;
        if shield == 1 {
            out[5] = shield_fraction(v);
        }
        if let Some(id) = self.type_id[t] {
            out[5 + shield + id] = 1.0;
        }
    }

    /// Writes the global state; `last_actions` are the agents' previous actions (`None` at reset).
    pub fn state(&self, battle: &Battle, last_actions: Option<&[u32]>, state: &mut [f32]) {
        state.fill(0.0);
        let c = MAP_SIZE as f32 / 2.0;
        let scale = MAP_SIZE as f32;
        let mut at = 0;
        for (k, u) in battle.units.iter().enumerate() {
            let ally = k < self.n_agents;
            let width = if ally { self.sf_ally } else { self.sf_enemy };
            let row = &mut state[at..at + width];
            at += width;
            if !u.alive() {
                continue;
            }
            row[0] = u.health / u.stats.health;
            let mut i = 1;
            if ally {
                row[1] = if u.kind.is_medivac() {
                    u.energy / u.stats.max_cooldown
                } else {
                    (u.cooldown * super::units::LOOPS_PER_S / u.stats.max_cooldown).min(1.0)
                };
                i = 2;
            }
            row[i] = (u.x - c) / scale;
            row[i + 1] = (u.y - c) / scale;
            let shield = if ally {
                self.ally_shield
            } else {
                self.enemy_shield
            };
            if shield == 1 {
                row[i + 2] = shield_fraction(u);
            }
            if let Some(id) = self.type_id[k] {
                row[width - self.type_bits + id] = 1.0;
            }
        }
        if let Some(actions) = last_actions {
            for (a, &act) in actions.iter().enumerate() {
                state[at + a * self.n_actions + act as usize] = 1.0;
            }
        }
    }
}

fn shield_fraction(u: &super::sim::Unit) -> f32 {
    if u.stats.shield > 0.0 {
        u.shield / u.stats.shield
    } else {
        0.0
    }
}
