//! # aerodpo-sim — the embedded, deterministic world
//!
//! Procedurally generated city maps ([`mapgen`]), a multirotor point mass
//! ([`vehicle`]) flying the AeroVLA motion primitive of each action, collision of
//! the swept body with parry3d ([`world`]), ray-cast front/down RGB + depth cameras
//! ([`render`]), routes and splits ([`routes`]), episodes with bit-exact snapshots
//! and a ring of recent steps for rollback ([`episode`]), TravelUAV metrics and an
//! evaluation loop for any [`Pilot`] ([`metrics`]), the privileged [`Expert`] and the
//! [`GreedyDirection`] baseline ([`pilot`]), and top-down plots ([`plot`]).
//!
//! ```
//! use aerodpo_sim::{Catalog, Episode, Expert, Pilot, Split};
//! let catalog = Catalog::new();
//! let route = catalog.route(Split::Seen, 0).unwrap();
//! let mut ep = Episode::new(catalog.world(route.map), route);
//! let mut expert = Expert::new();
//! expert.reset(&ep);
//! let before = ep.snapshot();
//! let d = expert.decide(&ep).unwrap();
//! let first = ep.step(&d);
//! ep.restore(&before).unwrap();
//! assert_eq!(ep.step(&d), first); // the future is bit-identical
//! let layout = aerodpo_core::FrameLayout::mosaic(96, true).unwrap();
//! let (mut rgb, mut depth) = (vec![0u8; layout.rgb_len()], vec![0f32; layout.pixels()]);
//! ep.render(96, &mut rgb, Some(&mut depth)).unwrap();
//! ```
//!
//! Conventions: the public API speaks NED (`aerodpo_core::Ned`, metres, yaw
//! clockwise from north); geometry inside the world is stored z-up
//! ([`geometry::V3`]). Nothing reads the wall clock; the only randomness is
//! seeded generators owned by the map, the route and the episode.
#![warn(missing_docs)]

pub mod catalog;
pub mod depth_check;
pub mod episode;
pub mod geometry;
pub mod map_id;
pub mod mapgen;
pub mod metrics;
pub mod occupancy;
pub mod pilot;
pub mod planner;
pub mod plot;
pub mod policy_pilot;
pub mod record;
pub mod render;
pub mod rollback;
pub mod routes;
pub mod vehicle;
pub mod world;

pub use catalog::{Category, ObjectShape, ObjectSize};
pub use episode::{
    EndReason, Episode, EpisodeResult, PerturbError, RecentStep, RestoreError, Snapshot, Status, StepError, StepOutcome,
};
pub use mapgen::{MapFamily, MapId};
pub use metrics::{evaluate, evaluate_parallel, fly_episode, EvalError, EvalReport, NcfBreakdown, Rates};
pub use pilot::{
    Expert, GreedyDirection, Lapses, OracleStop, Pilot, ReactiveExpert, CRUISE_CLIMB_CREDIT, HOVER, LAND,
    MAX_LOOKAHEAD_WIDTH_M, REACTIVE_APPROACH_RANGE_M,
};
pub use policy_pilot::{DecisionStats, PolicyPilot};
pub use record::{expert_observations, RecordError, RecordedObservation};
pub use render::{back_project, render_mosaic, render_mosaic_labelled, RenderError, View, FAR_M};
pub use routes::{Catalog, Difficulty, Route, RouteError, Split, UnknownSplit, HARD_THRESHOLD_M};
pub use vehicle::{PrimitiveTracker, Setpoint, TrackPhase, VehicleParams, VehicleState};
pub use world::{Contact, ContactKind, Palette, Streets, World};
