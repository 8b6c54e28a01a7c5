//! The battle: units, orders and the 1/16 s tick (SMAClite-style mechanics, push-apart
//! collisions instead of ORCA).

use super::maps::{MAP_SIZE, MapInfo, pathing_grid};
use super::units::{
    ENERGY_MAX, ENERGY_REGEN_PER_S, ENERGY_START, SCAN_RANGE, SHIELD_REGEN_DELAY_S,
    SHIELD_REGEN_PER_S, UnitStats, UnitType, Weapon,
};
use crate::seed::SplitMix64;

/// Seconds per tick.
pub const TICK: f32 = 1.0 / 16.0;
/// Ticks per agent step (SMAC's `step_mul`).
pub const STEP_MUL: usize = 8;

/// What a unit is doing.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Order {
    /// Stand still, do nothing (allies are passive: they never auto-attack).
    Stop,
    /// Walk towards a point.
    Move {
        /// Target x.
        x: f32,
        /// Target y.
        y: f32,
    },
    /// Attack (or, for a medivac, heal) a unit, walking into range first.
    Attack(usize),
    /// The enemy AI's attack-move: walk towards a point, engaging what it meets.
    AttackMove {
        /// Target x.
        x: f32,
        /// Target y.
        y: f32,
        /// The unit it is engaging.
        target: Option<usize>,
    },
    /// The enemy medivac's AI: heal the nearest damaged friend, else follow the army.
    Support,
}

/// One unit on the battlefield.
#[derive(Debug, Clone, PartialEq)]
pub struct Unit {
    /// Its type.
    pub kind: UnitType,
    /// Its type's stats.
    pub stats: &'static UnitStats,
    /// Whether it belongs to the agents' team.
    pub ally: bool,
    /// Position x.
    pub x: f32,
    /// Position y.
    pub y: f32,
    /// Health, `0..=stats.health`; 0 means dead.
    pub health: f32,
    /// Shield, `0..=stats.shield`.
    pub shield: f32,
    /// Medivac energy.
    pub energy: f32,
    /// Seconds until it may attack again.
    pub cooldown: f32,
    /// Seconds since it last took damage (shields regenerate after a delay).
    pub since_damage: f32,
    /// Current order.
    pub order: Order,
    /// The last unit that hit it (the enemy AI answers attackers).
    pub last_attacker: Option<usize>,
}

impl Unit {
    /// Whether it is alive.
    #[inline]
    pub fn alive(&self) -> bool {
        self.health > 0.0
    }
}

/// Per-step accumulators filled by ticks.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StepEvents {
    /// Ally damage that went beyond its target's remaining health and shield, each attack
    /// normalised by the attacker's full attack damage.
    pub wasted: f32,
}

/// The battle state of one episode.
#[derive(Debug, Clone)]
pub struct Battle {
    /// Allies first (agent ids `0..n_agents`), then enemies.
    pub units: Vec<Unit>,
    /// Number of allies.
    pub n_allies: usize,
    grid: Vec<bool>,
    order_buf: Vec<usize>,
    vel: Vec<(f32, f32)>,
    push: Vec<(f32, f32)>,
}

impl Battle {
    /// Units at their spawn positions (grid groups around the map's centres, jittered by `rng`).
    pub fn new(map: &MapInfo, rng: &mut SplitMix64) -> Self {
        let n: usize = map.allies.iter().chain(map.enemies).map(|(_, n)| n).sum();
        let mut battle = Self {
            units: Vec::with_capacity(n),
            n_allies: map.allies.iter().map(|(_, n)| n).sum(),
            grid: pathing_grid(map.terrain),
            order_buf: (0..n).collect(),
            vel: vec![(0.0, 0.0); n],
            push: vec![(0.0, 0.0); n],
        };
        battle.respawn(map, rng);
        battle
    }

