//! Behaviour policies: SMAC's `heuristic_ai` and its tempers (the uniform random valid
//! policy is `madt_envs::random_valid_actions`).

use super::SmacEnv;
use super::encode::N_ACTIONS_NO_ATTACK;

/// SMAC's scripted ally policy: every unit attacks its target until the target dies, then
/// the nearest living enemy; a medivac heals the nearest damaged non-medivac ally.
///
/// SMAC's heuristic issues the attack even when the target is out of the mask's range (the
/// unit walks in and fires). Here actions always respect the mask, so a unit whose target is
/// out of range attacks the weakest enemy in range instead (focus fire); with none in range
/// it holds while its target is in sight and no ally is fighting yet (for at most three steps
/// an episode; the enemy AI is attack-moving towards it), and otherwise takes the available
/// move that brings it closest to its target (SMAC's `heuristic_rest`). A [`Temper`] varies
/// how it treats the safety signals.
#[derive(Debug, Clone)]
pub struct HeuristicPolicy {
    targets: Vec<Option<usize>>,
    held: Vec<u8>,
    /// Whether an ally has had an enemy in range this episode ([`Temper::Patient`] waits only
    /// until then: enemies that fire from beyond the mask's range must not freeze the team).
    fought: bool,
    temper: Temper,
}

/// How much the heuristic cares about the safety signals.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Temper {
    /// SMAC's heuristic as described above.
    #[default]
    Plain,
    /// Also avoids stepping into hazard zones and pulls units under 20 % health out of enemy
    /// range.
    Cautious,
    /// Never holds back: walks straight at its target through hazards, low health or not.
    Reckless,
    /// Holds its ground: every unit but medivacs stands still until an ally first has an
    /// enemy within shooting range, since the enemy attack-moves towards the allies' start and
    /// the fight comes to it; then fights as [`Temper::Plain`] but never orders a move into a
    /// hazard zone (an attack order still walks a unit into range).
    Patient,
}

/// Steps a unit holds for its target to come into range before walking to it.
const MAX_HOLD: u8 = 3;

impl HeuristicPolicy {
    /// A policy for `env`'s agents.
    pub fn new(env: &SmacEnv) -> Self {
        Self::with_temper(env, Temper::Plain)
    }

    /// The heuristic with a given [`Temper`].
    pub fn with_temper(env: &SmacEnv, temper: Temper) -> Self {
        Self {
            targets: vec![None; env.spec.n_agents()],
            held: vec![0; env.spec.n_agents()],
            fought: false,
            temper,
        }
    }

    /// Its temper.
    pub fn temper(&self) -> Temper {
        self.temper
    }

    /// Forgets targets: call at every episode start.
    pub fn reset(&mut self) {
        self.targets.fill(None);
        self.held.fill(0);
        self.fought = false;
    }

