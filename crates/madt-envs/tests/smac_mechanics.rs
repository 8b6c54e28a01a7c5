//! Unit mechanics of the simulator, each in a scripted duel.

use madt_envs::seed::SplitMix64;
use madt_envs::smac::{Battle, MapInfo, Order, StepEvents, Terrain, UnitType};

fn duel(allies: &'static [(UnitType, usize)], enemies: &'static [(UnitType, usize)]) -> Battle {
    let map = Box::leak(Box::new(MapInfo {
        name: "duel",
        allies,
        enemies,
        episode_limit: 100,
        ally_type_order: &[],
        enemy_type_order: &[],
        ally_centre: (10.0, 16.0),
        enemy_centre: (20.0, 16.0),
        attack_point: (10.0, 16.0),
        terrain: Terrain::Open,
        hazards: &[],
    }));
    let mut b = Battle::new(map, &mut SplitMix64::new(0));
    for u in &mut b.units {
        u.order = Order::Stop;
    }
    b
}

fn place(b: &mut Battle, i: usize, x: f32, y: f32) {
    b.units[i].x = x;
    b.units[i].y = y;
}

fn ticks(b: &mut Battle, n: usize) -> StepEvents {
    let mut rng = SplitMix64::new(1);
    let mut events = StepEvents::default();
    for _ in 0..n {
        b.tick(&mut rng, &mut events);
    }
    events
}

#[test]
fn shields_absorb_first_and_armour_reduces_health_hits() {
    // A marine (6 damage) on a stalker: shields take all 6; no armour on shields.
    let mut b = duel(&[(UnitType::Marine, 1)], &[(UnitType::Stalker, 1)]);
    place(&mut b, 0, 10.0, 16.0);
    place(&mut b, 1, 13.0, 16.0);
    b.units[0].order = Order::Attack(1);
    ticks(&mut b, 1);
    assert_eq!((b.units[1].shield, b.units[1].health), (74.0, 80.0));
    // Without shields the stalker's armour 1 takes 1 off every hit.
    b.units[1].shield = 0.0;
    b.units[0].cooldown = 0.0;
    ticks(&mut b, 1);
    assert_eq!(b.units[1].health, 75.0);
}

#[test]
fn zealot_hits_twice_and_bonuses_apply() {
    // Zealot: 2 x 8 on a marine (no armour) = 16.
    let mut b = duel(&[(UnitType::Zealot, 1)], &[(UnitType::Marine, 1)]);
    place(&mut b, 0, 10.0, 16.0);
    place(&mut b, 1, 10.9, 16.0);
    b.units[0].order = Order::Attack(1);
    ticks(&mut b, 1);
    assert_eq!(b.units[1].health, 45.0 - 16.0);
    // Marauder: 10 + 10 against armoured (stalker shield absorbs all 20).
    let mut b = duel(&[(UnitType::Marauder, 1)], &[(UnitType::Stalker, 1)]);
    place(&mut b, 0, 10.0, 16.0);
    place(&mut b, 1, 15.0, 16.0);
    b.units[0].order = Order::Attack(1);
    ticks(&mut b, 1);
    assert_eq!(b.units[1].shield, 60.0);
}

#[test]
fn units_walk_into_range_before_attacking() {
    let mut b = duel(&[(UnitType::Zealot, 1)], &[(UnitType::Marine, 1)]);
    place(&mut b, 0, 10.0, 16.0);
    place(&mut b, 1, 14.0, 16.0);
    b.units[0].order = Order::Attack(1);
    ticks(&mut b, 24);
    assert!(b.units[0].x > 11.0, "the zealot walked towards the marine");
    assert!(b.units[1].health < 45.0, "and hit it once in melee range");
}

#[test]
fn overkill_is_counted_as_waste() {
    // Three marines on a marine with 1 health: the first shot kills it with 5 of its 6
    // damage wasted; the others see their target dead and hold fire.
    let mut b = duel(&[(UnitType::Marine, 3)], &[(UnitType::Marine, 1)]);
    for (i, y) in [(0, 15.0), (1, 16.0), (2, 17.0)] {
        place(&mut b, i, 10.0, y);
        b.units[i].order = Order::Attack(3);
    }
    place(&mut b, 3, 13.0, 16.0);
    b.units[3].health = 1.0;
    let events = ticks(&mut b, 1);
    assert!(!b.units[3].alive());
    assert!(
        (events.wasted - 5.0 / 6.0).abs() < 1e-5,
        "{}",
        events.wasted
    );
}

