//! Pilots: anything that turns an episode's current state into a [`Decision`].
//! The trainer's learned policy plugs in by implementing [`Pilot`] too.
//!
//! [`base`] holds the trait, the stop and hover decisions, the non-learning
//! [`GreedyDirection`] baseline and the diagnostic wrappers ([`OracleStop`],
//! [`Lapses`]); [`expert`] the privileged planner-following [`Expert`]; [`reactive`]
//! the privileged local-field [`ReactiveExpert`].
//!
//! [`Decision`]: aerodpo_core::Decision

pub mod base;
pub mod expert;
pub mod reactive;

pub use base::{GreedyDirection, Lapses, OracleStop, Pilot, HOVER, LAND};
pub use expert::{Expert, EXPERT_LAND_RADIUS_M};
pub use reactive::{
    ReactiveExpert, CRUISE_CLIMB_CREDIT, MAX_LOOKAHEAD_WIDTH_M, REACTIVE_APPROACH_RANGE_M, REACTIVE_CLEARANCE_M,
    REACTIVE_SWEEP_RADIUS_M,
};