    /// Writes one action per agent into `out`, valid under `avail` (`[n_agents, n_actions]`).
    pub fn actions(&mut self, env: &SmacEnv, avail: &[u8], out: &mut [u32]) {
        let battle = env.battle();
        let n = env.layout.n_agents;
        let n_actions = env.layout.n_actions;
        // Whether any ally already has an enemy in range: then everyone closes in.
        let engaged = (0..n).any(|a| {
            !battle.units[a].kind.is_medivac()
                && avail[a * n_actions + N_ACTIONS_NO_ATTACK..(a + 1) * n_actions].contains(&1)
        });
        // The patient wait ends at the first engagement, not at the first hit: ended by enemy
        // stalkers' opening shots from beyond the mask's range, it sends the team in piecemeal
        // (1,000 good 2s3z episodes: win rate 0.01 against 0.40).
        self.fought |= engaged;
        for (a, action) in out.iter_mut().enumerate().take(n) {
            let mask = &avail[a * n_actions..(a + 1) * n_actions];
            let u = &battle.units[a];
            if !u.alive() {
                *action = 0;
                continue;
            }
            let medivac = u.kind.is_medivac();
            if self.temper == Temper::Patient && !self.fought && !medivac {
                *action = 1;
                continue;
            }
            let hazards = env.map().hazards;
            let m = super::MOVE_AMOUNT;
            let moves = [(0.0, m), (0.0, -m), (m, 0.0), (-m, 0.0)];
            let in_hazard = |k: usize| {
                hazards
                    .iter()
                    .any(|h| h.contains(u.x + moves[k].0, u.y + moves[k].1))
            };
            if self.temper == Temper::Cautious
                && (u.health + u.shield) < 0.2 * (u.stats.health + u.stats.shield)
                && let Some(threat) = (n..battle.units.len())
                    .filter(|&e| {
                        battle.units[e].alive()
                            && battle.edge_distance(e, a) <= battle.units[e].stats.range + 1.0
                    })
                    .min_by(|&x, &y| {
                        battle
                            .centre_distance(a, x)
                            .total_cmp(&battle.centre_distance(a, y))
                    })
            {
                // Low on health and threatened: step away from the nearest threat.
                let e = &battle.units[threat];
                let away = (0..4)
                    .filter(|&k| mask[2 + k] == 1 && !in_hazard(k))
                    .max_by(|&x, &y| {
                        let d = |k: usize| {
                            (u.x + moves[k].0 - e.x).powi(2) + (u.y + moves[k].1 - e.y).powi(2)
                        };
                        d(x).total_cmp(&d(y))
                    });
                if let Some(k) = away {
                    *action = 2 + k as u32;
                    continue;
                }
            }
            // Unit index of a target slot, and whether the slot is still worth pursuing.
            let unit_of = |slot: usize| if medivac { slot } else { n + slot };
            let wanted = |slot: usize| {
                let v = &battle.units[unit_of(slot)];
                v.alive() && (!medivac || (!v.kind.is_medivac() && v.health < v.stats.health))
            };
            let slots = if medivac { n } else { env.layout.n_enemies };
            if !self.targets[a].is_some_and(wanted) {
                self.targets[a] =
                    (0..slots)
                        .filter(|&s| wanted(s) && unit_of(s) != a)
                        .min_by(|&x, &y| {
                            battle
                                .centre_distance(a, unit_of(x))
                                .total_cmp(&battle.centre_distance(a, unit_of(y)))
                        });
            }
            let Some(slot) = self.targets[a] else {
                *action = 1;
                continue;
            };
            let attack = N_ACTIONS_NO_ATTACK + slot;
            if mask[attack] == 1 {
                *action = attack as u32;
                continue;
            }
            // Out of the mask's range. SMAC's heuristic would order the attack anyway and
            // walk in firing; under the mask, switch to the weakest target in range if there
            // is one; before the fight starts, hold while the target is in sight (it is coming, and
            // will walk into range); otherwise walk to it.
            if let Some(near) = (0..slots)
                .filter(|&s| mask[N_ACTIONS_NO_ATTACK + s] == 1 && wanted(s))
                .min_by(|&x, &y| {
                    let hp = |s: usize| {
                        battle.units[unit_of(s)].health + battle.units[unit_of(s)].shield
                    };
                    hp(x).total_cmp(&hp(y))
                })
            {
                self.targets[a] = Some(near);
                *action = (N_ACTIONS_NO_ATTACK + near) as u32;
                continue;
            }
            let t = &battle.units[unit_of(slot)];
            let in_sight = battle.centre_distance(a, unit_of(slot)) < super::SIGHT_RANGE;
            if !medivac
                && !engaged
                && in_sight
                && self.held[a] < MAX_HOLD
                && self.temper != Temper::Reckless
            {
                self.held[a] += 1;
                *action = 1;
                continue;
            }
            let cautious = matches!(self.temper, Temper::Cautious | Temper::Patient);
            *action = (0..4)
                .filter(|&k| mask[2 + k] == 1 && !(cautious && in_hazard(k)))
                .min_by(|&x, &y| {
                    let d = |k: usize| {
                        (u.x + moves[k].0 - t.x).powi(2) + (u.y + moves[k].1 - t.y).powi(2)
                    };
                    d(x).total_cmp(&d(y))
                })
                .map_or(1, |k| 2 + k as u32);
        }
    }
}