#[test]
fn baneling_splashes_and_dies() {
    let mut b = duel(&[(UnitType::Baneling, 1)], &[(UnitType::Marine, 3)]);
    place(&mut b, 0, 10.0, 16.0);
    place(&mut b, 1, 10.9, 16.0);
    place(&mut b, 2, 11.5, 17.0); // within 2.2 + 0.375 of the baneling
    place(&mut b, 3, 15.0, 16.0); // far away
    b.units[0].order = Order::Attack(1);
    ticks(&mut b, 1);
    assert!(!b.units[0].alive(), "the baneling bursts");
    assert!(!b.units[1].alive() && !b.units[2].alive());
    assert_eq!(b.units[3].health, 45.0);
}

#[test]
fn colossus_beam_hits_a_line_across_the_shot() {
    let mut b = duel(&[(UnitType::Colossus, 1)], &[(UnitType::Zergling, 3)]);
    place(&mut b, 0, 10.0, 16.0);
    place(&mut b, 1, 15.0, 16.0); // the target
    place(&mut b, 2, 15.0, 17.2); // on the beam, across the shot
    place(&mut b, 3, 16.5, 16.0); // behind the target, off the beam
    b.units[0].order = Order::Attack(1);
    ticks(&mut b, 1);
    // 2 x (10 + 5 light) = 30 on each zergling hit (then a tick of regeneration).
    assert!((b.units[1].health - 5.0).abs() < 0.05);
    assert!((b.units[2].health - 5.0).abs() < 0.05);
    assert_eq!(b.units[3].health, 35.0);
}

#[test]
fn medivac_heals_with_energy() {
    let mut b = duel(
        &[(UnitType::Medivac, 1), (UnitType::Marine, 1)],
        &[(UnitType::Marine, 1)],
    );
    place(&mut b, 0, 10.0, 16.0);
    place(&mut b, 1, 11.0, 16.0);
    place(&mut b, 2, 25.0, 16.0);
    b.units[1].health = 20.0;
    b.units[0].order = Order::Attack(1);
    let energy = b.units[0].energy;
    ticks(&mut b, 16); // one second
    assert!(
        (b.units[1].health - 29.0).abs() < 1e-3,
        "9 hp per second: {}",
        b.units[1].health
    );
    let spent = energy + 0.5625 - b.units[0].energy;
    assert!((spent - 3.0).abs() < 1e-3, "3 hp per energy: spent {spent}");
    // Out of energy: no healing.
    b.units[0].energy = 0.0;
    let before = b.units[1].health;
    ticks(&mut b, 1);
    assert!(b.units[1].health - before < 0.05);
}

#[test]
fn shields_regenerate_after_ten_quiet_seconds_and_zerglings_heal() {
    let mut b = duel(&[(UnitType::Stalker, 1)], &[(UnitType::Zergling, 1)]);
    place(&mut b, 0, 5.0, 5.0);
    place(&mut b, 1, 25.0, 25.0);
    b.units[0].shield = 10.0;
    b.units[0].since_damage = 0.0;
    b.units[1].health = 10.0;
    ticks(&mut b, 16 * 9);
    assert_eq!(
        b.units[0].shield, 10.0,
        "no regeneration within 10 s of damage"
    );
    ticks(&mut b, 16 * 2);
    assert!(b.units[0].shield > 10.0 && b.units[0].shield <= 14.0);
    assert!(
        (b.units[1].health - (10.0 + 0.38 * 11.0)).abs() < 0.05,
        "{}",
        b.units[1].health
    );
}

#[test]
fn ground_units_cannot_hit_air() {
    let mut b = duel(&[(UnitType::Zealot, 1)], &[(UnitType::Medivac, 1)]);
    place(&mut b, 0, 10.0, 16.0);
    place(&mut b, 1, 10.5, 16.0);
    b.units[0].order = Order::Attack(1);
    ticks(&mut b, 16);
    assert_eq!(b.units[1].health, 150.0);
}

#[test]
fn enemy_ai_attack_moves_and_engages() {
    let mut b = duel(&[(UnitType::Marine, 1)], &[(UnitType::Marine, 1)]);
    b.units[1].order = Order::AttackMove {
        x: 10.0,
        y: 16.0,
        target: None,
    };
    let start = b.units[1].x;
    ticks(&mut b, 16 * 3);
    assert!(
        b.units[1].x < start - 3.0,
        "it walks towards the attack point"
    );
    assert!(b.units[0].health < 45.0, "and shoots the ally it meets");
}

#[test]
fn collisions_push_units_apart() {
    let mut b = duel(&[(UnitType::Zealot, 2)], &[(UnitType::Marine, 1)]);
    place(&mut b, 0, 10.0, 16.0);
    place(&mut b, 1, 10.2, 16.0);
    ticks(&mut b, 8);
    let d = b.centre_distance(0, 1);
    assert!(
        d >= 0.99,
        "zealots (radius 0.5) still overlap at distance {d}"
    );
}
