pub mod envs;
pub mod safety;