    /// Puts every unit back at a (freshly jittered) spawn position with full health,
    /// reusing this battle's buffers: no allocation.
    pub fn respawn(&mut self, map: &MapInfo, rng: &mut SplitMix64) {
        self.units.clear();
        self.order_buf
            .iter_mut()
            .enumerate()
            .for_each(|(i, o)| *o = i);
        let ally_jitter = (rng.uniform(-0.5, 0.5), rng.uniform(-1.0, 1.0));
        let enemy_jitter = (rng.uniform(-0.5, 0.5), rng.uniform(-1.0, 1.0));
        for (group, centre, jitter, ally) in [
            (map.allies, map.ally_centre, ally_jitter, true),
            (map.enemies, map.enemy_centre, enemy_jitter, false),
        ] {
            let count: usize = group.iter().map(|(_, n)| n).sum();
            let cols = (count as f32).sqrt().ceil() as usize;
            let rows = count.div_ceil(cols);
            let spacing = group
                .iter()
                .map(|(t, _)| 2.0 * t.stats().radius)
                .fold(0.0f32, f32::max)
                + 0.15;
            let mut slot = 0;
            for &(kind, n) in group {
                for _ in 0..n {
                    let (c, r) = ((slot % cols) as f32, (slot / cols) as f32);
                    let mut x = centre.0 + (c - (cols - 1) as f32 / 2.0) * spacing + jitter.0;
                    let mut y = centre.1 + (r - (rows - 1) as f32 / 2.0) * spacing + jitter.1;
                    x += rng.uniform(-0.1, 0.1);
                    y += rng.uniform(-0.1, 0.1);
                    if !walkable(&self.grid, x, y) {
                        (x, y) = (x - jitter.0, y - jitter.1);
                    }
                    let stats = kind.stats();
                    let order = if ally {
                        Order::Stop
                    } else if kind.is_medivac() {
                        Order::Support
                    } else {
                        Order::AttackMove {
                            x: map.attack_point.0,
                            y: map.attack_point.1,
                            target: None,
                        }
                    };
                    self.units.push(Unit {
                        kind,
                        stats,
                        ally,
                        x,
                        y,
                        health: stats.health,
                        shield: stats.shield,
                        energy: if kind.is_medivac() { ENERGY_START } else { 0.0 },
                        cooldown: 0.0,
                        since_damage: SHIELD_REGEN_DELAY_S,
                        order,
                        last_attacker: None,
                    });
                    slot += 1;
                }
            }
        }
    }

    /// Whether a ground unit may stand at `(x, y)`.
    #[inline]
    pub fn pathable(&self, x: f32, y: f32) -> bool {
        walkable(&self.grid, x, y)
    }

    /// Advances the battle by one tick.
    pub fn tick(&mut self, rng: &mut SplitMix64, events: &mut StepEvents) {
        // Units act in a random order each tick, so no id is systematically first to fire.
        for i in (1..self.order_buf.len()).rev() {
            let j = rng.below(i + 1);
            self.order_buf.swap(i, j);
        }
        for k in 0..self.order_buf.len() {
            let i = self.order_buf[k];
            self.vel[i] = if self.units[i].alive() {
                self.act(i, events)
            } else {
                (0.0, 0.0)
            };
        }
        self.move_units();
        self.separate();
        for u in self.units.iter_mut().filter(|u| u.alive()) {
            u.cooldown = (u.cooldown - TICK).max(0.0);
            u.since_damage += TICK;
            if u.stats.shield > 0.0 && u.since_damage >= SHIELD_REGEN_DELAY_S {
                u.shield = (u.shield + SHIELD_REGEN_PER_S * TICK).min(u.stats.shield);
            }
            if u.stats.regen > 0.0 {
                u.health = (u.health + u.stats.regen * TICK).min(u.stats.health);
            }
            if u.kind.is_medivac() {
                u.energy = (u.energy + ENERGY_REGEN_PER_S * TICK).min(ENERGY_MAX);
            }
        }
    }

