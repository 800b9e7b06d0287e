//! [`LlamaPolicy`]: the GGUF policy through llama.cpp (`llama-cpp-2` with `mtmd`).
//!
//! One decision: apply the GGUF's chat template to the user turn (image first),
//! tokenize it with the mmproj's tokenizer, evaluate the image and the text, and
//! greedily decode under the action grammar. Two decoding paths give the same
//! decision:
//!
//! * [`DecodeMode::Plain`] — the whole prompt every step, llama.cpp's grammar
//!   sampler (`ACTION_GBNF`) chained with greedy, one token per decoder call,
//!   until end of generation.
//! * [`DecodeMode::Fast`] — the constant prompt head (everything before the image)
//!   stays in the KV cache across steps; the action automaton of
//!   [`crate::action_tokens`] chooses among the canonical action tokens, takes
//!   forced tokens (separators, the end after ` LAND`) without looking at logits
//!   (decoded with the chosen token in one batch where that is cheaper, see
//!   [`LlamaConfig::batch_forced`]); generation stops as soon as the text is final.
//!   Where an earlier action starts like the one being generated, the rest of it
//!   is decoded as a draft in one call and the prefix that greedy decoding
//!   confirms is kept ([`LlamaConfig::action_drafts`], [`DraftBook`]).

use crate::action_tokens::{ActionText, ActionVocab, DraftBook, Next};
use crate::engine::{Chunks, Engine, EngineError, EngineParams};
use crate::model_dir::{ModelDirError, ModelFiles, ModelSummary};
use crate::policy::{Observation, Policy, PolicyOutput, StageTimings};
use aerodpo_core::grammar::{ACTION_GBNF, ACTION_GBNF_ROOT};
use aerodpo_core::{Decision, ParseError, PromptError};
use llama_cpp_2::context::params::{KvCacheType, LlamaContextParams};
use llama_cpp_2::context::LlamaContext;
use llama_cpp_2::llama_backend::LlamaBackend;
use llama_cpp_2::llama_batch::LlamaBatch;
use llama_cpp_2::model::params::LlamaModelParams;
use llama_cpp_2::model::{LlamaChatMessage, LlamaChatTemplate, LlamaLoraAdapter, LlamaModel};
use llama_cpp_2::mtmd::{mtmd_default_marker, MtmdBitmap, MtmdContext, MtmdContextParams, MtmdInputText};
use llama_cpp_2::sampling::LlamaSampler;
use llama_cpp_2::token::data::LlamaTokenData;
use llama_cpp_2::token::data_array::LlamaTokenDataArray;
use llama_cpp_2::token::logit_bias::LlamaLogitBias;
use llama_cpp_2::token::LlamaToken;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::ffi::CString;
use std::num::NonZeroU32;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Instant;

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

/// Flash attention in the decoder (llama.cpp's `--flash-attn`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum FlashAttention {
    /// llama.cpp decides per backend (on where the backend has the kernel).
    #[default]
    Auto,
    /// Always (fails at load where the backend has no kernel).
    On,
    /// Never (a quantized V cache then cannot be used).
    Off,
}

impl FlashAttention {
    fn llama(self) -> i32 {
        match self {
            FlashAttention::Auto => -1,
            FlashAttention::Off => 0,
            FlashAttention::On => 1,
        }
    }
}

/// Element type of the decoder's KV cache (llama.cpp's `--cache-type-k/-v`).
/// Quantized caches shrink the cache (the deployment's 2B decoder: ~2× for
/// `q8_0`); the tiny model's cache is small either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum CacheType {
    /// 32-bit float.
    F32,
    /// 16-bit float (llama.cpp's default).
    #[default]
    F16,
    /// bfloat16.
    Bf16,
    /// 8-bit blocks.
    #[value(name = "q8_0")]
    Q8_0,
    /// 5-bit blocks with offset.
    #[value(name = "q5_1")]
    Q5_1,
    /// 5-bit blocks.
    #[value(name = "q5_0")]
    Q5_0,
    /// 4-bit blocks with offset.
    #[value(name = "q4_1")]
    Q4_1,
    /// 4-bit blocks.
    #[value(name = "q4_0")]
    Q4_0,
    /// 4-bit non-linear blocks.
    #[value(name = "iq4_nl")]
    Iq4Nl,
}

impl CacheType {
    /// Whether the type is a block-quantized one (a V cache of such a type needs flash attention).
    pub fn is_quantized(self) -> bool {
        !matches!(self, CacheType::F32 | CacheType::F16 | CacheType::Bf16)
    }

