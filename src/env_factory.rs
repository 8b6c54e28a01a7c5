//! Where the pipelines get their environments: any [`MultiAgentEnv`] through a factory. The id
//! registry of `madt_envs` ([`registry`]) is the command line's factory, not the only one: a
//! user's own environment trains, fine-tunes, evaluates and records datasets through `*_on`
//! functions ([`crate::mappo::train_mappo_on`], [`crate::finetune::finetune_on`],
//! [`crate::evaluate::evaluate_on`], [`crate::collect::collect_on`]) without a fork.

use madt_envs::{MultiAgentEnv, VecEnv};

/// An environment maker: each call builds one fresh environment.
pub type EnvFactory<'a> = &'a (dyn Fn() -> anyhow::Result<Box<dyn MultiAgentEnv>> + Sync);

/// The registry's maker for `id` (`smac:2s3z`, `mamujoco:HalfCheetah-2x3`, ...).
pub fn registry(id: &str) -> impl Fn() -> anyhow::Result<Box<dyn MultiAgentEnv>> + Sync + '_ {
    move || Ok(madt_envs::make_env(id)?)
}

/// `envs` environments from `make` on a [`VecEnv`] seeded with `seed` ([`VecEnv::on_cores`]).
pub fn vec_env(
    make: EnvFactory<'_>,
    envs: usize,
    seed: u64,
) -> anyhow::Result<VecEnv<Box<dyn MultiAgentEnv>>> {
    let boxed = (0..envs)
        .map(|_| make())
        .collect::<anyhow::Result<Vec<_>>>()?;
    Ok(VecEnv::on_cores(boxed, seed)?)
}

/// The one action box every agent of `spec` has, `(dim, low, high)`: what an actor of
/// continuous actions shared by the agents, or the same for each, needs.
pub fn common_action_box(spec: &madt_envs::EnvSpec) -> anyhow::Result<(usize, f32, f32)> {
    let Some(&madt_envs::ActionSpace::Continuous { dim, low, high }) = spec.action_spaces.first()
    else {
        anyhow::bail!("{}: agent 0's actions are not continuous (a box)", spec.id);
    };
    let same = madt_envs::ActionSpace::Continuous { dim, low, high };
    anyhow::ensure!(
        spec.action_spaces.iter().all(|a| *a == same),
        "{}: the actors need every agent's action box to be the same ({:?})",
        spec.id,
        spec.action_spaces
    );
    Ok((dim, low, high))
}

/// [`vec_env`] for a run whose config names `id`: the environments `make` builds must be
/// that one.
pub fn vec_env_of(
    make: EnvFactory<'_>,
    envs: usize,
    seed: u64,
    id: &str,
) -> anyhow::Result<VecEnv<Box<dyn MultiAgentEnv>>> {
    let vec = vec_env(make, envs, seed)?;
    anyhow::ensure!(
        vec.spec().id == id,
        "the environments are {}, the config names {id}",
        vec.spec().id
    );
    Ok(vec)
}