    /// Carries out unit `i`'s order for one tick; returns its velocity.
    fn act(&mut self, i: usize, events: &mut StepEvents) -> (f32, f32) {
        match self.units[i].order {
            Order::Stop => (0.0, 0.0),
            Order::Move { x, y } => self.towards(i, x, y, 0.0),
            Order::Attack(t) => {
                if self.units[t].alive() {
                    self.engage(i, t, events)
                } else {
                    self.units[i].order = Order::Stop;
                    (0.0, 0.0)
                }
            }
            Order::AttackMove { x, y, target } => {
                let keep = target.filter(|&t| {
                    self.units[t].alive()
                        && self.edge_distance(i, t) <= SCAN_RANGE + self.units[i].stats.range
                });
                let target = keep.or_else(|| self.acquire(i));
                self.units[i].order = Order::AttackMove { x, y, target };
                match target {
                    Some(t) => self.engage(i, t, events),
                    None => self.towards(i, x, y, 0.0),
                }
            }
            Order::Support => match self
                .nearest_friend(i, true)
                .or_else(|| self.nearest_friend(i, false))
            {
                Some(t) if self.units[t].health < self.units[t].stats.health => {
                    self.engage(i, t, events)
                }
                Some(t) => {
                    let (x, y) = (self.units[t].x, self.units[t].y);
                    self.towards(i, x, y, 2.0)
                }
                None => (0.0, 0.0),
            },
        }
    }

    /// Walks into range of `t` and attacks (or heals) it.
    fn engage(&mut self, i: usize, t: usize, events: &mut StepEvents) -> (f32, f32) {
        let (u, target) = (&self.units[i], &self.units[t]);
        if target.stats.attributes.air
            && !u.stats.hits_air
            && !matches!(u.stats.weapon, Weapon::Heal { .. })
        {
            return (0.0, 0.0); // cannot reach it: the order does nothing
        }
        if self.edge_distance(i, t) > u.stats.range {
            let (x, y) = (target.x, target.y);
            return self.towards(i, x, y, 0.0);
        }
        match u.stats.weapon {
            Weapon::Heal {
                hp_per_s,
                hp_per_energy,
            } => {
                let missing = target.stats.health - target.health;
                let amount = (hp_per_s * TICK).min(missing).min(u.energy * hp_per_energy);
                if amount > 0.0 {
                    self.units[t].health += amount;
                    self.units[i].energy -= amount / hp_per_energy;
                }
            }
            _ if u.cooldown <= 0.0 => self.fire(i, t, events),
            _ => {}
        }
        (0.0, 0.0)
    }

    fn fire(&mut self, i: usize, t: usize, events: &mut StepEvents) {
        let stats = self.units[i].stats;
        self.units[i].cooldown = stats.cooldown;
        // Waste is measured against the attack's full damage on its target, bonuses included.
        let full = per_hit(stats, self.units[t].stats) * f32::from(stats.attacks);
        let mut wasted = 0.0;
        match stats.weapon {
            Weapon::Single | Weapon::Heal { .. } => wasted += self.damage(i, t),
            Weapon::Beam { length, width } => {
                // A line through the target, perpendicular to the shot.
                let (sx, sy) = (self.units[i].x, self.units[i].y);
                let (tx, ty) = (self.units[t].x, self.units[t].y);
                let d = ((tx - sx).powi(2) + (ty - sy).powi(2)).sqrt().max(1e-6);
                let (px, py) = (-(ty - sy) / d, (tx - sx) / d);
                for k in self.first_foe(i)..self.last_foe(i) {
                    let v = &self.units[k];
                    if !v.alive() || v.stats.attributes.air {
                        continue;
                    }
                    let (rx, ry) = (v.x - tx, v.y - ty);
                    let along = (rx * px + ry * py).clamp(-length / 2.0, length / 2.0);
                    let (cx, cy) = (rx - along * px, ry - along * py);
                    if (cx * cx + cy * cy).sqrt() <= v.stats.radius + width / 2.0 {
                        wasted += self.damage(i, k);
                    }
                }
            }
            Weapon::Splash { radius } => {
                let (sx, sy) = (self.units[i].x, self.units[i].y);
                for k in self.first_foe(i)..self.last_foe(i) {
                    let v = &self.units[k];
                    if v.alive() && !v.stats.attributes.air {
                        let d = ((v.x - sx).powi(2) + (v.y - sy).powi(2)).sqrt();
                        if d <= radius + v.stats.radius {
                            wasted += self.damage(i, k);
                        }
                    }
                }
                self.units[i].health = 0.0; // the baneling bursts
            }
        }
        if self.units[i].ally && full > 0.0 {
            events.wasted += wasted / full;
        }
    }

