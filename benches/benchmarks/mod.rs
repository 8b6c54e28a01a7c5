pub mod data;
pub mod envs;
pub mod safety;
