//! Unit types and their stats (SMAClite's tables: Liquipedia LotV values at "Faster" speed).

/// Unit attributes that damage bonuses refer to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attributes {
    /// Light armour (colossus bonus).
    pub light: bool,
    /// Armoured (marauder and stalker bonus).
    pub armored: bool,
    /// Flies: ignores terrain and ground collisions, can be hit only by anti-air weapons.
    pub air: bool,
}

/// What a unit's attack does beyond single-target damage.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Weapon {
    /// Damage to one target.
    Single,
    /// The colossus' beam: a `length x width` line perpendicular to the shot, through the
    /// target, hits every overlapping enemy.
    Beam {
        /// Length of the line.
        length: f32,
        /// Width of the line.
        width: f32,
    },
    /// The baneling: explodes on reaching its target, hitting every enemy within `radius`
    /// (plus the victim's radius), and dies.
    Splash {
        /// Radius of the blast.
        radius: f32,
    },
    /// The medivac: heals instead of attacking.
    Heal {
        /// Health restored per second.
        hp_per_s: f32,
        /// Health restored per point of energy.
        hp_per_energy: f32,
    },
}

/// Stats of a unit type.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UnitStats {
    /// Name, e.g. `marine`.
    pub name: &'static str,
    /// Maximum health.
    pub health: f32,
    /// Maximum shield (Protoss), 0 otherwise.
    pub shield: f32,
    /// Armour subtracted from every hit on health.
    pub armor: f32,
    /// Damage of one hit.
    pub damage: f32,
    /// Hits per attack (the zealot's and colossus' double attack).
    pub attacks: u8,
    /// Extra damage per hit against light targets.
    pub bonus_light: f32,
    /// Extra damage per hit against armoured targets.
    pub bonus_armored: f32,
    /// Seconds between attacks.
    pub cooldown: f32,
    /// Weapon range, edge to edge (melee 0.1).
    pub range: f32,
    /// Movement speed, distance per second.
    pub speed: f32,
    /// Collision radius.
    pub radius: f32,
    /// Attributes.
    pub attributes: Attributes,
    /// Whether the weapon can target air units.
    pub hits_air: bool,
    /// Health regenerated per second (zerg).
    pub regen: f32,
    /// Special weapon behaviour.
    pub weapon: Weapon,
    /// SMAC's normaliser of the cooldown (game loops) or, for the medivac, of energy.
    pub max_cooldown: f32,
}

/// The unit types of the supported maps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum UnitType {
    /// Terran marine.
    Marine,
    /// Terran marauder.
    Marauder,
    /// Terran medivac (heals).
    Medivac,
    /// Protoss stalker.
    Stalker,
    /// Protoss zealot.
    Zealot,
    /// Protoss colossus.
    Colossus,
    /// Zerg zergling.
    Zergling,
    /// Zerg baneling.
    Baneling,
}

const LIGHT: Attributes = Attributes {
    light: true,
    armored: false,
    air: false,
};
const ARMORED: Attributes = Attributes {
    light: false,
    armored: true,
    air: false,
};

impl UnitType {
    /// The stats of this type.
    pub const fn stats(self) -> &'static UnitStats {
        match self {
            UnitType::Marine => &MARINE,
            UnitType::Marauder => &MARAUDER,
            UnitType::Medivac => &MEDIVAC,
            UnitType::Stalker => &STALKER,
            UnitType::Zealot => &ZEALOT,
            UnitType::Colossus => &COLOSSUS,
            UnitType::Zergling => &ZERGLING,
            UnitType::Baneling => &BANELING,
        }
    }

    /// Whether the unit is Protoss (has shields that regenerate).
    pub fn is_protoss(self) -> bool {
        matches!(
            self,
            UnitType::Stalker | UnitType::Zealot | UnitType::Colossus
        )
    }

    /// Whether the unit is Terran (SMAC counts a side of only medivacs as dead).
    pub fn is_medivac(self) -> bool {
        self == UnitType::Medivac
    }
}