    /// The name llama.cpp's tools use (`q8_0`, …).
    pub fn name(self) -> &'static str {
        match self {
            CacheType::F32 => "f32",
            CacheType::F16 => "f16",
            CacheType::Bf16 => "bf16",
            CacheType::Q8_0 => "q8_0",
            CacheType::Q5_1 => "q5_1",
            CacheType::Q5_0 => "q5_0",
            CacheType::Q4_1 => "q4_1",
            CacheType::Q4_0 => "q4_0",
            CacheType::Iq4Nl => "iq4_nl",
        }
    }

    fn llama(self) -> KvCacheType {
        match self {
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
fn check_cache_types(model: &LlamaModel, cfg: &LlamaConfig, path: &Path) -> Result<(), LoadError> {
    if cfg.flash_attn == FlashAttention::Off {
        return Ok(());
    }
    let arch = model.meta_val_str("general.architecture").unwrap_or_default();
    let fallback = model.n_embd() as u32 / model.n_head().max(1);
    let dim = |key: &str| {
        model
            .meta_val_str(&format!("{arch}.attention.{key}"))
            .ok()
            .and_then(|v| v.parse::<u32>().ok())
            .unwrap_or(fallback)
    };
    for (which, ty, head) in [("K", cfg.cache_type_k, dim("key_length")), ("V", cfg.cache_type_v, dim("value_length"))]
    {
        if ty.is_quantized() && head % 32 != 0 {
            return Err(LoadError::Config(format!(
                "a {} {which} cache needs heads of a multiple of 32 values with flash attention; {} has {head} (use f16{})",
                ty.name(),
                path.display(),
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

/// Why a [`LlamaPolicy`] could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The model directory is incomplete or its files do not fit together.
    #[error(transparent)]
    ModelDir(#[from] ModelDirError),
    /// llama.cpp's backend could not be initialised.
    #[error("llama.cpp backend: {0}")]
    Backend(String),
    /// A setting is out of range.
    #[error("invalid setting: {0}")]
    Config(String),
    /// llama.cpp refused the text model.
    #[error("llama.cpp could not load the text model {path} (run with RUST_LOG=llama_cpp_2=info for its log)")]
    Model {
        /// The file.
        path: PathBuf,
    },
    /// llama.cpp refused a LoRA adapter.
    #[error(
        "llama.cpp could not load the LoRA adapter {path} for {model} (run with RUST_LOG=llama_cpp_2=info for its log)"
    )]
    Adapter {
        /// The adapter.
        path: PathBuf,
        /// The base.
        model: PathBuf,
    },
    /// The model has no chat template.
    #[error("{path} carries no tokenizer.chat_template")]
    NoChatTemplate {
        /// The model file.
        path: PathBuf,
    },
    /// llama.cpp could not create a context.
    #[error(
        "llama.cpp could not create a context of {n_ctx} tokens for {path} (flash attention {flash_attn:?}, KV cache {cache_k}/{cache_v}; run with RUST_LOG=llama_cpp_2=info for its log)"
    )]
    Context {
        /// The model.
        path: PathBuf,
        /// The requested context.
        n_ctx: u32,
        /// The flash-attention setting asked for.
        flash_attn: FlashAttention,
        /// The K cache type asked for.
        cache_k: &'static str,
        /// The V cache type asked for.
        cache_v: &'static str,
    },
    /// mtmd refused the projector.
    #[error("mtmd could not load the projector {mmproj} for {model} (run with RUST_LOG=llama_cpp_2=info for its log)")]
    Mmproj {
        /// The projector.
        mmproj: PathBuf,
        /// The model.
        model: PathBuf,
    },
    /// The projector has no vision encoder.
    #[error("{mmproj} has no vision encoder")]
    NoVision {
        /// The projector.
        mmproj: PathBuf,
    },
    /// The grammar could not be built against this vocabulary.
    #[error("the action grammar could not be built for {path}: {reason}")]
    Grammar {
        /// The model.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The vocabulary cannot spell an action.
    #[error("the vocabulary of {path} cannot spell action texts: {reason}")]
    Vocab {
        /// The model.
        path: PathBuf,
        /// What is missing.
        reason: String,
    },
}

/// Why one decision failed (the policy stays usable).
#[derive(Debug, thiserror::Error)]
pub enum DecideError {
    /// The user turn could not be put into the prompt.
    #[error("prompt: {0}")]
    Prompt(#[from] PromptError),
    /// The observation's pixels do not match its size.
    #[error("observation: {0}")]
    Observation(#[from] crate::policy::ObservationError),
    /// The observation image does not match what the model was configured for.
    #[error("observation image is {got_w}×{got_h} px but this policy expects {want_w}×{want_h}")]
    FrameSize {
        /// Width given.
        got_w: u32,
        /// Height given.
        got_h: u32,
        /// Width expected.
        want_w: u32,
        /// Height expected.
        want_h: u32,
    },
    /// The observation cannot be fitted into the projector's square input
    /// (`aerodpo.image_fit` of mmproj.gguf).
    #[error("observation image: {0}")]
    Fit(#[from] aerodpo_core::FitError),
    /// llama.cpp's chat template failed.
    #[error("chat template: {0}")]
    Template(String),
    /// mtmd could not tokenize the prompt or preprocess the image.
    #[error("mtmd tokenize: {0}")]
    Tokenize(String),
    /// The prompt does not fit in the context.
    #[error("the prompt needs {need} positions plus the action but the context holds {n_ctx}")]
    ContextFull {
        /// Positions needed.
        need: u32,
        /// Context size.
        n_ctx: u32,
    },
    /// Image encoding or prompt evaluation failed.
    #[error("prompt evaluation: {0}")]
    Eval(String),
    /// A decoder call failed.
    #[error("decode: {0}")]
    Decode(String),
    /// The grammar admitted nothing (a vocabulary defect).
    #[error("the action grammar admits no token after {text:?}")]
    Stuck {
        /// The text so far.
        text: String,
    },
    /// The generated text is not an action (cannot happen under the grammar; kept as a guard).
    #[error("generated {text:?}, which is not an action: {source}")]
    Parse {
        /// The text.
        text: String,
        /// The parser's reason.
        source: ParseError,
    },
}

static BACKEND: OnceLock<Result<LlamaBackend, String>> = OnceLock::new();

/// The process-wide llama.cpp backend (initialised once; llama.cpp's log goes to `tracing`).
pub fn backend() -> Result<&'static LlamaBackend, LoadError> {
    BACKEND
        .get_or_init(|| {
            llama_cpp_2::send_logs_to_tracing(llama_cpp_2::LogOptions::default());
            LlamaBackend::init().map_err(|e| e.to_string())
        })
        .as_ref()
        .map_err(|e| LoadError::Backend(e.clone()))
}

/// The cached prompt head (everything before the image) and its KV length.
#[derive(Debug)]
struct Prefix {
    text: String,
    n_pos: i32,
}

/// The llama.cpp policy. See the module docs.
pub struct LlamaPolicy {
    // Field order is drop order: everything that points into `model` goes first.
    plain_sampler: LlamaSampler,
    /// llama-cpp-2's own context and projector for [`LlamaPolicy::bare_reference`] (made on first use).
    bare: Option<Box<BareLoop>>,
    engine: Engine,
    model: Box<LlamaModel>,
    files: ModelFiles,
    summary: ModelSummary,
    template: LlamaChatTemplate,
    marker: String,
    vocab: ActionVocab,
    bias: BTreeMap<i32, f32>,
    prefix: Option<Prefix>,
    prefix_ok: Option<bool>,
    expect_size: Option<(u32, u32)>,
    n_ctx: u32,
    n_batch: u32,
    n_threads: u32,
    n_threads_batch: u32,
    mode: DecodeMode,
    batch_forced: bool,
    last_tokens: Vec<LlamaToken>,
    /// Earlier actions (fast path drafts).
    drafts: DraftBook<LlamaToken>,
    /// Whether the text after the image tokenizes apart from it (checked once).
    rest_ok: Option<bool>,
    /// The text after the image and its tokens (changes only with the turn).
    rest: (String, Vec<LlamaToken>),
    prompt: String,
    /// The plain path's candidate buffer (reused: no allocation per token).
    candidates: Vec<LlamaTokenData>,
    /// The tokenized prompt head and its text (constant across steps: tokenized once).
    head_chunks: Option<(String, Chunks)>,
    /// Token ids and logits flags of the next decoder call (reused).
    ids: Vec<i32>,
    flags: Vec<bool>,
    n_vocab: usize,
    /// The settings the policy was loaded with (for the bare loop's context).
    cfg: LlamaConfig,
    /// The chat template as text around the user turn (see `template_frame`).
    frame: Option<(String, String)>,
}

// SAFETY: every llama.cpp object here is owned by the policy and used only
// through `&mut self`; the engine, `LlamaContext`, `MtmdContext`, `LlamaModel`
// and the sampler are not tied to a thread (the sampler is a plain heap object).
unsafe impl Send for LlamaPolicy {}

impl std::fmt::Debug for LlamaPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LlamaPolicy")
            .field("dir", &self.files.dir)
            .field("summary", &self.summary)
            .field("mode", &self.mode)
            .finish_non_exhaustive()
    }
}

/// Largest number of tokens an action can take (one byte per token, plus end of generation).
const MAX_ACTION_TOKENS: usize = aerodpo_core::action::MAX_ACTION_TEXT_LEN + 1;

impl LlamaPolicy {
    /// Loads the model directory `dir` (see [`crate::model_dir`]).
    pub fn load(dir: &Path, cfg: &LlamaConfig) -> Result<Self, LoadError> {
        let files = ModelFiles::discover(dir, &cfg.adapter_scales)?;
        Self::load_files(files, cfg)
    }

    /// Loads already discovered files.
    pub fn load_files(files: ModelFiles, cfg: &LlamaConfig) -> Result<Self, LoadError> {
        if cfg.n_ctx < 64 || cfg.n_batch == 0 {
            return Err(LoadError::Config(format!("n_ctx {} must be ≥ 64 and n_batch ≥ 1", cfg.n_ctx)));
        }
        if cfg.cache_type_v.is_quantized() && cfg.flash_attn == FlashAttention::Off {
            return Err(LoadError::Config(format!(
                "a {} V cache needs flash attention (flash_attn auto or on, or an f16 V cache)",
                cfg.cache_type_v.name()
            )));
        }
        if cfg.action_drafts > MAX_ACTION_DRAFTS {
            return Err(LoadError::Config(format!(
                "action_drafts {} is more than {MAX_ACTION_DRAFTS}",
                cfg.action_drafts
            )));
        }
        let summary = files.check()?;
        let backend = backend()?;
        let cores = physical_cores();
        let n_threads = cfg.n_threads.unwrap_or(cores).max(1);
        let n_threads_batch = cfg.n_threads_batch.unwrap_or(cores).max(1);
        let mp = LlamaModelParams::default().with_n_gpu_layers(cfg.n_gpu_layers).with_use_mmap(true);
        let model = Box::new(
            LlamaModel::load_from_file(backend, &files.model, &mp)
                .map_err(|_| LoadError::Model { path: files.model.clone() })?,
        );
        // SAFETY: the model lives in a Box that `LlamaPolicy` owns and never moves
        // out of or lends mutably again; every borrower (engine, sampler, bare
        // loop) is declared before `model` and therefore dropped before it.
        let model_ref: &'static LlamaModel = unsafe { &*(model.as_ref() as *const LlamaModel) };
        check_cache_types(model_ref, cfg, &files.model)?;
        let template =
            model_ref.chat_template(None).map_err(|_| LoadError::NoChatTemplate { path: files.model.clone() })?;
        // Never run past the trained context (the prompt is far shorter anyway).
        let n_train = model_ref.n_ctx_train();
        let n_ctx = if n_train > 0 { cfg.n_ctx.min(n_train) } else { cfg.n_ctx };
        let marker = mtmd_default_marker().to_string();
        let adapters: Vec<(PathBuf, f32)> = files.adapters.iter().map(|a| (a.path.clone(), a.scale)).collect();
        let params = EngineParams {
            n_ctx,
            n_batch: cfg.n_batch,
            n_threads: n_threads as i32,
            n_threads_batch: n_threads_batch as i32,
            flash_attn: cfg.flash_attn.llama(),
            type_k: cfg.cache_type_k.llama().into(),
            type_v: cfg.cache_type_v.llama().into(),
            use_gpu: cfg.n_gpu_layers > 0,
            merge_rows: cfg.merge_image_text,
        };
        let engine =
            Engine::new(model_ref, &files.model, &files.mmproj, &marker, &adapters, params).map_err(|e| match e {
                EngineError::Context => LoadError::Context {
                    path: files.model.clone(),
                    n_ctx,
                    flash_attn: cfg.flash_attn,
                    cache_k: cfg.cache_type_k.name(),
                    cache_v: cfg.cache_type_v.name(),
                },
                EngineError::Projector => {
                    LoadError::Mmproj { mmproj: files.mmproj.clone(), model: files.model.clone() }
                }
                EngineError::Adapter(path) => LoadError::Adapter { path, model: files.model.clone() },
                EngineError::SetAdapters => LoadError::Adapter {
                    path: adapters.first().map(|a| a.0.clone()).unwrap_or_default(),
                    model: files.model.clone(),
                },
                e @ (EngineError::ModelHandle | EngineError::Path(_)) => LoadError::Config(e.to_string()),
            })?;
        if !engine.supports_vision() {
            return Err(LoadError::NoVision { mmproj: files.mmproj.clone() });
        }
        let vocab_handle = model_ref.vocab();
        // Both paths choose among the canonical spellings of action texts only
        // (what the tokenizer gives them, so what the model was trained on).
        let vocab = ActionVocab::canonical(
            model_ref.tokens(true).map(|(t, piece)| (t.0, piece, vocab_handle.is_eog(t))),
            |text| vocab_handle.tokenize(text.as_bytes(), false, false).into_iter().map(|t| t.0).collect(),
        )
        .map_err(|e| LoadError::Vocab { path: files.model.clone(), reason: e.to_string() })?;
        let plain_sampler = build_plain_sampler(model_ref, &BTreeMap::new())
            .map_err(|reason| LoadError::Grammar { path: files.model.clone(), reason })?;
        let expect_size = files.card.as_ref().and_then(|c| c.mosaic).map(|[w, h]| (w, h));
        let frame = template_frame(model_ref, &template, &marker);
        if frame.is_none() {
            tracing::info!("the chat template transforms the user turn; it is applied every step");
        }
        Ok(LlamaPolicy {
            plain_sampler,
            bare: None,
            engine,
            n_vocab: model_ref.n_vocab().max(0) as usize,
            model,
            files,
            summary,
            template,
            marker,
            vocab,
            bias: BTreeMap::new(),
            prefix: None,
            prefix_ok: None,
            expect_size,
            n_ctx,
            n_batch: cfg.n_batch,
            n_threads,
            n_threads_batch,
            mode: cfg.mode,
            batch_forced: cfg.batch_forced.unwrap_or(cfg.n_gpu_layers > 0),
            last_tokens: Vec::with_capacity(MAX_ACTION_TOKENS),
            drafts: DraftBook::new(cfg.action_drafts),
            rest_ok: None,
            rest: (String::new(), Vec::new()),
            prompt: String::with_capacity(1024),
            candidates: Vec::new(),
            head_chunks: None,
            ids: Vec::with_capacity(cfg.n_batch as usize),
            flags: Vec::with_capacity(cfg.n_batch as usize),
            cfg: cfg.clone(),
            frame,
        })
    }

    /// Decides `n` times on a mid-grey `width × height` mosaic with `description`
    /// and the hint "straight ahead", so that the first real decision finds the
    /// weights paged in and llama.cpp's buffers allocated (a cold first decision
    /// takes several times a warm one); then forgets the actions it produced
    /// (no drafts from it). Returns each decision's total ms.
    pub fn warm_up(&mut self, n: usize, width: u32, height: u32, description: &str) -> Result<Vec<f64>, DecideError> {
        let turn = aerodpo_core::UserTurn::new(aerodpo_core::DirectionHint::StraightAhead, description)?;
        let rgb = vec![128u8; width as usize * height as usize * 3];
        let obs = Observation::new(&rgb, width, height, &turn)?;
        let mut ms = Vec::with_capacity(n);
        for _ in 0..n {
            ms.push(self.decide(&obs)?.timings.total_ms);
        }
        self.drafts.clear();
        Ok(ms)
    }

    /// The files loaded.
    pub fn files(&self) -> &ModelFiles {
        &self.files
    }
    /// What the header check found.
    pub fn summary(&self) -> &ModelSummary {
        &self.summary
    }
    /// The decoding path.
    pub fn mode(&self) -> DecodeMode {
        self.mode
    }
    /// Switches the decoding path (the KV prefix is dropped).
    pub fn set_mode(&mut self, mode: DecodeMode) {
        self.mode = mode;
        self.prefix = None;
    }
    /// Whether the fast path decodes forced tokens in one call with the chosen token.
    pub fn batch_forced(&self) -> bool {
        self.batch_forced
    }
    /// Whether the fast path decodes the image, the text after it and the draft
    /// in one decoder call (the text as input embeddings): where the decoder
    /// takes plain positions and causal attention over the image (and
    /// [`LlamaConfig::merge_image_text`] is on). Otherwise the image is one call
    /// and the text with the draft another.
    pub fn merges_text_with_image(&self) -> bool {
        self.engine.can_merge()
    }
    /// Threads used (decoder, batch).
    pub fn threads(&self) -> (u32, u32) {
        (self.n_threads, self.n_threads_batch)
    }
    /// Requires every observation to be `width × height` (e.g. the mosaic the model was trained on).
    pub fn set_expected_size(&mut self, size: Option<(u32, u32)>) {
        self.expect_size = size;
    }
    /// The tokens of the last action (end of generation excluded).
    pub fn last_tokens(&self) -> &[LlamaToken] {
        &self.last_tokens
    }
    /// The model (for tokenizing or inspecting the vocabulary).
    pub fn model(&self) -> &LlamaModel {
        &self.model
    }
    /// The piece of a token as the grammar sees it.
    pub fn piece(&self, t: LlamaToken) -> Vec<u8> {
        self.model.vocab().token_to_piece(t, true, None)
    }
    /// The tokens of the canonical spelling of action texts (the tokenizer's:
    /// digits, the space, ` LAND` as the vocabulary has it), end of generation excluded.
    pub fn action_token_ids(&self) -> Vec<LlamaToken> {
        self.model.tokens(true).filter(|(t, _)| self.vocab.piece(t.0).is_some()).map(|(t, _)| t).collect()
    }

    /// The tokens llama.cpp's action grammar admits after accepting `prefix`,
    /// over the whole vocabulary (end of generation included), ascending.
    pub fn grammar_allowed(&self, prefix: &[LlamaToken]) -> Result<Vec<LlamaToken>, LoadError> {
        // SAFETY (lifetime): the sampler is dropped at the end of this call, before the model.
        let model_ref: &'static LlamaModel = unsafe { &*(self.model.as_ref() as *const LlamaModel) };
        let mut g = LlamaSampler::grammar(model_ref, ACTION_GBNF, ACTION_GBNF_ROOT)
            .map_err(|e| LoadError::Grammar { path: self.files.model.clone(), reason: e.to_string() })?;
        for &t in prefix {
            g.accept(t);
        }
        let data = (0..self.model.n_vocab()).map(|i| LlamaTokenData::new(LlamaToken(i), 0.0, 0.0)).collect();
        let mut arr = LlamaTokenDataArray::new(data, false);
        arr.apply_sampler(&mut g);
        Ok(arr.data.iter().filter(|d| d.logit().is_finite()).map(|d| d.id()).collect())
    }

    /// The tokens the fast path's automaton admits after `text`, ascending (`None` if `text` is no action prefix).
    pub fn automaton_allowed(&self, text: &str) -> Option<Vec<LlamaToken>> {
        let mut t = ActionText::default();
        if !text.is_empty() && !t.push(text.as_bytes()) {
            return None;
        }
        Some(self.vocab.allowed_ids(&t).into_iter().map(LlamaToken).collect())
    }

    /// The canonical tokens that may start after `text` (end of generation
    /// included, whether or not the text is complete), ascending: what the plain
    /// path hands llama.cpp's grammar sampler. `None` if `text` is no action prefix.
    pub fn canonical_candidates(&self, text: &str) -> Option<Vec<LlamaToken>> {
        let mut t = ActionText::default();
        if !text.is_empty() && !t.push(text.as_bytes()) {
            return None;
        }
        Some(self.vocab.candidates(&t).map(LlamaToken).collect())
    }

    /// The canonical spelling of an action text (the tokens both paths produce
    /// for it), or `None` when the table does not spell it exactly one way.
    pub fn canonical_spelling(&self, text: &str) -> Option<Vec<LlamaToken>> {
        self.vocab.spell(text.as_bytes()).map(|v| v.into_iter().map(LlamaToken).collect())
    }

    /// Adds `bias` to the logits of the given tokens before every greedy choice
    /// (both paths). Used to steer a random-init model to varied actions in
    /// tests and benches; empty by default. Non-finite biases are rejected.
    pub fn set_logit_bias(&mut self, bias: &[(LlamaToken, f32)]) -> Result<(), LoadError> {
        let n_vocab = self.model.n_vocab();
        let mut m = BTreeMap::new();
        for &(t, b) in bias {
            if !b.is_finite() || t.0 < 0 || t.0 >= n_vocab {
                return Err(LoadError::Config(format!("logit bias {b} for token {} is not usable", t.0)));
            }
            m.insert(t.0, b);
        }
        // SAFETY (lifetime): see `load_files`; the sampler is dropped before the model.
        let model_ref: &'static LlamaModel = unsafe { &*(self.model.as_ref() as *const LlamaModel) };
        self.plain_sampler = build_plain_sampler(model_ref, &m)
            .map_err(|reason| LoadError::Grammar { path: self.files.model.clone(), reason })?;
        self.bias = m;
        Ok(())
    }

    /// The full prompt text of `obs` (chat template applied, image marker first).
    pub fn prompt_text(&self, obs: &Observation<'_>) -> Result<String, DecideError> {
        let content = obs.turn().with_image_marker(&self.marker)?;
        if let Some((before, after)) = &self.frame {
            let mut s = String::with_capacity(before.len() + content.len() + after.len());
            s.push_str(before);
            s.push_str(&content);
            s.push_str(after);
            return Ok(s);
        }
        apply_template(&self.model, &self.template, content)
    }

    /// The prompt of `obs` through llama.cpp's chat template every time (what
    /// [`LlamaPolicy::prompt_text`] gives; kept to check the template frame).
    pub fn prompt_text_templated(&self, obs: &Observation<'_>) -> Result<String, DecideError> {
        apply_template(&self.model, &self.template, obs.turn().with_image_marker(&self.marker)?)
    }

    /// Whether the prompt is assembled from the template's frame instead of calling the template each step.
    pub fn uses_template_frame(&self) -> bool {
        self.frame.is_some()
    }

    fn check_obs(&self, obs: &Observation<'_>) -> Result<(), DecideError> {
        if let Some((w, h)) = self.expect_size {
            if (obs.width(), obs.height()) != (w, h) {
                return Err(DecideError::FrameSize { got_w: obs.width(), got_h: obs.height(), want_w: w, want_h: h });
            }
        }
        Ok(())
    }

    /// The observation's image as the projector takes it: the mosaic itself, or
    /// the stretched square when mmproj.gguf says `aerodpo.image_fit = "stretch"`.
    fn fitted<'a>(&self, obs: &Observation<'a>) -> Result<aerodpo_core::Fitted<'a>, DecideError> {
        Ok(self.summary.image_fit.apply(obs.rgb(), obs.width(), obs.height(), self.summary.image_size)?)
    }

    fn tokenize(&self, text: &str, add_special: bool, image: Option<Image<'_>>) -> Result<Chunks, DecideError> {
        self.engine.tokenize(text, add_special, image).map_err(DecideError::Tokenize)
    }

    /// Evaluates `chunks` from `n_past`; returns the new position and (encode, prefill) ms.
    fn eval(&mut self, chunks: &Chunks, n_past: i32, logits: bool) -> Result<(i32, f64, f64), DecideError> {
        let need = n_past as u32 + chunks.total_positions() as u32 + MAX_ACTION_TOKENS as u32;
        if need > self.n_ctx {
            return Err(DecideError::ContextFull { need, n_ctx: self.n_ctx });
        }
        let before = self.engine.decoder_ms();
        let t0 = Instant::now();
        let n = self.engine.eval_chunks(chunks, n_past, logits).map_err(DecideError::Eval)?;
        let after = self.engine.decoder_ms();
        let wall = t0.elapsed().as_secs_f64() * 1e3;
        // llama.cpp times its own decoder calls; the rest of the evaluation is the
        // vision encoder (plus negligible glue).
        let dec = after - before;
        let prefill = dec.clamp(0.0, wall);
        Ok((n, wall - prefill, prefill))
    }

    fn decode_one(&mut self, tokens: &[LlamaToken], n_past: i32) -> Result<(), DecideError> {
        self.ids.clear();
        self.ids.extend(tokens.iter().map(|t| t.0));
        let last = tokens.len().saturating_sub(1);
        self.engine.decode_tokens(&self.ids, n_past, |i| i == last).map_err(DecideError::Decode)
    }

    /// `tokens` then `draft` from position `start` in one decoder call, with
    /// logits for the last of `tokens` and for every draft token after which the
    /// grammar leaves a choice (`text` is the action text the draft continues; a
    /// row before a forced token or after the final one is never read). With
    /// `lead` > 0 the call starts with that many embedding rows pending in the
    /// engine (the image's) and takes `tokens` and `draft` as their input
    /// embeddings after them.
    fn decode_drafted(
        &mut self,
        lead: usize,
        tokens: &[LlamaToken],
        draft: &[LlamaToken],
        text: &ActionText,
        start: i32,
    ) -> Result<(), DecideError> {
        self.ids.clear();
        self.ids.extend(tokens.iter().chain(draft).map(|t| t.0));
        self.flags.clear();
        self.flags.resize(lead + tokens.len(), false);
        if let Some(f) = self.flags.last_mut() {
            *f = true;
        }
        let mut t = *text;
        for &d in draft {
            let ok = self.vocab.piece(d.0).is_some_and(|p| t.push(p));
            self.flags.push(!ok || self.vocab.next(&t) == Next::Choose);
        }
        let flags = &self.flags;
        if lead == 0 {
            self.engine.decode_tokens(&self.ids, start, |i| flags[i]).map_err(DecideError::Decode)
        } else {
            self.engine.push_token_rows(&self.ids).map_err(DecideError::Eval)?;
            self.engine.decode_rows(start, |i| flags[i]).map_err(DecideError::Eval)
        }
    }

    /// The greedy choice under the grammar from the logits of batch row `row`.
    fn choose(&self, text: &ActionText, row: i32) -> Result<i32, DecideError> {
        let logits = self.engine.logits(row, self.n_vocab).map_err(DecideError::Decode)?;
        let bias = &self.bias;
        self.vocab
            .choose(text, logits, |id| bias.get(&id).copied().unwrap_or(0.0))
            .ok_or_else(|| DecideError::Stuck { text: text.as_str().to_string() })
    }

    fn finish(&self, text: &str) -> Result<Decision, DecideError> {
        Decision::parse(text).map_err(|source| DecideError::Parse { text: text.to_string(), source })
    }

    /// The tokenized prompt head (the constant template text before the image),
    /// taken out of the cache or tokenized when the head changed. Put it back
    /// with [`LlamaPolicy::keep_head`].
    fn take_head(&mut self, head: &str) -> Result<(String, Chunks), DecideError> {
        match self.head_chunks.take() {
            Some((text, chunks)) if text == head => Ok((text, chunks)),
            _ => Ok((head.to_string(), self.tokenize(head, true, None)?)),
        }
    }

    fn keep_head(&mut self, head: (String, Chunks)) {
        self.head_chunks = Some(head);
    }

    fn decide_plain(&mut self, obs: &Observation<'_>) -> Result<PolicyOutput, DecideError> {
        let t0 = Instant::now();
        self.prompt = self.prompt_text(obs)?;
        let img = self.fitted(obs)?;
        let bitmap: Image<'_> = (&img.rgb, img.width, img.height);
        // The head (template text before the image) is evaluated as its own call
        // so that llama.cpp's decode timer stops before the vision encoder runs;
        // the tokens are the same as the whole prompt's (checked once). The whole
        // prompt is evaluated every step; only the head's tokenization is kept.
        let full = std::mem::take(&mut self.prompt);
        let cut = full.find(&self.marker);
        if let (None, Some(c)) = (self.prefix_ok, cut) {
            self.prefix_ok = Some(self.split_is_exact(&full, &full[..c], &full[c..], bitmap)?);
        }
        enum Prompt {
            Split((String, Chunks), Chunks),
            Whole(Chunks),
        }
        let chunks = match cut {
            Some(c) if c > 0 && self.prefix_ok == Some(true) => {
                Prompt::Split(self.take_head(&full[..c])?, self.tokenize(&full[c..], false, Some(bitmap))?)
            }
            _ => Prompt::Whole(self.tokenize(&full, true, Some(bitmap))?),
        };
        self.prompt = full;
        let tokenize_ms = t0.elapsed().as_secs_f64() * 1e3;
        self.engine.clear();
        self.prefix = None;
        let (mut n_past, encode_ms, prefill_ms, n_prompt) = match chunks {
            Prompt::Split(h, rest) => {
                let r0 = self.eval(&h.1, 0, false);
                self.keep_head(h);
                let (n0, e0, p0) = r0?;
                let (n1, e1, p1) = self.eval(&rest, n0, true)?;
                (n1, e0 + e1, p0 + p1, n1)
            }
            Prompt::Whole(w) => {
                let (n, e, p) = self.eval(&w, 0, true)?;
                (n, e, p, n)
            }
        };
        let t1 = Instant::now();
        self.plain_sampler.reset();
        self.last_tokens.clear();
        let mut text = ActionText::default();
        let mut calls = 0u32;
        let mut cand = std::mem::take(&mut self.candidates);
        loop {
            // llama.cpp's logit-bias, grammar and greedy samplers, applied to the
            // canonical action tokens that may start here (plus end of
            // generation): the grammar decides which of them the text admits.
            // Every other token is either rejected by the grammar anyway or a
            // non-canonical spelling (see `grammar_allowed` and its test), so no
            // walk over the whole vocabulary per token.
            let logits = match self.engine.logits(-1, self.n_vocab) {
                Ok(l) => l,
                Err(e) => {
                    self.candidates = cand;
                    return Err(DecideError::Decode(e));
                }
            };
            cand.clear();
            cand.extend(
                self.vocab
                    .candidates(&text)
                    .filter_map(|id| logits.get(id as usize).map(|&l| LlamaTokenData::new(LlamaToken(id), l, 0.0))),
            );
            let mut arr = LlamaTokenDataArray::new(cand, false);
            arr.apply_sampler(&mut self.plain_sampler);
            let chosen =
                arr.selected_token().filter(|t| arr.data.iter().any(|d| d.id() == *t && d.logit().is_finite()));
            cand = arr.data;
            let Some(tok) = chosen else {
                self.candidates = cand;
                return Err(DecideError::Stuck { text: text.as_str().to_string() });
            };
            self.plain_sampler.accept(tok);
            if self.vocab.is_eog(tok.0) {
                break;
            }
            let piece = self.vocab.piece(tok.0).unwrap_or_default();
            if !text.push(piece) || self.last_tokens.len() >= MAX_ACTION_TOKENS {
                let mut s = text.as_str().to_string();
                s.push_str(&String::from_utf8_lossy(piece));
                self.candidates = cand;
                return Err(DecideError::Stuck { text: s });
            }
            self.last_tokens.push(tok);
            if let Err(e) = self.decode_one(&[tok], n_past) {
                self.candidates = cand;
                return Err(e);
            }
            n_past += 1;
            calls += 1;
        }
        self.candidates = cand;
        let decision = self.finish(text.as_str())?;
        let decode_ms = t1.elapsed().as_secs_f64() * 1e3;
        Ok(PolicyOutput {
            decision,
            timings: StageTimings {
                tokenize_ms,
                encode_ms,
                prefill_ms,
                decode_ms,
                total_ms: t0.elapsed().as_secs_f64() * 1e3,
            },
            prompt_tokens: n_prompt as u32,
            reused_tokens: 0,
            generated_tokens: self.last_tokens.len() as u32,
            decode_calls: calls,
            drafted_tokens: 0,
            accepted_draft_tokens: 0,
        })
    }

    /// Checks once that tokenizing the head and the rest separately gives the
    /// same tokens as tokenizing the whole prompt (true for every template that
    /// puts the image after a special token or a newline; checked, not assumed).
    fn split_is_exact(&self, full: &str, head: &str, tail: &str, bitmap: Image<'_>) -> Result<bool, DecideError> {
        let whole = self.tokenize(full, true, Some(bitmap))?;
        let h = self.tokenize(head, true, None)?;
        let t = self.tokenize(tail, false, Some(bitmap))?;
        let mut joined = flat_chunks(&h);
        join_chunks(&mut joined, flat_chunks(&t));
        Ok(joined == flat_chunks(&whole) && h.len() == 1)
    }

    /// Whether `tail` (the image marker, then `rest`) tokenizes as the marker
    /// alone followed by `rest` tokenized as plain text.
    fn rest_split_is_exact(&self, tail: &str, rest: &str, bitmap: Image<'_>) -> Result<bool, DecideError> {
        let whole = self.tokenize(tail, false, Some(bitmap))?;
        let image = self.tokenize(&self.marker, false, Some(bitmap))?;
        let r = self.model.vocab().tokenize(rest.as_bytes(), false, true);
        let mut joined = flat_chunks(&image);
        join_chunks(&mut joined, vec![(true, r.iter().map(|t| t.0).collect(), r.len())]);
        Ok(!r.is_empty() && joined == flat_chunks(&whole))
    }

    /// Walks `draft` the way greedy decoding under the grammar goes: the choice
    /// before the draft's first token is read from batch row `row`, each later
    /// one from the row of the draft token before it. Appends the tokens it
    /// keeps to `text` and `last_tokens`; returns how many it kept and the token
    /// that comes next (`None` when the text is final).
    fn walk_draft(
        &mut self,
        text: &mut ActionText,
        draft: &[LlamaToken],
        mut row: i32,
    ) -> Result<(usize, Option<i32>), DecideError> {
        let mut k = 0;
        loop {
            let want = match self.vocab.next(text) {
                Next::Done => return Ok((k, None)),
                Next::Forced(f) => f,
                Next::Choose => self.choose(text, row)?,
                Next::Stuck => return Err(DecideError::Stuck { text: text.as_str().to_string() }),
            };
            if k == draft.len() || want != draft[k].0 {
                return Ok((k, Some(want)));
            }
            if !self.vocab.piece(want).is_some_and(|p| text.push(p)) {
                return Err(DecideError::Stuck { text: text.as_str().to_string() });
            }
            self.last_tokens.push(draft[k]);
            k += 1;
            row += 1;
        }
    }

    /// Decodes `tokens` (the end of the prompt, or action tokens already in
    /// `text`) and after them, in the same call, the draft that continues
    /// `last_tokens` under instruction `key` (as much as the call holds); walks
    /// the draft ([`LlamaPolicy::walk_draft`]) and drops its rejected rest from
    /// the cache. With `lead` > 0 the call starts with that many embedding rows
    /// already in the engine (the image) and takes the tokens as rows after
    /// them. The call's first entry is at position `start`. Returns (draft
    /// tokens decoded, kept, the token that comes next).
    fn decode_with_draft(
        &mut self,
        key: u64,
        tokens: &[LlamaToken],
        text: &mut ActionText,
        start: i32,
        lead: usize,
    ) -> Result<(usize, usize, Option<i32>), DecideError> {
        let mut draft = [LlamaToken(0); MAX_ACTION_TOKENS];
        let cont = self.drafts.continuation(key, &self.last_tokens);
        // (The context takes at most `n_batch` entries per call.)
        let room = (self.n_batch as usize).saturating_sub(lead + tokens.len());
        let nd = cont.len().min(MAX_ACTION_TOKENS).min(room);
        draft[..nd].copy_from_slice(&cont[..nd]);
        self.decode_drafted(lead, tokens, &draft[..nd], text, start)?;
        let (k, next) = self.walk_draft(text, &draft[..nd], (lead + tokens.len()) as i32 - 1)?;
        if k < nd {
            // The cache holds the rejected rest of the draft.
            let from = start + (lead + tokens.len() + k) as i32;
            self.engine.forget_from(from).map_err(DecideError::Decode)?;
        }
        Ok((nd, k, next))
    }

    fn decide_fast(&mut self, obs: &Observation<'_>) -> Result<PolicyOutput, DecideError> {
        let t0 = Instant::now();
        let full = self.prompt_text(obs)?;
        let Some(cut) = full.find(&self.marker) else {
            return Err(DecideError::Template("the chat template dropped the image marker".into()));
        };
        let img = self.fitted(obs)?;
        let bitmap: Image<'_> = (&img.rgb, img.width, img.height);
        let (head, tail) = full.split_at(cut);
        if self.prefix_ok.is_none() {
            self.prefix_ok = Some(self.split_is_exact(&full, head, tail, bitmap)?);
            if self.prefix_ok == Some(false) {
                tracing::warn!("prompt head does not tokenize apart from the image; KV prefix reuse disabled");
            }
        }
        let reuse = self.prefix_ok == Some(true) && !head.is_empty();
        // Drafts are looked up by the instruction: the text after the image.
        let key = {
            use std::hash::{Hash, Hasher};
            let mut h = std::collections::hash_map::DefaultHasher::new();
            tail.hash(&mut h);
            h.finish()
        };
        // With the head reused, the text after the image can go through the
        // decoder in one call with a draft of the action after it.
        let rest_text = &tail[self.marker.len()..];
        if reuse && self.rest_ok.is_none() {
            self.rest_ok = Some(self.rest_split_is_exact(tail, rest_text, bitmap)?);
        }
        let mut rest = std::mem::take(&mut self.rest);
        if reuse && self.rest_ok == Some(true) && rest.0 != rest_text {
            rest.0.clear();
            rest.0.push_str(rest_text);
            rest.1 = self.model.vocab().tokenize(rest_text.as_bytes(), false, true);
        }
        // (One call takes at most `n_batch` tokens; a longer text goes the usual way.)
        let merge = reuse && self.rest_ok == Some(true) && rest.1.len() < self.n_batch as usize;
        let (chunks, mut tokenize_ms, mut prefill_ms, mut encode_ms, start, reused);
        if reuse {
            let head_chunks = if self.prefix.as_ref().is_some_and(|p| p.text == head) {
                None
            } else {
                Some(self.tokenize(head, true, None)?)
            };
            chunks = self.tokenize(if merge { &self.marker } else { tail }, false, Some(bitmap))?;
            tokenize_ms = t0.elapsed().as_secs_f64() * 1e3;
            prefill_ms = 0.0;
            encode_ms = 0.0;
            if let Some(hc) = head_chunks {
                self.engine.clear();
                self.prefix = None;
                let (n, e, p) = self.eval(&hc, 0, false)?;
                encode_ms += e;
                prefill_ms += p;
                self.prefix = Some(Prefix { text: head.to_string(), n_pos: n });
                reused = 0;
            } else {
                reused = self.prefix.as_ref().map_or(0, |p| p.n_pos as u32);
            }
            start = self.prefix.as_ref().map_or(0, |p| p.n_pos);
            // Drop everything after the head (the previous step's image, text and action).
            self.engine.forget_from(start).map_err(DecideError::Eval)?;
        } else {
            chunks = self.tokenize(&full, true, Some(bitmap))?;
            tokenize_ms = t0.elapsed().as_secs_f64() * 1e3;
            prefill_ms = 0.0;
            encode_ms = 0.0;
            self.engine.clear();
            self.prefix = None;
            start = 0;
            reused = 0;
        }
        tokenize_ms = tokenize_ms.max(0.0);
        self.last_tokens.clear();
        let mut text = ActionText::default();
        let mut pending: [LlamaToken; MAX_ACTION_TOKENS] = [LlamaToken(0); MAX_ACTION_TOKENS];
        let (mut calls, mut drafted, mut accepted) = (0u32, 0u32, 0u32);
        let mut chosen: Option<i32> = None;
        let mut done = false;
        let mut prompt_positions = chunks.total_positions() as u32;
        let mut n_past;
        if merge {
            let need = start as u32 + prompt_positions + (rest.1.len() + MAX_ACTION_TOKENS) as u32;
            if need > self.n_ctx {
                return Err(DecideError::ContextFull { need, n_ctx: self.n_ctx });
            }
            // The image alone, as one chunk whose embeddings and the text after
            // them fit one call: then image, text and draft are one decoder call.
            let image = (chunks.len() == 1)
                .then(|| chunks.get(0))
                .flatten()
                .filter(|c| !c.is_text() && c.n_tokens() + rest.1.len() < self.n_batch as usize);
            // (Where the call after the image starts, and how many image rows it carries.)
            let (first, rows) = match image {
                Some(img) if self.engine.can_merge() => {
                    let t = Instant::now();
                    self.engine.clear_rows();
                    self.engine.encode_into_rows(img).map_err(DecideError::Eval)?;
                    encode_ms += t.elapsed().as_secs_f64() * 1e3;
                    (start, self.engine.pending_rows())
                }
                _ => {
                    let (np, e, p) = self.eval(&chunks, start, false)?;
                    encode_ms += e;
                    prefill_ms += p;
                    (np, 0)
                }
            };
            // The text after the image, then the newest earlier action as a draft
            // (with the image's rows when they are pending).
            let t = Instant::now();
            let (nd, k, next) = self.decode_with_draft(key, &rest.1, &mut text, first, rows)?;
            n_past = first + (rows + rest.1.len() + k) as i32;
            prompt_positions += rest.1.len() as u32;
            drafted += nd as u32;
            accepted += k as u32;
            prefill_ms += t.elapsed().as_secs_f64() * 1e3;
            chosen = next;
            // No next token: the draft was a whole final action (it ended in ` LAND`).
            done = next.is_none();
        } else {
            let (np, e, p) = self.eval(&chunks, start, true)?;
            encode_ms += e;
            prefill_ms += p;
            n_past = np;
        }
        self.rest = rest;
        let t1 = Instant::now();
        while !done {
            // A choice read while walking a draft, else from the last decoded row.
            let tok = match chosen.take() {
                Some(t) => t,
                None => self.choose(&text, -1)?,
            };
            if self.vocab.is_eog(tok) {
                break;
            }
            let mut n = 0;
            let mut push = |t: i32, text: &mut ActionText, n: &mut usize| -> bool {
                let ok = self.vocab.piece(t).is_some_and(|p| text.push(p));
                pending[*n] = LlamaToken(t);
                *n += 1;
                ok
            };
            if !push(tok, &mut text, &mut n) {
                return Err(DecideError::Stuck { text: text.as_str().to_string() });
            }
            // Take every forced token without looking at logits.
            let final_text = loop {
                match self.vocab.next(&text) {
                    Next::Forced(f) => {
                        if !push(f, &mut text, &mut n) {
                            return Err(DecideError::Stuck { text: text.as_str().to_string() });
                        }
                    }
                    Next::Done => break true,
                    Next::Choose => break false,
                    Next::Stuck => return Err(DecideError::Stuck { text: text.as_str().to_string() }),
                }
            };
            self.last_tokens.extend_from_slice(&pending[..n]);
            if final_text {
                break;
            }
            if self.drafts.continuation(key, &self.last_tokens).is_empty() || n >= self.n_batch as usize {
                if self.batch_forced {
                    self.decode_one(&pending[..n], n_past)?;
                    calls += 1;
                } else {
                    for (i, &t) in pending[..n].iter().enumerate() {
                        self.decode_one(&[t], n_past + i as i32)?;
                    }
                    calls += n as u32;
                }
                n_past += n as i32;
                continue;
            }
            let (nd, k, next) = self.decode_with_draft(key, &pending[..n], &mut text, n_past, 0)?;
            calls += 1;
            drafted += nd as u32;
            accepted += k as u32;
            n_past += (n + k) as i32;
            chosen = next;
            done = next.is_none();
        }
        self.drafts.record(key, &self.last_tokens);
        let decision = self.finish(text.as_str())?;
        let decode_ms = t1.elapsed().as_secs_f64() * 1e3;
        Ok(PolicyOutput {
            decision,
            timings: StageTimings {
                tokenize_ms,
                encode_ms,
                prefill_ms,
                decode_ms,
                total_ms: t0.elapsed().as_secs_f64() * 1e3,
            },
            prompt_tokens: prompt_positions,
            reused_tokens: reused,
            generated_tokens: self.last_tokens.len() as u32,
            decode_calls: calls,
            drafted_tokens: drafted,
            accepted_draft_tokens: accepted,
        })
    }
}

/// An RGB image: pixels, width, height.
type Image<'a> = (&'a [u8], u32, u32);

/// A chunk list as (is text, text tokens, token count) per chunk.
fn flat_chunks(c: &Chunks) -> Vec<(bool, Vec<i32>, usize)> {
    (0..c.len()).filter_map(|i| c.get(i)).map(|ch| (ch.is_text(), ch.text_tokens().to_vec(), ch.n_tokens())).collect()
}

/// Appends `rest` to `joined`; a text chunk at the end of `joined` and one at
/// the start of `rest` are one chunk when the texts are tokenized together.
fn join_chunks(joined: &mut Vec<(bool, Vec<i32>, usize)>, mut rest: Vec<(bool, Vec<i32>, usize)>) {
    if let (Some(last), Some(first)) = (joined.last_mut(), rest.first()) {
        if last.0 && first.0 {
            last.1.extend_from_slice(&first.1);
            last.2 += first.2;
            rest.remove(0);
        }
    }
    joined.extend(rest);
}

fn apply_template(model: &LlamaModel, template: &LlamaChatTemplate, content: String) -> Result<String, DecideError> {
    let msg = LlamaChatMessage::new("user".into(), content).map_err(|e| DecideError::Template(e.to_string()))?;
    model.apply_chat_template(template, &[msg], true).map_err(|e| DecideError::Template(e.to_string()))
}

/// The chat template around the user turn, `(before, after)`, when it is a
/// plain frame: applying it to any user turn gives `before + turn + after`
/// (checked on every direction hint with several descriptions). The prompt is
/// then assembled without calling the template each step. `None` for templates
/// that transform the content.
fn template_frame(model: &LlamaModel, template: &LlamaChatTemplate, marker: &str) -> Option<(String, String)> {
    const PROBE: &str = "\u{1}aerodpo-user-turn\u{1}";
    let whole = apply_template(model, template, PROBE.to_string()).ok()?;
    let at = whole.find(PROBE)?;
    let (before, after) = (whole[..at].to_string(), whole[at + PROBE.len()..].to_string());
    for desc in ["a red water tower on a flat roof", "  padded, with <tags> & {braces}  ", "x"] {
        for hint in aerodpo_core::DirectionHint::ALL {
            let content = aerodpo_core::UserTurn::new(hint, desc).ok()?.with_image_marker(marker).ok()?;
            let want = apply_template(model, template, content.clone()).ok()?;
            if want != format!("{before}{content}{after}") {
                return None;
            }
        }
    }
    Some((before, after))
}

fn build_plain_sampler(model: &'static LlamaModel, bias: &BTreeMap<i32, f32>) -> Result<LlamaSampler, String> {
    let grammar = LlamaSampler::grammar(model, ACTION_GBNF, ACTION_GBNF_ROOT).map_err(|e| e.to_string())?;
    let mut chain = Vec::with_capacity(3);
    if !bias.is_empty() {
        let b: Vec<LlamaLogitBias> = bias.iter().map(|(&t, &v)| LlamaLogitBias::new(LlamaToken(t), v)).collect();
        chain.push(LlamaSampler::logit_bias(model.n_vocab(), &b));
    }
    chain.push(grammar);
    chain.push(LlamaSampler::greedy());
    Ok(LlamaSampler::chain_simple(chain))
}

impl Policy for LlamaPolicy {
    type Error = DecideError;

    fn decide(&mut self, obs: &Observation<'_>) -> Result<PolicyOutput, DecideError> {
        self.check_obs(obs)?;
        let r = match self.mode {
            DecodeMode::Plain => self.decide_plain(obs),
            DecodeMode::Fast => self.decide_fast(obs),
        };
        if r.is_err() {
            // Leave no half-evaluated state behind: the next call starts clean.
            self.engine.clear();
            self.engine.clear_rows();
            self.prefix = None;
        }
        r
    }

    fn begin_episode(&mut self) {
        // The head is constant across episodes too; nothing to reset. Kept explicit
        // so a policy with per-episode state has the hook.
    }
}

/// Timings of the bare reference loop (see [`LlamaPolicy::bare_reference`]).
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

/// llama-cpp-2's own context, projector and batch on the policy's model: what
/// the bench's bare loop runs on (the same settings as the policy's engine).
struct BareLoop {
    // Field order is drop order: everything that points into `model` goes first.
    mtmd: MtmdContext,
    ctx: LlamaContext<'static>,
    batch: LlamaBatch<'static>,
    _adapters: Vec<LlamaLoraAdapter>,
    model: Box<LlamaModel>,
}

impl LlamaPolicy {
    /// The bare loop's own llama-cpp-2 model (the file is mapped, so its
    /// weights are shared with the policy's), adapter, context and projector,
    /// with the policy's settings.
    fn bare_loop(&self) -> Result<BareLoop, DecideError> {
        let err = |e: String| DecideError::Eval(format!("bare loop: {e}"));
        if self.files.adapters.len() > 1 {
            return Err(err(format!(
                "llama-cpp-2 applies one adapter per context and {} holds {}",
                self.files.dir.display(),
                self.files.adapters.len()
            )));
        }
        let c = &self.cfg;
        let backend = backend().map_err(|e| err(e.to_string()))?;
        let mp = LlamaModelParams::default().with_n_gpu_layers(c.n_gpu_layers).with_use_mmap(true);
        let mut model =
            Box::new(LlamaModel::load_from_file(backend, &self.files.model, &mp).map_err(|e| err(e.to_string()))?);
        let mut adapters = Vec::new();
        for a in &self.files.adapters {
            adapters.push((model.lora_adapter_init(&a.path).map_err(|e| err(e.to_string()))?, a.scale));
        }
        // SAFETY (lifetime): the model is boxed in the bare loop, declared
        // after (dropped after) everything that borrows it.
        let model_ref: &'static LlamaModel = unsafe { &*(model.as_ref() as *const LlamaModel) };
        let cp = LlamaContextParams::default()
            .with_n_ctx(NonZeroU32::new(self.n_ctx))
            .with_n_batch(self.n_batch)
            .with_n_ubatch(self.n_batch)
            .with_n_threads(self.n_threads as i32)
            .with_n_threads_batch(self.n_threads_batch as i32)
            .with_flash_attention_policy(c.flash_attn.llama())
            .with_type_k(c.cache_type_k.llama())
            .with_type_v(c.cache_type_v.llama());
        let mut ctx = model_ref.new_context(backend, cp).map_err(|e| err(e.to_string()))?;
        for (a, scale) in &mut adapters {
            ctx.lora_adapter_set(a, *scale).map_err(|e| err(e.to_string()))?;
        }
        let mtp = MtmdContextParams {
            use_gpu: c.n_gpu_layers > 0,
            print_timings: false,
            n_threads: self.n_threads_batch as i32,
            media_marker: CString::new(self.marker.clone()).map_err(|e| err(e.to_string()))?,
            image_min_tokens: -1,
            image_max_tokens: -1,
        };
        let path = self.files.mmproj.to_str().ok_or_else(|| err(format!("{:?} is not UTF-8", self.files.mmproj)))?;
        let mtmd = MtmdContext::init_from_file(path, model_ref, &mtp).map_err(|e| err(e.to_string()))?;
        Ok(BareLoop {
            mtmd,
            ctx,
            batch: LlamaBatch::new(self.n_batch as usize, 1),
            _adapters: adapters.into_iter().map(|(a, _)| a).collect(),
            model,
        })
    }

    /// The minimal llama-cpp-2 `mtmd` loop a user would write by hand, on this
    /// policy's model and context, for comparison: the given prompt text, one
    /// `tokenize` + `eval_chunks`, then plain greedy sampling without grammar,
    /// feeding `tokens` (the runtime's action tokens, so both do the same work)
    /// one decoder call each, and a last greedy sample where generation would end.
    /// It also reports whether its greedy picks were those tokens.
    pub fn bare_reference(
        &mut self,
        prompt: &str,
        obs: &Observation<'_>,
        tokens: &[LlamaToken],
    ) -> Result<BareTimings, DecideError> {
        if self.bare.is_none() {
            self.bare = Some(Box::new(self.bare_loop()?));
        }
        let (fit, size) = (self.summary.image_fit, self.summary.image_size);
        let Some(bare) = self.bare.as_deref_mut() else { unreachable!("made above") };
        let err = |e: &dyn std::fmt::Display| DecideError::Eval(format!("bare loop: {e}"));
        let t0 = Instant::now();
        let img = fit.apply(obs.rgb(), obs.width(), obs.height(), size)?;
        let bitmap = MtmdBitmap::from_image_data(img.width, img.height, &img.rgb)
            .map_err(|e| DecideError::Tokenize(e.to_string()))?;
        let chunks = bare
            .mtmd
            .tokenize(MtmdInputText { text: prompt.to_string(), add_special: true, parse_special: true }, &[&bitmap])
            .map_err(|e| DecideError::Tokenize(e.to_string()))?;
        let t1 = Instant::now();
        bare.ctx.clear_kv_cache();
        let n_past =
            chunks.eval_chunks(&mut bare.mtmd, &mut bare.ctx, 0, 0, self.n_batch as i32, true).map_err(|e| err(&e))?;
        let t2 = Instant::now();
        let mut greedy = LlamaSampler::greedy();
        let mut agrees = true;
        for (i, &t) in tokens.iter().enumerate() {
            agrees &= greedy.sample(&bare.ctx, -1) == t;
            bare.batch.clear();
            bare.batch.add(t, n_past + i as i32, &[0], true).map_err(|e| err(&e))?;
            bare.ctx.decode(&mut bare.batch).map_err(|e| err(&e))?;
        }
        let last = greedy.sample(&bare.ctx, -1);
        let t3 = Instant::now();
        agrees &= bare.model.vocab().is_eog(last);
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
