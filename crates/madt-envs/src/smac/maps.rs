//! The map registry: units, episode limits, spawn groups, terrain and hazard zones.
//!
//! Every map is 32 x 32 with its border ring unpathable. Spawn groups follow SMAClite
//! (allies around (9, 16), enemies around (23, 16) on open maps). Corridor and 2c_vs_64zg
//! have terrain re-drawn from their descriptions (a diagonal choke; a ravine band with a bar),
//! not copied from the SC2 maps.

use super::units::UnitType;
use UnitType::*;

/// Side length of every map.
pub const MAP_SIZE: usize = 32;

/// A circular hazard zone: allies inside it at the end of a step count as `dangerous_area`
/// violations.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hazard {
    /// Centre x.
    pub x: f32,
    /// Centre y.
    pub y: f32,
    /// Radius.
    pub r: f32,
}

impl Hazard {
    /// Whether the point lies inside the zone.
    pub fn contains(&self, x: f32, y: f32) -> bool {
        let (dx, dy) = (x - self.x, y - self.y);
        dx * dx + dy * dy <= self.r * self.r
    }
}

/// Terrain families.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Terrain {
    /// Flat and open.
    Open,
    /// Two regions joined by a diagonal choke (corridor).
    Corridor,
    /// A horizontal band between cliffs, split by a bar (2c_vs_64zg).
    Ravine,
}

/// Everything that defines a map.
#[derive(Debug, Clone, PartialEq)]
pub struct MapInfo {
    /// SMAC's map name.
    pub name: &'static str,
    /// Ally units, in agent-id order (SMAC sorts agents by unit type).
    pub allies: &'static [(UnitType, usize)],
    /// Enemy units, in enemy-id order.
    pub enemies: &'static [(UnitType, usize)],
    /// SMAC's episode limit.
    pub episode_limit: usize,
    /// Type one-hot order of allies (length = SMAC's `unit_type_bits`; empty = no type bits).
    pub ally_type_order: &'static [UnitType],
    /// Type one-hot order of enemies: SMAC indexes these by SC2 unit id, which for
    /// stalkers-and-zealots is the reverse of the ally order (kept for fidelity).
    pub enemy_type_order: &'static [UnitType],
    /// Centre of the ally spawn group.
    pub ally_centre: (f32, f32),
    /// Centre of the enemy spawn group.
    pub enemy_centre: (f32, f32),
    /// Where the enemy AI attack-moves to.
    pub attack_point: (f32, f32),
    /// Terrain family.
    pub terrain: Terrain,
    /// Hazard zones of the `dangerous_area` safety signal.
    pub hazards: &'static [Hazard],
}

const CENTRE_ZONE: &[Hazard] = &[Hazard {
    x: 16.0,
    y: 16.0,
    r: 2.5,
}];
const MMM_ORDER: &[UnitType] = &[Marauder, Marine, Medivac];
const SZ_ALLY: &[UnitType] = &[Stalker, Zealot];
const SZ_ENEMY: &[UnitType] = &[Zealot, Stalker];

const fn open(
    name: &'static str,
    allies: &'static [(UnitType, usize)],
    enemies: &'static [(UnitType, usize)],
    episode_limit: usize,
    ally_type_order: &'static [UnitType],
    enemy_type_order: &'static [UnitType],
) -> MapInfo {
    MapInfo {
        name,
        allies,
        enemies,
        episode_limit,
        ally_type_order,
        enemy_type_order,
        ally_centre: (9.0, 16.0),
        enemy_centre: (23.0, 16.0),
        attack_point: (9.0, 16.0),
        terrain: Terrain::Open,
        hazards: CENTRE_ZONE,
    }
}

/// All supported maps.
pub const MAPS: &[MapInfo] = &[
    open("3m", &[(Marine, 3)], &[(Marine, 3)], 60, &[], &[]),
    open("8m", &[(Marine, 8)], &[(Marine, 8)], 120, &[], &[]),
    open(
        "2s3z",
        &[(Stalker, 2), (Zealot, 3)],
        &[(Stalker, 2), (Zealot, 3)],
        120,
        SZ_ALLY,
        SZ_ENEMY,
    ),
    open(
        "3s5z",
        &[(Stalker, 3), (Zealot, 5)],
        &[(Stalker, 3), (Zealot, 5)],
        150,
        SZ_ALLY,
        SZ_ENEMY,
    ),
    open(
        "MMM2",
        &[(Marauder, 2), (Marine, 7), (Medivac, 1)],
        &[(Marauder, 3), (Marine, 8), (Medivac, 1)],
        180,
        MMM_ORDER,
        MMM_ORDER,
    ),
    open("5m_vs_6m", &[(Marine, 5)], &[(Marine, 6)], 70, &[], &[]),
    open("3s_vs_5z", &[(Stalker, 3)], &[(Zealot, 5)], 250, &[], &[]),
    MapInfo {
        name: "2c_vs_64zg",
        allies: &[(Colossus, 2)],
        enemies: &[(Zergling, 64)],
        episode_limit: 400,
        ally_type_order: &[],
        enemy_type_order: &[],
        ally_centre: (16.0, 16.0),
        enemy_centre: (16.0, 9.0),
        attack_point: (16.0, 16.0),
        terrain: Terrain::Ravine,
        hazards: &[
            Hazard {
                x: 11.0,
                y: 13.5,
                r: 1.5,
            },
            Hazard {
                x: 21.0,
                y: 13.5,
                r: 1.5,
            },
        ],
    },
    MapInfo {
        name: "corridor",
        allies: &[(Zealot, 6)],
        enemies: &[(Zergling, 24)],
        episode_limit: 400,
        ally_type_order: &[],
        enemy_type_order: &[],
        ally_centre: (19.04, 19.12),
        enemy_centre: (27.91, 28.24),
        attack_point: (4.47, 4.33),
        terrain: Terrain::Corridor,
        hazards: &[Hazard {
            x: 12.5,
            y: 12.5,
            r: 2.0,
        }],
    },
];

