//! The model flags `once` and `bench` share, and the runtime config they make.

use aerodpo_runtime::{CacheType, DecodeMode, FlashAttention, LlamaConfig};
use clap::Args;
use std::collections::BTreeMap;
use std::path::PathBuf;

#[derive(Args)]
pub(crate) struct ModelArgs {
    /// Model directory: model.gguf, mmproj.gguf, optional adapter*.gguf and model.toml.
    #[arg(long)]
    pub(crate) model: PathBuf,
    /// Decoder threads (default: physical cores).
    #[arg(long)]
    pub(crate) threads: Option<u32>,
    /// Prompt threads (default: physical cores).
    #[arg(long)]
    pub(crate) threads_batch: Option<u32>,
    /// Layers offloaded to the GPU (needs a `cuda` build).
    #[arg(long, default_value_t = 0)]
    pub(crate) gpu_layers: u32,
    /// Context size in tokens (capped at the model's trained context). The prompt at
    /// 384 px views (2304 image tokens) needs more than the default.
    #[arg(long, default_value_t = LlamaConfig::default().n_ctx)]
    pub(crate) context: u32,
    /// LoRA scale for one adapter file, NAME=SCALE (repeatable; default 1.0).
    #[arg(long, value_parser = parse_scale)]
    pub(crate) adapter_scale: Vec<(String, f32)>,
    /// Use the plain decoding path instead of the fast one (`once` only).
    #[arg(long)]
    pub(crate) plain: bool,
    /// Fast path: decode forced tokens (the separators) in one call with the token before
    /// them (true) or one call per token (false). Default: true with GPU layers, false on
    /// the CPU, where ggml's kernels for 2-row batches cost more than two 1-row calls.
    #[arg(long)]
    pub(crate) batch_forced: Option<bool>,
    /// Fast path: distinct earlier actions kept as drafts for the next one (0 = none).
    /// A draft is decoded in one call and kept as far as greedy decoding confirms it.
    #[arg(long, default_value_t = LlamaConfig::default().action_drafts)]
    pub(crate) action_drafts: usize,
    /// Flash attention in the decoder (auto: where the backend has the kernel).
    #[arg(long, value_enum, default_value = "auto")]
    pub(crate) flash_attn: FlashAttention,
    /// Element type of the K cache.
    #[arg(long, value_enum, default_value = "f16")]
    pub(crate) cache_type_k: CacheType,
    /// Element type of the V cache (quantized types need flash attention).
    #[arg(long, value_enum, default_value = "f16")]
    pub(crate) cache_type_v: CacheType,
    /// Fast path: the image, the text after it and the draft in one decoder call
    /// where that is exact (false: the image in one call, the text in another).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub(crate) merge_image_text: bool,
}

fn parse_scale(s: &str) -> Result<(String, f32), String> {
    let (n, v) = s.split_once('=').ok_or_else(|| format!("{s:?} is not NAME=SCALE"))?;
    let v: f32 = v.parse().map_err(|_| format!("{v:?} is not a number"))?;
    if !v.is_finite() {
        return Err(format!("{v} is not finite"));
    }
    Ok((n.to_string(), v))
}

impl ModelArgs {
    pub(crate) fn config(&self) -> LlamaConfig {
        LlamaConfig {
            n_threads: self.threads,
            n_threads_batch: self.threads_batch,
            n_gpu_layers: self.gpu_layers,
            n_ctx: self.context,
            adapter_scales: self.adapter_scale.iter().cloned().collect::<BTreeMap<_, _>>(),
            mode: if self.plain { DecodeMode::Plain } else { DecodeMode::Fast },
            batch_forced: self.batch_forced,
            action_drafts: self.action_drafts,
            flash_attn: self.flash_attn,
            cache_type_k: self.cache_type_k,
            cache_type_v: self.cache_type_v,
            merge_image_text: self.merge_image_text,
            ..LlamaConfig::default()
        }
    }
}
