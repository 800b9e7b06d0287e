//! The bare loop `aerodpo-fly bench` measures the runtime against: the minimal
//! llama-cpp-2 `mtmd` loop a user would write by hand, on the policy's files
//! and settings. It is bench code, not flight code: it uses llama-cpp-2's safe
//! API as is, its context borrowing its own model.

use crate::llama::{CacheType, FlashAttention, LlamaPolicy};
use crate::policy::Observation;
use llama_cpp_2::context::params::{KvCacheType, LlamaContextParams};
use llama_cpp_2::context::LlamaContext;
use llama_cpp_2::llama_batch::LlamaBatch;
use llama_cpp_2::model::params::LlamaModelParams;
use llama_cpp_2::model::{LlamaLoraAdapter, LlamaModel};
use llama_cpp_2::mtmd::{MtmdBitmap, MtmdContext, MtmdContextParams, MtmdInputText};
use llama_cpp_2::sampling::LlamaSampler;
use llama_cpp_2::token::LlamaToken;
use serde::Serialize;
use std::ffi::CString;
use std::num::NonZeroU32;
use std::time::Instant;

/// Timings of one pass of the bare loop.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct BareTimings {
    /// Tokenization and image preprocessing, ms.
    pub tokenize_ms: f64,
    /// Image encode + prompt evaluation, ms.
    pub eval_ms: f64,
    /// Generation, ms.
    pub decode_ms: f64,
    /// Everything, ms.
    pub total_ms: f64,
    /// Plain greedy over the whole vocabulary (no grammar) picked exactly the
    /// given tokens, then end of generation: the runtime's decision is the
    /// model's unconstrained greedy answer.
    pub greedy_agrees: bool,
}

/// Why the bare loop failed.
#[derive(Debug, thiserror::Error)]
#[error("bare loop: {0}")]
pub struct BareError(String);

fn err(e: impl std::fmt::Display) -> BareError {
    BareError(e.to_string())
}

/// The bare loop's own llama-cpp-2 model (the file is mapped, so its weights
/// are shared with the policy's) and adapter.
pub struct BareModel {
    adapters: Vec<(LlamaLoraAdapter, f32)>,
    model: LlamaModel,
    settings: Settings,
}

#[derive(Debug, Clone)]
struct Settings {
    n_ctx: u32,
    n_batch: u32,
    threads: (u32, u32),
    gpu_layers: u32,
    flash_attn: FlashAttention,
    cache: (CacheType, CacheType),
    mmproj: std::path::PathBuf,
    fit: (aerodpo_core::ImageFit, u32),
}

fn kv(t: CacheType) -> KvCacheType {
    match t {
        CacheType::F32 => KvCacheType::F32,
        CacheType::F16 => KvCacheType::F16,
        CacheType::Bf16 => KvCacheType::BF16,
        CacheType::Q8_0 => KvCacheType::Q8_0,
        CacheType::Q5_1 => KvCacheType::Q5_1,
        CacheType::Q5_0 => KvCacheType::Q5_0,
        CacheType::Q4_1 => KvCacheType::Q4_1,
        CacheType::Q4_0 => KvCacheType::Q4_0,
        CacheType::Iq4Nl => KvCacheType::IQ4_NL,
    }
}

impl BareModel {
    /// Loads `policy`'s files with its settings.
    pub fn load(policy: &LlamaPolicy) -> Result<Self, BareError> {
        let files = policy.files();
        if files.adapters.len() > 1 {
            return Err(err(format!(
                "llama-cpp-2 applies one adapter per context and {} holds {}",
                files.dir.display(),
                files.adapters.len()
            )));
        }
        let c = policy.config();
        let backend = crate::infer::backend().map_err(err)?;
        let mp = LlamaModelParams::default().with_n_gpu_layers(c.n_gpu_layers).with_use_mmap(true);
        let mut model = LlamaModel::load_from_file(backend, &files.model, &mp).map_err(err)?;
        let mut adapters = Vec::new();
        for a in &files.adapters {
            adapters.push((model.lora_adapter_init(&a.path).map_err(err)?, a.scale));
        }
        let settings = Settings {
            n_ctx: policy.n_ctx(),
            n_batch: c.n_batch,
            threads: policy.threads(),
            gpu_layers: c.n_gpu_layers,
            flash_attn: c.flash_attn,
            cache: (c.cache_type_k, c.cache_type_v),
            mmproj: files.mmproj.clone(),
            fit: (policy.summary().image_fit, policy.summary().image_size),
        };
        Ok(BareModel { adapters, model, settings })
    }