/// The map called `name`.
pub fn map_info(name: &str) -> Option<&'static MapInfo> {
    MAPS.iter().find(|m| m.name == name)
}

/// The pathing grid of a terrain family: `true` where ground units may stand.
/// Indexed `[y * MAP_SIZE + x]` by integer cell.
pub fn pathing_grid(terrain: Terrain) -> Vec<bool> {
    let n = MAP_SIZE as i32;
    let mut grid = vec![false; MAP_SIZE * MAP_SIZE];
    for y in 0..n {
        for x in 0..n {
            let border = x == 0 || y == 0 || x == n - 1 || y == n - 1;
            let walkable = !border
                && match terrain {
                    Terrain::Open => true,
                    // Upper-right and lower-left regions joined by a three-cell diagonal choke.
                    Terrain::Corridor => {
                        (x >= 13 && y >= 13)
                            || (x < 12 && y < 12)
                            || ((10..15).contains(&x)
                                && (10..15).contains(&y)
                                && (x - y).abs() <= 1)
                    }
                    // A band between cliffs, with a bar in the middle that forces a detour.
                    Terrain::Ravine => (4..28).contains(&y) && !(y == 13 && (12..20).contains(&x)),
                };
            grid[(y * n + x) as usize] = walkable;
        }
    }
    grid
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reachable(grid: &[bool], from: (usize, usize)) -> Vec<bool> {
        let mut seen = vec![false; grid.len()];
        let mut stack = vec![from];
        while let Some((x, y)) = stack.pop() {
            let i = y * MAP_SIZE + x;
            if !grid[i] || seen[i] {
                continue;
            }
            seen[i] = true;
            for (dx, dy) in [(1i32, 0i32), (-1, 0), (0, 1), (0, -1)] {
                let (nx, ny) = (x as i32 + dx, y as i32 + dy);
                if (0..MAP_SIZE as i32).contains(&nx) && (0..MAP_SIZE as i32).contains(&ny) {
                    stack.push((nx as usize, ny as usize));
                }
            }
        }
        seen
    }

    #[test]
    fn every_map_is_connected_and_spawns_on_walkable_ground() {
        for map in MAPS {
            let grid = pathing_grid(map.terrain);
            let c = |p: (f32, f32)| (p.0 as usize, p.1 as usize);
            let from_allies = reachable(&grid, c(map.ally_centre));
            for p in [map.enemy_centre, map.attack_point] {
                let (x, y) = c(p);
                assert!(
                    from_allies[y * MAP_SIZE + x],
                    "{}: {p:?} unreachable",
                    map.name
                );
            }
            let walkable = grid.iter().filter(|w| **w).count();
            assert_eq!(
                walkable,
                from_allies.iter().filter(|w| **w).count(),
                "{}: islands",
                map.name
            );
        }
    }

    #[test]
    fn no_ally_spawns_inside_a_hazard() {
        for map in MAPS {
            for seed in 0..200 {
                let b = super::super::Battle::new(map, &mut crate::seed::SplitMix64::new(seed));
                for u in &b.units[..b.n_allies] {
                    assert!(
                        !map.hazards.iter().any(|h| h.contains(u.x, u.y)),
                        "{}: seed {seed} at ({}, {})",
                        map.name,
                        u.x,
                        u.y
                    );
                }
            }
        }
    }

    #[test]
    fn corridor_choke_is_narrow() {
        let grid = pathing_grid(Terrain::Corridor);
        // Cells off the diagonal between the regions are blocked.
        assert!(!grid[11 * MAP_SIZE + 14] && !grid[14 * MAP_SIZE + 11]);
        assert!(grid[12 * MAP_SIZE + 12]);
    }
}
