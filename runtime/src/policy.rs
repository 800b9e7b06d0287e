//! The [`Policy`] trait and its observation and output types, from the model
//! contract in `aerodpo-core` (re-exported here, where the runtime implements it).

pub use aerodpo_core::policy::{Observation, ObservationError, Policy, PolicyOutput, StageTimings};
