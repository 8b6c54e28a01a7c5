#![doc = include_str!("../README.md")]
#![warn(missing_docs)]

mod error;
mod order;

pub use error::{CreditError, Result};
pub use order::AgentOrder;
