//! # aerodpo-trainer
//!
//! The offline side of AeroDPO. This part builds `aerodpo-tiny`, the small VLA
//! every test and demo flies with, in an architecture stock llama.cpp runs:
//!
//! * [`config`] — model sizes from TOML (`configs/tiny.toml`, `configs/fixture.toml`).
//! * [`model`] — the candle model (text decoder `qwen3`, vision `clip` + `mlp`
//!   projector), built from `VarBuilder`s under GGUF tensor names, differentiable.
//! * [`mosaic`] — how the 1:2 mosaic is padded to the square vision input, exactly
//!   as llama.cpp's `mlp` preprocessor does.
//! * [`vocab`] — the SPM vocabulary and ChatML chat template written to the GGUF.
//! * [`init`] — seeded, platform-independent random initialisation.
//! * [`checkpoint`] — safetensors + `config.toml` with shape-checked loading.
//! * [`gguf`] — export to `model.gguf` + `mmproj.gguf`.
//! * [`llama`] — llama.cpp's tokenizer (vocab-only) and an `mtmd` runner.
//! * [`decode`], [`infer`] — grammar-constrained greedy decoding and teacher-forced
//!   logits in candle, the mirror of the runtime's decoding.
//! * [`obs`] — seeded synthetic observations (parity checks, benches).
//! * [`demos`] — expert demonstrations from the world as Parquet shards (resumable).
//! * [`scene`] — training-only heads (the stop probe's layer, the privileged scene task).
//! * [`sft`] — behaviour cloning on them: AdamW, warmup + cosine, clipping, checkpoints, resume.
//! * [`eval`] — closed-loop evaluation of an exported model through the runtime's `LlamaPolicy`.
#![warn(missing_docs)]

pub mod analyze;
pub mod augment;
pub mod checkpoint;
pub mod config;
pub mod decode;
pub mod demos;
pub mod eval;
pub mod fsutil;
pub mod gguf;
pub mod infer;
pub mod init;
pub mod llama;
pub mod model;
pub mod mosaic;
pub mod obs;
pub mod optim;
pub mod parity;
pub mod recipe;
pub mod scene;
pub mod sft;
pub mod train;
pub mod vocab;

pub use config::ModelConfig;
pub use model::TinyVla;

/// Most tokens one action can take (`F F ▁ D D ▁ Y Y`, ` LAND` letter by letter, end).
pub const MAX_ACTION_TOKENS: usize = 16;