    /// A context, projector and batch on the model.
    pub fn open(&mut self) -> Result<BareLoop<'_>, BareError> {
        let s = &self.settings;
        let backend = crate::infer::backend().map_err(err)?;
        let cp = LlamaContextParams::default()
            .with_n_ctx(NonZeroU32::new(s.n_ctx))
            .with_n_batch(s.n_batch)
            .with_n_ubatch(s.n_batch)
            .with_n_threads(s.threads.0 as i32)
            .with_n_threads_batch(s.threads.1 as i32)
            .with_flash_attention_policy(s.flash_attn.llama())
            .with_type_k(kv(s.cache.0))
            .with_type_v(kv(s.cache.1));
        let mut ctx = self.model.new_context(backend, cp).map_err(err)?;
        for (a, scale) in &mut self.adapters {
            ctx.lora_adapter_set(a, *scale).map_err(err)?;
        }
        let mtp = MtmdContextParams {
            use_gpu: s.gpu_layers > 0,
            print_timings: false,
            n_threads: s.threads.1 as i32,
            media_marker: CString::new(crate::infer::image_marker()).map_err(err)?,
            image_min_tokens: -1,
            image_max_tokens: -1,
        };
        let path = s.mmproj.to_str().ok_or_else(|| err(format!("{:?} is not UTF-8", s.mmproj)))?;
        let mtmd = MtmdContext::init_from_file(path, &self.model, &mtp).map_err(err)?;
        Ok(BareLoop { mtmd, ctx, batch: LlamaBatch::new(s.n_batch as usize, 1), model: &self.model, settings: s })
    }
}

/// llama-cpp-2's own context, projector and batch on a [`BareModel`].
pub struct BareLoop<'m> {
    mtmd: MtmdContext,
    ctx: LlamaContext<'m>,
    batch: LlamaBatch<'m>,
    model: &'m LlamaModel,
    settings: &'m Settings,
}

impl BareLoop<'_> {
    /// The given prompt text and observation: one `tokenize` + `eval_chunks`,
    /// then plain greedy sampling without grammar, feeding `tokens` (the
    /// runtime's action tokens, so both do the same work) one decoder call
    /// each, and a last greedy sample where generation would end. Also reports
    /// whether its greedy picks were those tokens.
    pub fn run(&mut self, prompt: &str, obs: &Observation<'_>, tokens: &[i32]) -> Result<BareTimings, BareError> {
        let (fit, size) = self.settings.fit;
        let t0 = Instant::now();
        let img = fit.apply(obs.rgb(), obs.width(), obs.height(), size).map_err(err)?;
        let bitmap = MtmdBitmap::from_image_data(img.width, img.height, &img.rgb).map_err(err)?;
        let chunks = self
            .mtmd
            .tokenize(MtmdInputText { text: prompt.to_string(), add_special: true, parse_special: true }, &[&bitmap])
            .map_err(err)?;
        let t1 = Instant::now();
        self.ctx.clear_kv_cache();
        let n_past =
            chunks.eval_chunks(&mut self.mtmd, &mut self.ctx, 0, 0, self.settings.n_batch as i32, true).map_err(err)?;
        let t2 = Instant::now();
        let mut greedy = LlamaSampler::greedy();
        let mut agrees = true;
        for (i, &t) in tokens.iter().enumerate() {
            agrees &= greedy.sample(&self.ctx, -1) == LlamaToken(t);
            self.batch.clear();
            self.batch.add(LlamaToken(t), n_past + i as i32, &[0], true).map_err(err)?;
            self.ctx.decode(&mut self.batch).map_err(err)?;
        }
        let last = greedy.sample(&self.ctx, -1);
        let t3 = Instant::now();
        agrees &= self.model.vocab().is_eog(last);
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        Ok(BareTimings {
            tokenize_ms: ms(t0, t1),
            eval_ms: ms(t1, t2),
            decode_ms: ms(t2, t3),
            total_ms: ms(t0, t3),
            greedy_agrees: agrees,
        })
    }
}
