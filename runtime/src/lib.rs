//! # aerodpo-runtime
//!
//! The onboard AeroDPO policy: what flies the drone.
//!
//! * [`infer`] — the one inference layer over llama.cpp ([`infer::Model`],
//!   [`infer::Session`], [`infer::Sampler`]): every call into llama.cpp goes through it.
//! * [`policy`] — the [`Policy`] trait (observation → [`aerodpo_core::Decision`] with per-stage timings).
//! * [`llama`] — [`LlamaPolicy`]: text GGUF + optional LoRA adapter + mmproj through
//!   llama.cpp's `mtmd`, the GGUF's chat template, greedy decoding under the action
//!   grammar, and the measured fast path ([`DecodeMode::Fast`]).
//! * [`model_dir`] — the model directory convention and a header check that names
//!   the bad file before llama.cpp loads anything; [`gguf`] reads GGUF headers.
//! * [`action_tokens`] — the action grammar as a token automaton (fast path).
//! * [`frames`] — the iceoryx2 camera subscriber (freshest frame, stale ones counted)
//!   and a PNG source.
//! * [`decision_loop`] — frame + vehicle state → hint → decision → motion primitive,
//!   with a deadline; [`MotionSink`] is where decisions go (the firmware bridge).
//! * [`bridge_sink`] — [`MotionSink`] + [`VehicleStateSource`] over the firmware bridge.
//! * [`config`] — `fly.toml`.
//! * [`bench`] — the runtime-vs-bare benchmark behind `aerodpo-fly bench`.
#![warn(missing_docs)]

pub mod action_tokens;
pub mod bench;
pub mod bridge_sink;
pub mod config;
pub mod decision_loop;
pub mod frames;
pub mod gguf;
pub mod infer;
pub mod llama;
pub mod model_dir;
pub mod policy;

pub use decision_loop::{
    run_episode, LoopLimits, LoopReport, Mission, MotionSink, SinkError, VehicleState, VehicleStateSource,
};
pub use frames::{FrameSource, FrameStats, IceoryxFramePublisher, IceoryxFrameSource, PngFrameSource};
pub use llama::{CacheType, DecideError, DecodeMode, FlashAttention, LlamaConfig, LlamaPolicy, LoadError};
pub use model_dir::{ModelDirError, ModelFiles};
pub use policy::{Observation, Policy, PolicyOutput, StageTimings};