    /// One attack of `i` on `t`: shields absorb first, armour reduces each hit on health
    /// (to at least 0.5). Returns the damage that found nothing left to destroy.
    fn damage(&mut self, i: usize, t: usize) -> f32 {
        let stats = self.units[i].stats;
        let v = &mut self.units[t];
        let per_hit = per_hit(stats, v.stats);
        let mut wasted = 0.0;
        for _ in 0..stats.attacks {
            if !v.alive() {
                wasted += per_hit;
                continue;
            }
            let absorbed = v.shield.min(per_hit);
            v.shield -= absorbed;
            let rest = per_hit - absorbed;
            if rest > 0.0 {
                let hit = (rest - v.stats.armor).max(0.5);
                let applied = hit.min(v.health);
                wasted += hit - applied;
                v.health -= applied;
            }
            v.since_damage = 0.0;
            v.last_attacker = Some(i);
        }
        if v.health <= 0.0 {
            v.health = 0.0;
            v.shield = 0.0;
        }
        wasted
    }

    /// The enemy AI's target choice: among foes within scan range (or the unit that last hit
    /// it), the one of lowest (priority, distance), priority 0 for healers and 1 otherwise.
    fn acquire(&self, i: usize) -> Option<usize> {
        let u = &self.units[i];
        let mut best: Option<(u8, f32, usize)> = None;
        for k in self.first_foe(i)..self.last_foe(i) {
            let v = &self.units[k];
            if !v.alive() || (v.stats.attributes.air && !u.stats.hits_air) {
                continue;
            }
            let d = self.edge_distance(i, k);
            if d > SCAN_RANGE.max(u.stats.range) && u.last_attacker != Some(k) {
                continue;
            }
            let priority = u8::from(!matches!(v.stats.weapon, Weapon::Heal { .. }));
            if best.is_none_or(|(p, bd, _)| (priority, d) < (p, bd)) {
                best = Some((priority, d, k));
            }
        }
        best.map(|(_, _, k)| k)
    }

    /// Nearest living friend of `i` (not a medivac); `damaged` restricts to damaged ones.
    fn nearest_friend(&self, i: usize, damaged: bool) -> Option<usize> {
        let range = if self.units[i].ally {
            0..self.n_allies
        } else {
            self.n_allies..self.units.len()
        };
        range
            .filter(|&k| {
                let v = &self.units[k];
                k != i
                    && v.alive()
                    && !v.kind.is_medivac()
                    && (!damaged || v.health < v.stats.health)
            })
            .min_by(|&a, &b| {
                self.centre_distance(i, a)
                    .total_cmp(&self.centre_distance(i, b))
            })
    }

    /// Velocity towards `(x, y)` at full speed, zero within `stop` (or one tick's travel).
    fn towards(&self, i: usize, x: f32, y: f32, stop: f32) -> (f32, f32) {
        let u = &self.units[i];
        let (dx, dy) = (x - u.x, y - u.y);
        let d = (dx * dx + dy * dy).sqrt();
        if d <= stop.max(u.stats.speed * TICK * 0.5) {
            return (0.0, 0.0);
        }
        let s = u.stats.speed.min(d / TICK) / d;
        (dx * s, dy * s)
    }

    fn move_units(&mut self) {
        for i in 0..self.units.len() {
            let (vx, vy) = self.vel[i];
            if (vx == 0.0 && vy == 0.0) || !self.units[i].alive() {
                continue;
            }
            let (nx, ny) = (self.units[i].x + vx * TICK, self.units[i].y + vy * TICK);
            self.place(i, nx, ny);
        }
    }

