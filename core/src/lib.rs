//! # aerodpo-core
//!
//! The vocabulary every AeroDPO crate shares, and nothing heavier: no llama.cpp,
//! no world, no I/O.
//!
//! * [`units`] — frame and unit conventions (NED, metres, radians, yaw clockwise
//!   from north) as documented types.
//! * [`action`] — [`Action`] (body-relative, self-explaining fields), its 99-bin
//!   token codec and the action text `FF DD YY[ LAND]`, parsed strictly into a
//!   [`Decision`].
//! * [`gguf`] — GGUF headers read and checked without llama.cpp (what the
//!   runtime checks before llama.cpp loads a file).
//! * [`grammar`] — the GBNF grammar that admits exactly the valid action texts,
//!   and a small GBNF interpreter used to prove it.
//! * [`prompt`] — the fuzzy [`DirectionHint`] and the user-turn text of the
//!   model contract.
//! * [`frame`] — the camera-frame layout carried over iceoryx2 (a `#[repr(C)]`
//!   header plus mosaic RGB8 and optional f32 depth) with validating views.
//! * [`fit`] — how the mosaic fills the vision encoder's square input
//!   ([`ImageFit`]: padded by llama.cpp, or stretched by whole pixels).
//! * [`policy`] — the [`policy::Policy`] trait: observation (mosaic + user turn)
//!   → decision with per-stage timings; the runtime implements it, the world flies it.
//! * [`motion`] — how one action is executed (turn, then translate or only change
//!   altitude), shared by the world and the firmware bridge.
//!
//! ```
//! use aerodpo_core::{Action, Decision};
//! let d: Decision = "98 49 60".parse().unwrap();
//! let a: Action = d.action();
//! assert_eq!(a.forward_m, 5.0);
//! assert_eq!(d.to_string(), "98 49 60");
//! assert!("98 49 99".parse::<Decision>().is_err());
//! ```
#![warn(missing_docs)]

pub mod action;
pub mod action_text;
pub mod apf;
pub mod fit;
pub mod frame;
pub mod gguf;
pub mod grammar;
pub mod motion;
pub mod policy;
pub mod prompt;
pub mod units;

pub use action::{Action, ActionBins, Axis, CodecError, Decision, ParseError, BIN_COUNT, BIN_MAX};
pub use fit::{FitError, Fitted, ImageFit, UnknownFit, FIT_KEY};
pub use frame::{FrameError, FrameHeader, FrameLayout, FrameView, FrameViewMut, CAMERA_SERVICE};
pub use motion::{MotionPrimitive, YAW_TRANSLATE_THRESHOLD_RAD};
pub use prompt::{DirectionHint, HintError, PromptError, UnknownHint, UserTurn};
pub use units::{wrap_angle, Ned, Pose};

/// At most this many actions (steps) make one episode.
pub const MAX_EPISODE_STEPS: u32 = 200;
/// An episode succeeds when the vehicle stops within this distance of the target (m).
pub const SUCCESS_RADIUS_M: f32 = 20.0;
