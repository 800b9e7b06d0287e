//! The [`Policy`] trait: one observation in, one decision out, with per-stage timings.

use crate::{Decision, FrameView, UserTurn};
use serde::Serialize;

/// One observation: the RGB mosaic (front over down) and the user turn (hint + description).
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    rgb: &'a [u8],
    width: u32,
    height: u32,
    turn: &'a UserTurn<'a>,
}

/// Why an observation was rejected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ObservationError {
    /// Width or height is zero.
    #[error("observation image is {width}×{height} px; both sides must be at least 1")]
    Empty {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
    /// The byte count is not `width × height × 3`.
    #[error("observation image claims {width}×{height} RGB8 ({want} bytes) but holds {got} bytes")]
    SizeMismatch {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
        /// Bytes expected.
        want: usize,
        /// Bytes given.
        got: usize,
    },
}

impl<'a> Observation<'a> {
    /// An observation of an RGB8 image (`rgb.len() == width × height × 3`).
    pub fn new(rgb: &'a [u8], width: u32, height: u32, turn: &'a UserTurn<'a>) -> Result<Self, ObservationError> {
        if width == 0 || height == 0 {
            return Err(ObservationError::Empty { width, height });
        }
        let want = width as usize * height as usize * 3;
        if rgb.len() != want {
            return Err(ObservationError::SizeMismatch { width, height, want, got: rgb.len() });
        }
        Ok(Observation { rgb, width, height, turn })
    }

    /// An observation of a validated camera frame (its RGB mosaic; depth is not shown to the policy).
    pub fn from_frame(frame: &FrameView<'a>, turn: &'a UserTurn<'a>) -> Self {
        let l = frame.layout();
        Observation { rgb: frame.rgb(), width: l.width(), height: l.height(), turn }
    }

    /// RGB8 bytes, row-major.
    pub fn rgb(&self) -> &'a [u8] {
        self.rgb
    }
    /// Width, px.
    pub fn width(&self) -> u32 {
        self.width
    }
    /// Height, px.
    pub fn height(&self) -> u32 {
        self.height
    }
    /// The user turn.
    pub fn turn(&self) -> &'a UserTurn<'a> {
        self.turn
    }
}

/// Wall time of each stage of one decision, milliseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageTimings {
    /// Chat template, tokenization and image preprocessing.
    pub tokenize_ms: f64,
    /// Vision encoder (image → embeddings).
    pub encode_ms: f64,
    /// Text decoder over the prompt (text tokens and image embeddings; on the
    /// fast path also the draft decoded in one call with the text after the image).
    pub prefill_ms: f64,
    /// Generating the action tokens.
    pub decode_ms: f64,
    /// The whole decision.
    pub total_ms: f64,
}

/// The result of one decision.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PolicyOutput {
    /// The parsed decision.
    pub decision: Decision,
    /// Per-stage wall times.
    pub timings: StageTimings,
    /// Prompt positions evaluated for this decision (reused prefix excluded).
    pub prompt_tokens: u32,
    /// Prompt positions reused from the KV cache.
    pub reused_tokens: u32,
    /// Action tokens produced.
    pub generated_tokens: u32,
    /// Decoder calls made while generating.
    pub decode_calls: u32,
    /// Draft tokens decoded (fast path, see `LlamaConfig::action_drafts`).
    pub drafted_tokens: u32,
    /// Draft tokens that greedy decoding confirmed and kept.
    pub accepted_draft_tokens: u32,
}

/// An onboard policy: observation → decision.
///
/// Implementations must not keep anything from one call that changes the next
/// call's answer for the same observation (caches are allowed only when they are
/// exact), so a trainer can score any observation without side effects.
pub trait Policy {
    /// Why a decision failed.
    type Error: std::error::Error + Send + Sync + 'static;

    /// Decides one step.
    fn decide(&mut self, obs: &Observation<'_>) -> Result<PolicyOutput, Self::Error>;

    /// Called when a new episode starts (the default does nothing).
    fn begin_episode(&mut self) {}
}