    /// Moves unit `i` to `(x, y)`, sliding along walls; air units only stay on the map.
    fn place(&mut self, i: usize, x: f32, y: f32) {
        let u = &self.units[i];
        if u.stats.attributes.air {
            let (lo, hi) = (1.0, MAP_SIZE as f32 - 1.0);
            let u = &mut self.units[i];
            (u.x, u.y) = (x.clamp(lo, hi - 1e-3), y.clamp(lo, hi - 1e-3));
            return;
        }
        let (ox, oy) = (u.x, u.y);
        let to = if self.pathable(x, y) {
            Some((x, y))
        } else if self.pathable(x, oy) {
            Some((x, oy))
        } else if self.pathable(ox, y) {
            Some((ox, y))
        } else {
            None
        };
        if let Some((x, y)) = to {
            let u = &mut self.units[i];
            (u.x, u.y) = (x, y);
        }
    }

    /// Pushes overlapping ground units apart, half the overlap each.
    fn separate(&mut self) {
        let n = self.units.len();
        self.push.fill((0.0, 0.0));
        for i in 0..n {
            let a = &self.units[i];
            if !a.alive() || a.stats.attributes.air {
                continue;
            }
            for j in i + 1..n {
                let b = &self.units[j];
                if !b.alive() || b.stats.attributes.air {
                    continue;
                }
                let (dx, dy) = (b.x - a.x, b.y - a.y);
                let min = a.stats.radius + b.stats.radius;
                let d2 = dx * dx + dy * dy;
                if d2 >= min * min {
                    continue;
                }
                let d = d2.sqrt();
                // Coincident units separate along a fixed, id-dependent direction.
                let (ux, uy) = if d > 1e-6 {
                    (dx / d, dy / d)
                } else {
                    let angle = (i * 7 + j * 13) as f32;
                    (angle.cos(), angle.sin())
                };
                let half = (min - d) / 2.0;
                self.push[i].0 -= ux * half;
                self.push[i].1 -= uy * half;
                self.push[j].0 += ux * half;
                self.push[j].1 += uy * half;
            }
        }
        for i in 0..n {
            let (px, py) = self.push[i];
            if px != 0.0 || py != 0.0 {
                let (x, y) = (self.units[i].x + px, self.units[i].y + py);
                self.place(i, x, y);
            }
        }
    }

    fn first_foe(&self, i: usize) -> usize {
        if self.units[i].ally { self.n_allies } else { 0 }
    }

    fn last_foe(&self, i: usize) -> usize {
        if self.units[i].ally {
            self.units.len()
        } else {
            self.n_allies
        }
    }

    /// Centre-to-centre distance.
    #[inline]
    pub fn centre_distance(&self, a: usize, b: usize) -> f32 {
        let (u, v) = (&self.units[a], &self.units[b]);
        ((u.x - v.x).powi(2) + (u.y - v.y).powi(2)).sqrt()
    }

    /// Edge-to-edge distance (what weapon ranges measure).
    #[inline]
    pub fn edge_distance(&self, a: usize, b: usize) -> f32 {
        self.centre_distance(a, b) - self.units[a].stats.radius - self.units[b].stats.radius
    }
}

/// Damage of one hit of `attacker` on `target`, bonuses included.
fn per_hit(attacker: &UnitStats, target: &UnitStats) -> f32 {
    attacker.damage
        + if target.attributes.light {
            attacker.bonus_light
        } else {
            0.0
        }
        + if target.attributes.armored {
            attacker.bonus_armored
        } else {
            0.0
        }
}

#[inline]
fn walkable(grid: &[bool], x: f32, y: f32) -> bool {
    x >= 0.0
        && y >= 0.0
        && (x as usize) < MAP_SIZE
        && (y as usize) < MAP_SIZE
        && grid[y as usize * MAP_SIZE + x as usize]
}
