pub mod data;
pub mod envs;
pub mod kernels;
pub mod safety;
