#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

mod error;
mod policy;

pub use error::{PpoError, Result};
pub use policy::{Acted, ActionMode, Actor, Critic, Evaluated, PolicyBatch};
