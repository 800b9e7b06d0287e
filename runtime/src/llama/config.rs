//! The settings of a [`LlamaPolicy`](super::LlamaPolicy).

use super::error::LoadError;
use crate::infer::{CacheType, FlashAttention, Model};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// How the action tokens are decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DecodeMode {
    /// Whole prompt, grammar sampler, one token per call.
    Plain,
    /// Prefix KV reuse, forced tokens without logits (batched with the chosen
    /// token where that is cheaper, see [`LlamaConfig::batch_forced`]), early stop.
    #[default]
    Fast,
}

/// Settings of a [`LlamaPolicy`].
#[derive(Debug, Clone, PartialEq)]
pub struct LlamaConfig {
    /// Decoder threads (default: physical cores).
    pub n_threads: Option<u32>,
    /// Prompt/batch threads (default: physical cores; llama.cpp's own default of 4
    /// oversubscribes small boards badly).
    pub n_threads_batch: Option<u32>,
    /// Layers offloaded to the GPU (0 = CPU only; needs the `cuda` feature).
    pub n_gpu_layers: u32,
    /// Context length (prompt + action), tokens.
    pub n_ctx: u32,
    /// Batch size for prompt evaluation.
    pub n_batch: u32,
    /// LoRA scales by adapter file name (override `model.toml`; default 1.0).
    pub adapter_scales: BTreeMap<String, f32>,
    /// Decoding path.
    pub mode: DecodeMode,
    /// Fast path: decode forced tokens in the same decoder call as the chosen
    /// token before them (`true`) or one call per token (`false`). Default: on
    /// with GPU offload, off on the CPU, where ggml's matrix kernels for two or
    /// three rows cost more than as many one-row calls (measured: a 2-token call
    /// is 1.2× a 1-token call on the tiny F16 model, 1.7× on a 12-layer F16 and
    /// 2.8× on a 12-layer Q8_0 decoder). Either way forced tokens are taken
    /// without looking at logits and the decision is the same.
    pub batch_forced: Option<bool>,
    /// Fast path: how many distinct earlier actions are kept as drafts for the
    /// next one (0 = no drafts). A draft's tokens go through the decoder in one
    /// call beside the chosen token; each position's greedy choice under the
    /// grammar is then read from that call's logits, and the draft is kept up to
    /// the first position where the choice differs (the cache after it is
    /// dropped). The decision is the one without drafts; when the policy repeats
    /// itself, generation takes one decoder call instead of one per token.
    pub action_drafts: usize,
    /// Flash attention in the decoder.
    pub flash_attn: FlashAttention,
    /// Element type of the K cache.
    pub cache_type_k: CacheType,
    /// Element type of the V cache (quantized only with flash attention).
    pub cache_type_v: CacheType,
    /// Fast path: decode the image, the text after it and the draft in one
    /// decoder call, the text as its input embeddings (where that is exact, see
    /// [`LlamaPolicy::merges_text_with_image`]); `false`: the image in one call,
    /// the text and the draft in another. The decision is the same either way.
    pub merge_image_text: bool,
}

impl Default for LlamaConfig {
    fn default() -> Self {
        LlamaConfig {
            n_threads: None,
            n_threads_batch: None,
            n_gpu_layers: 0,
            n_ctx: 2048,
            n_batch: 512,
            adapter_scales: BTreeMap::new(),
            mode: DecodeMode::Fast,
            batch_forced: None,
            action_drafts: 32,
            flash_attn: FlashAttention::Auto,
            cache_type_k: CacheType::F16,
            cache_type_v: CacheType::F16,
            merge_image_text: true,
        }
    }
}

/// With flash attention a quantized cache stores each head's row in blocks of
/// 32 values, so the head size must be a multiple of 32 (llama.cpp only logs
/// this and fails the context; here it is a named setting error).
pub(super) fn check_cache_types(model: &Model, cfg: &LlamaConfig) -> Result<(), LoadError> {
    if cfg.flash_attn == FlashAttention::Off {
        return Ok(());
    }
    let arch = model.meta_str("general.architecture").unwrap_or_default();
    let fallback = model.n_embd() / model.n_head().max(1);
    let dim = |key: &str| {
        model.meta_str(&format!("{arch}.attention.{key}")).and_then(|v| v.parse::<u32>().ok()).unwrap_or(fallback)
    };
    for (which, ty, head) in [("K", cfg.cache_type_k, dim("key_length")), ("V", cfg.cache_type_v, dim("value_length"))]
    {
        if ty.is_quantized() && head % 32 != 0 {
            return Err(LoadError::Config(format!(
                "a {} {which} cache needs heads of a multiple of 32 values with flash attention; {} has {head} (use f16{})",
                ty.name(),
                model.path().display(),
                if which == "K" { ", or flash_attn off" } else { "" }
            )));
        }
    }
    Ok(())
}

/// The most earlier actions a policy keeps as drafts ([`LlamaConfig::action_drafts`]).
pub const MAX_ACTION_DRAFTS: usize = 256;

/// The number of physical cores (hyper-threads counted once), at least 1.
pub fn physical_cores() -> u32 {
    let logical = std::thread::available_parallelism().map(|n| n.get() as u32).unwrap_or(1);
    let Ok(info) = std::fs::read_to_string("/proc/cpuinfo") else { return logical };
    let mut cores = std::collections::BTreeSet::new();
    let (mut phys, mut core) = (None, None);
    for line in info.lines().chain(std::iter::once("")) {
        if line.trim().is_empty() {
            if let (Some(p), Some(c)) = (phys.take(), core.take()) {
                cores.insert((p, c));
            }
            continue;
        }
        let mut kv = line.splitn(2, ':');
        let (k, v) = (kv.next().unwrap_or("").trim(), kv.next().unwrap_or("").trim());
        match k {
            "physical id" => phys = v.parse::<u32>().ok(),
            "core id" => core = v.parse::<u32>().ok(),
            _ => {}
        }
    }
    // Containers may see fewer CPUs than the package has cores.
    let n = if cores.is_empty() { logical } else { (cores.len() as u32).min(logical) };
    n.max(1)
}
