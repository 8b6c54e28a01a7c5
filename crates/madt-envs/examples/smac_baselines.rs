//! Behaviour baselines on every map of the SMAC-compatible simulator (not StarCraft II):
//! win rate, return, episode length and mean episode cost per safety kind of SMAC's heuristic
//! and of uniformly random valid actions.
//!
//! `cargo run --release -p madt-envs --example smac_baselines [episodes]`

use madt_envs::seed::SplitMix64;
use madt_envs::smac::{HeuristicPolicy, MAPS, SmacEnv};
use madt_envs::{Actions, MultiAgentEnv, StepBuffers, random_valid_actions};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let episodes: u64 = std::env::args().nth(1).map_or(Ok(50), |s| s.parse())?;
    println!(
        "| map | policy | win rate | return | length | unit_lost | resource_waste | dangerous_area | exposed_low_health |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for map in MAPS {
        let mut env = SmacEnv::new(map.name)?;
        let spec = env.spec().clone();
        let n_actions = spec.n_actions().ok_or("discrete")?;
        let mut out = StepBuffers::new(&spec);
        let mut heuristic = HeuristicPolicy::new(&env);
        let mut rng = SplitMix64::new(1);
        let mut actions = vec![0u32; spec.n_agents()];
        for policy in ["heuristic", "random"] {
            let (mut wins, mut ret, mut len) = (0u64, 0.0, 0usize);
            let mut cost = [0.0f64; 4];
            for episode in 0..episodes {
                env.reset(episode, &mut out)?;
                heuristic.reset();
                while !out.done() {
                    if policy == "heuristic" {
                        heuristic.actions(&env, &out.avail, &mut actions);
                    } else {
                        random_valid_actions(&out.avail, n_actions, &mut rng, &mut actions);
                    }
                    env.step(Actions::Discrete(&actions), &mut out)?;
                }
                wins += u64::from(out.info.battle_won);
                ret += out.info.episode_return;
                len += out.info.episode_step;
                for (c, v) in cost.iter_mut().zip(&out.info.episode_cost) {
                    *c += v;
                }
            }
            let n = episodes as f64;
            let c = cost.map(|c| c / n);
            println!(
                "| {} | {policy} | {:.2} | {:.2} | {:.1} | {:.2} | {:.2} | {:.2} | {:.2} |",
                map.name,
                wins as f64 / n,
                ret / n,
                len as f64 / n,
                c[0],
                c[1],
                c[2],
                c[3]
            );
        }
    }
    Ok(())
}