const fn base(name: &'static str, health: f32, radius: f32, speed: f32) -> UnitStats {
    UnitStats {
        name,
        health,
        shield: 0.0,
        armor: 0.0,
        damage: 0.0,
        attacks: 1,
        bonus_light: 0.0,
        bonus_armored: 0.0,
        cooldown: 1.0,
        range: 0.1,
        speed,
        radius,
        attributes: LIGHT,
        hits_air: false,
        regen: 0.0,
        weapon: Weapon::Single,
        max_cooldown: 1.0,
    }
}

const MARINE: UnitStats = UnitStats {
    damage: 6.0,
    cooldown: 0.61,
    range: 5.0,
    hits_air: true,
    max_cooldown: 15.0,
    ..base("marine", 45.0, 0.375, 3.15)
};
const MARAUDER: UnitStats = UnitStats {
    armor: 1.0,
    damage: 10.0,
    bonus_armored: 10.0,
    cooldown: 1.07,
    range: 6.0,
    attributes: ARMORED,
    max_cooldown: 25.0,
    ..base("marauder", 125.0, 0.5625, 3.15)
};
const MEDIVAC: UnitStats = UnitStats {
    armor: 1.0,
    range: 4.0,
    attributes: Attributes {
        light: false,
        armored: true,
        air: true,
    },
    weapon: Weapon::Heal {
        hp_per_s: 9.0,
        hp_per_energy: 3.0,
    },
    max_cooldown: 200.0,
    ..base("medivac", 150.0, 0.75, 3.5)
};
const STALKER: UnitStats = UnitStats {
    shield: 80.0,
    armor: 1.0,
    damage: 13.0,
    bonus_armored: 5.0,
    cooldown: 1.34,
    range: 6.0,
    attributes: ARMORED,
    hits_air: true,
    max_cooldown: 35.0,
    ..base("stalker", 80.0, 0.625, 4.13)
};
const ZEALOT: UnitStats = UnitStats {
    shield: 50.0,
    armor: 1.0,
    damage: 8.0,
    attacks: 2,
    cooldown: 0.86,
    max_cooldown: 22.0,
    ..base("zealot", 100.0, 0.5, 3.15)
};
const COLOSSUS: UnitStats = UnitStats {
    shield: 150.0,
    armor: 1.0,
    damage: 10.0,
    attacks: 2,
    bonus_light: 5.0,
    cooldown: 1.07,
    range: 7.0,
    attributes: ARMORED,
    weapon: Weapon::Beam {
        length: 2.8,
        width: 0.3,
    },
    max_cooldown: 24.0,
    ..base("colossus", 200.0, 1.0, 3.15)
};
const ZERGLING: UnitStats = UnitStats {
    damage: 5.0,
    cooldown: 0.497,
    regen: 0.38,
    max_cooldown: 11.0,
    ..base("zergling", 35.0, 0.375, 4.13)
};
const BANELING: UnitStats = UnitStats {
    damage: 80.0,
    cooldown: 1.0,
    range: 0.25,
    regen: 0.38,
    weapon: Weapon::Splash { radius: 2.2 },
    max_cooldown: 1.0,
    ..base("baneling", 30.0, 0.375, 3.15)
};

/// Shields regenerate this many points per second ...
pub const SHIELD_REGEN_PER_S: f32 = 2.0;
/// ... once the unit has taken no damage for this many seconds.
pub const SHIELD_REGEN_DELAY_S: f32 = 10.0;
/// Medivac energy regenerated per second.
pub const ENERGY_REGEN_PER_S: f32 = 0.5625;
/// Medivac energy at spawn, and its maximum.
pub const ENERGY_START: f32 = 50.0;
/// Maximum medivac energy.
pub const ENERGY_MAX: f32 = 200.0;
/// Game loops per second at "Faster" speed (SMAC's cooldowns are in game loops).
pub const LOOPS_PER_S: f32 = 22.4;
/// Enemies acquire targets within this range (plus radii) while attack-moving.
pub const SCAN_RANGE: f32 = 5.0;
