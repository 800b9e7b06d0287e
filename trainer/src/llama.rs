//! llama.cpp on the trainer's side: the tokenizer (vocab-only load of a GGUF) and
//! a multimodal runner (text GGUF + mmproj through `mtmd`) used for parity
//! checks, benchmarks and evaluation.
//!
//! Token ids are always llama.cpp's: the trainer never tokenizes by itself.

use aerodpo_core::UserTurn;
use llama_cpp_2::context::params::{KvCacheType, LlamaContextParams};
use llama_cpp_2::context::LlamaContext;
use llama_cpp_2::llama_backend::LlamaBackend;
use llama_cpp_2::llama_batch::LlamaBatch;
use llama_cpp_2::model::params::LlamaModelParams;
use llama_cpp_2::model::{LlamaChatMessage, LlamaModel};
use llama_cpp_2::mtmd::{mtmd_default_marker, MtmdBitmap, MtmdContext, MtmdContextParams, MtmdInputText};
use llama_cpp_2::sampling::LlamaSampler;
use llama_cpp_2::token::LlamaToken;
use std::ffi::CString;
use std::path::{Path, PathBuf};

pub use crate::obs::Observation;

/// Threads for llama.cpp (both `n_threads` and `n_threads_batch`): its default of
/// 4 batch threads is hundreds of times slower on a 2-core machine.
pub const DEFAULT_THREADS: i32 = 2;

/// Why a llama.cpp operation failed.
#[derive(Debug, thiserror::Error)]
pub enum LlamaError {
    /// The backend could not be initialised.
    #[error("cannot initialise the llama.cpp backend: {0}")]
    Backend(String),
    /// A GGUF could not be loaded.
    #[error("llama.cpp cannot load {path}: {message}")]
    Load {
        /// The file.
        path: PathBuf,
        /// llama.cpp's message.
        message: String,
    },
    /// The chat template is missing or failed to render.
    #[error("chat template of {path}: {message}")]
    Template {
        /// The model file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// The prompt is not a valid user turn.
    #[error("invalid prompt: {0}")]
    Prompt(String),
    /// Context creation, tokenization or decoding failed.
    #[error("llama.cpp {stage} failed: {message}")]
    Run {
        /// What was being done.
        stage: &'static str,
        /// llama.cpp's message.
        message: String,
    },
}

fn run_err(stage: &'static str) -> impl Fn(String) -> LlamaError {
    move |message| LlamaError::Run { stage, message }
}

/// The process-wide llama.cpp backend: the runtime's, so that the trainer's
/// sessions and the runtime's `LlamaPolicy` can live in one process (llama.cpp
/// initialises once per process). Its logs go to `tracing`.
pub fn backend() -> Result<&'static LlamaBackend, LlamaError> {
    aerodpo_runtime::llama::backend().map_err(|e| LlamaError::Backend(e.to_string()))
}

/// A prompt split where `mtmd` inserts the image: `prefix · image · suffix`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PromptTokens {
    /// Tokens before the image (`<|im_start|>user\n`).
    pub prefix: Vec<u32>,
    /// Tokens after the image (`Fly … Action: <|im_end|>\n<|im_start|>assistant\n`).
    pub suffix: Vec<u32>,
}

/// llama.cpp's tokenizer of a model, loaded vocab-only.
pub struct Tokenizer {
    model: LlamaModel,
    path: PathBuf,
    pieces: Vec<Vec<u8>>,
    text_first: bool,
}

impl Tokenizer {
    /// Loads the vocabulary (no weights) of a text GGUF.
    pub fn from_gguf(path: &Path) -> Result<Self, LlamaError> {
        let b = backend()?;
        let params = LlamaModelParams::default().with_vocab_only(true);
        let model = LlamaModel::load_from_file(b, path, &params)
            .map_err(|e| LlamaError::Load { path: path.into(), message: e.to_string() })?;
        Ok(Self::wrap(model, path))
    }

    fn wrap(model: LlamaModel, path: &Path) -> Self {
        let vocab = model.vocab();
        let pieces = (0..vocab.n_tokens()).map(|i| vocab.token_to_piece(LlamaToken(i), false, None)).collect();
        Self { model, path: path.into(), pieces, text_first: false }
    }

    /// Loads the vocabulary the project writes for `cfg` (via a temporary
    /// vocab-only GGUF), without needing an exported model.
    pub fn for_config(cfg: &crate::config::ModelConfig) -> Result<Self, LlamaError> {
        let dir = std::env::temp_dir();
        let path = dir.join(format!("aerodpo-vocab-{}-{:?}.gguf", std::process::id(), std::thread::current().id()));
        let md = crate::gguf::text_metadata(cfg, crate::gguf::ExportDType::F32);
        crate::gguf::write_gguf(&path, &md, &[])
            .map_err(|e| LlamaError::Load { path: path.clone(), message: e.to_string() })?;
        let r = Self::from_gguf(&path);
        let _ = std::fs::remove_file(&path);
        r
    }

    /// Tokens of `text` (`parse_special`: control tokens written as text become
    /// single tokens); no BOS is added (the vocabulary has `add_bos_token = false`).
    pub fn tokenize(&self, text: &str, parse_special: bool) -> Vec<u32> {
        self.model.vocab().tokenize(text.as_bytes(), false, parse_special).into_iter().map(|t| t.0 as u32).collect()
    }

    /// The bytes a token stands for in plain text (empty for control tokens),
    /// as llama.cpp's grammar sampler sees them.
    pub fn piece(&self, id: u32) -> &[u8] {
        self.pieces.get(id as usize).map(|p| p.as_slice()).unwrap_or(&[])
    }

    /// Vocabulary size.
    pub fn len(&self) -> usize {
        self.pieces.len()
    }

    /// True for an empty vocabulary (never for a loaded model).
    pub fn is_empty(&self) -> bool {
        self.pieces.is_empty()
    }

    /// True for end-of-generation tokens (`<|im_end|>`).
    pub fn is_eog(&self, id: u32) -> bool {
        self.model.vocab().is_eog(LlamaToken(id as i32))
    }

    /// The chat-templated prompt of one user turn with the media marker, as the
    /// runtime builds it (`llama_chat_apply_template` with the model's template).
    pub fn chat_prompt(&self, turn: &UserTurn<'_>) -> Result<String, LlamaError> {
        chat_prompt(&self.model, &self.path, turn)
    }

    /// Puts the instruction before the image in [`Tokenizer::prompt_tokens`]
    /// (an experiment on the order: the model contract has the image first).
    pub fn set_text_first(&mut self, on: bool) {
        self.text_first = on;
    }

    /// The prompt tokens of one user turn, split at the image.
    pub fn prompt_tokens(&self, turn: &UserTurn<'_>) -> Result<PromptTokens, LlamaError> {
        let prompt = if self.text_first {
            let terr = |message: String| LlamaError::Template { path: self.path.clone(), message };
            let tmpl = self.model.chat_template(None).map_err(|e| terr(e.to_string()))?;
            let content = format!("{}{}", turn.text(), mtmd_default_marker());
            let msg = LlamaChatMessage::new("user".into(), content).map_err(|e| terr(e.to_string()))?;
            self.model.apply_chat_template(&tmpl, &[msg], true).map_err(|e| terr(e.to_string()))?
        } else {
            self.chat_prompt(turn)?
        };
        let marker = mtmd_default_marker();
        let (pre, post) = prompt
            .split_once(marker)
            .ok_or_else(|| LlamaError::Prompt(format!("rendered prompt has no media marker {marker:?}")))?;
        Ok(PromptTokens { prefix: self.tokenize(pre, true), suffix: self.tokenize(post, true) })
    }

    /// Tokens of an action text followed by the end-of-turn token.
    pub fn action_tokens(&self, action_text: &str) -> Vec<u32> {
        let mut t = self.tokenize(action_text, false);
        t.push(crate::vocab::IM_END_ID);
        t
    }
}

fn chat_prompt(model: &LlamaModel, path: &Path, turn: &UserTurn<'_>) -> Result<String, LlamaError> {
    let terr = |message: String| LlamaError::Template { path: path.into(), message };
    let tmpl = model.chat_template(None).map_err(|e| terr(e.to_string()))?;
    let content = turn.with_image_marker(mtmd_default_marker()).map_err(|e| LlamaError::Prompt(e.to_string()))?;
    let msg = LlamaChatMessage::new("user".into(), content).map_err(|e| terr(e.to_string()))?;
    model.apply_chat_template(&tmpl, &[msg], true).map_err(|e| terr(e.to_string()))
}

/// Storage of llama.cpp's KV cache.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum KvPrecision {
    /// F16, llama.cpp's default (what the runtime uses).
    #[default]
    F16,
    /// F32: removes the cache's rounding from a comparison with candle.
    F32,
}

impl std::str::FromStr for KvPrecision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "f16" => Ok(Self::F16),
            "f32" => Ok(Self::F32),
            _ => Err(format!("unknown KV-cache precision {s:?} (expected f16 or f32)")),
        }
    }
}

/// llama.cpp's flash-attention policy for the text decoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FlashAttn {
    /// llama.cpp decides (on for CPU): fastest, f16 attention, ≈1e-3 relative
    /// logit deviation from f32 maths.
    #[default]
    Auto,
    /// Plain f32 attention: ≈2e-4 relative deviation.
    Off,
    /// Forced on.
    On,
}

impl std::str::FromStr for FlashAttn {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "auto" => Ok(Self::Auto),
            "off" => Ok(Self::Off),
            "on" => Ok(Self::On),
            _ => Err(format!("unknown flash-attention policy {s:?} (expected auto, on or off)")),
        }
    }
}

/// Numerics of a llama.cpp session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SessionOptions {
    /// KV-cache storage.
    pub kv: KvPrecision,
    /// Flash attention policy.
    pub flash_attn: FlashAttn,
}

/// A text GGUF + mmproj loaded in llama.cpp.
pub struct Runner {
    model: LlamaModel,
    mmproj: PathBuf,
    path: PathBuf,
    threads: i32,
    /// The projector's image fit and square side (from mmproj.gguf's header).
    fit: (aerodpo_core::ImageFit, u32),
}

/// How `mmproj` takes a mosaic (the runtime's reading of its header).
fn image_fit(mmproj: &Path) -> Result<(aerodpo_core::ImageFit, u32), LlamaError> {
    let bad = |message: String| LlamaError::Load { path: mmproj.into(), message };
    let h = aerodpo_runtime::gguf::GgufHeader::read(mmproj).map_err(|e| bad(e.to_string()))?;
    aerodpo_runtime::model_dir::projector_fit(&h).map_err(|e| bad(e.to_string()))
}

/// The result of one step through llama.cpp.
#[derive(Debug, Clone)]
pub struct Step {
    /// Tokens the grammar-constrained greedy decoder produced (end token included
    /// when it was chosen).
    pub tokens: Vec<u32>,
    /// The action text.
    pub text: String,
    /// Logits (one row per produced token) at the positions that produced them.
    pub logits: Vec<Vec<f32>>,
    /// Prompt tokens: `(before image, image embeddings, after image)`.
    pub layout: (usize, usize, usize),
    /// Text chunks' tokens as `mtmd` produced them (before and after the image).
    pub chunk_tokens: (Vec<u32>, Vec<u32>),
}

impl Runner {
    /// Loads `model.gguf` (weights) and remembers `mmproj.gguf`.
    pub fn load(model: &Path, mmproj: &Path, threads: i32) -> Result<Self, LlamaError> {
        let b = backend()?;
        let m = LlamaModel::load_from_file(b, model, &LlamaModelParams::default())
            .map_err(|e| LlamaError::Load { path: model.into(), message: e.to_string() })?;
        let fit = image_fit(mmproj)?;
        Ok(Self { model: m, mmproj: mmproj.into(), path: model.into(), threads, fit })
    }

    /// The model's tokenizer view (same vocabulary as [`Tokenizer::from_gguf`]).
    pub fn model(&self) -> &LlamaModel {
        &self.model
    }

    /// Opens a decoding session (context + mtmd) with llama.cpp's defaults (F16 KV
    /// cache, flash attention chosen automatically), as a default runtime runs.
    pub fn session(&self, n_ctx: u32) -> Result<Session<'_>, LlamaError> {
        self.session_with(n_ctx, SessionOptions::default())
    }

    /// Opens a decoding session with explicit numerics.
    pub fn session_with(&self, n_ctx: u32, opts: SessionOptions) -> Result<Session<'_>, LlamaError> {
        let b = backend()?;
        let kv_type = match opts.kv {
            KvPrecision::F16 => KvCacheType::F16,
            KvPrecision::F32 => KvCacheType::F32,
        };
        let fa = match opts.flash_attn {
            FlashAttn::Auto => -1,
            FlashAttn::Off => 0,
            FlashAttn::On => 1,
        };
        let params = LlamaContextParams::default()
            .with_type_k(kv_type)
            .with_type_v(kv_type)
            .with_flash_attention_policy(fa)
            .with_n_ctx(std::num::NonZeroU32::new(n_ctx))
            .with_n_batch(n_ctx)
            .with_n_ubatch(n_ctx)
            .with_n_threads(self.threads)
            .with_n_threads_batch(self.threads);
        let ctx = self.model.new_context(b, params).map_err(|e| run_err("context creation")(e.to_string()))?;
        let mparams = MtmdContextParams {
            use_gpu: false,
            print_timings: false,
            n_threads: self.threads,
            media_marker: CString::new(mtmd_default_marker()).expect("marker has no NUL"),
            image_min_tokens: -1,
            image_max_tokens: -1,
        };
        let mtmd = MtmdContext::init_from_file(self.mmproj.to_str().unwrap_or_default(), &self.model, &mparams)
            .map_err(|e| LlamaError::Load { path: self.mmproj.clone(), message: e.to_string() })?;
        Ok(Session { runner: self, ctx, mtmd })
    }
}

/// What evaluating a prompt returns: `n_past`, the `(before, image, after)`
/// token counts and the text chunks' tokens.
type PromptEval = (i32, (usize, usize, usize), (Vec<u32>, Vec<u32>));

/// A context and mtmd state on a [`Runner`]'s model.
pub struct Session<'a> {
    runner: &'a Runner,
    ctx: LlamaContext<'a>,
    mtmd: MtmdContext,
}

impl Session<'_> {
    /// Evaluates image + prompt from an empty cache; returns `n_past` and the layout.
    fn prompt(&mut self, obs: &Observation) -> Result<PromptEval, LlamaError> {
        self.ctx.clear_kv_cache();
        let turn = UserTurn::new(obs.hint, &obs.description).map_err(|e| LlamaError::Prompt(e.to_string()))?;
        let prompt = chat_prompt(&self.runner.model, &self.runner.path, &turn)?;
        let (fit, size) = self.runner.fit;
        let img = fit
            .apply(&obs.rgb, obs.width as u32, obs.height as u32, size)
            .map_err(|e| run_err("image fit")(e.to_string()))?;
        let bitmap = MtmdBitmap::from_image_data(img.width, img.height, &img.rgb)
            .map_err(|e| run_err("bitmap")(e.to_string()))?;
        let chunks = self
            .mtmd
            .tokenize(MtmdInputText { text: prompt, add_special: true, parse_special: true }, &[&bitmap])
            .map_err(|e| run_err("mtmd tokenize")(e.to_string()))?;
        let mut layout = [0usize; 3];
        let mut texts: (Vec<u32>, Vec<u32>) = (Vec::new(), Vec::new());
        let mut seen_image = false;
        for i in 0..chunks.len() {
            let c = chunks.get(i).expect("index in range");
            match c.text_tokens() {
                Some(t) => {
                    let ids = t.iter().map(|x| x.0 as u32);
                    if seen_image {
                        layout[2] += t.len();
                        texts.1.extend(ids);
                    } else {
                        layout[0] += t.len();
                        texts.0.extend(ids);
                    }
                }
                None => {
                    seen_image = true;
                    layout[1] += c.n_tokens();
                }
            }
        }
        let n_batch = self.ctx.n_batch() as i32;
        let n_past = chunks
            .eval_chunks(&mut self.mtmd, &mut self.ctx, 0, 0, n_batch, true)
            .map_err(|e| run_err("mtmd eval")(e.to_string()))?;
        Ok((n_past, (layout[0], layout[1], layout[2]), texts))
    }

    /// Decodes one token at position `pos` (its logits kept), reusing `batch`.
    fn decode_one(&mut self, batch: &mut LlamaBatch, tok: LlamaToken, pos: i32) -> Result<(), LlamaError> {
        batch.clear();
        batch.add(tok, pos, &[0], true).map_err(|e| run_err("batch")(e.to_string()))?;
        self.ctx.decode(batch).map_err(|e| run_err("decode")(e.to_string()))
    }

    /// One grammar-constrained greedy step (at most `max_tokens` tokens), as the
    /// runtime decodes, recording the logits that chose each token.
    pub fn step(&mut self, obs: &Observation, max_tokens: usize) -> Result<Step, LlamaError> {
        let (mut n_past, layout, chunk_tokens) = self.prompt(obs)?;
        let mut sampler = LlamaSampler::chain_simple([
            LlamaSampler::grammar(
                &self.runner.model,
                aerodpo_core::grammar::ACTION_GBNF,
                aerodpo_core::grammar::ACTION_GBNF_ROOT,
            )
            .map_err(|e| run_err("grammar")(e.to_string()))?,
            LlamaSampler::greedy(),
        ]);
        let mut tokens = Vec::new();
        let mut logits = Vec::new();
        let mut text = Vec::new();
        let mut batch = LlamaBatch::new(1, 1);
        for _ in 0..max_tokens {
            logits.push(self.ctx.get_logits_ith(-1).to_vec());
            let tok = sampler.sample(&self.ctx, -1);
            tokens.push(tok.0 as u32);
            if self.runner.model.vocab().is_eog(tok) {
                break;
            }
            text.extend_from_slice(&self.runner.model.vocab().token_to_piece(tok, false, None));
            self.decode_one(&mut batch, tok, n_past)?;
            n_past += 1;
        }
        Ok(Step { tokens, text: String::from_utf8_lossy(&text).into_owned(), logits, layout, chunk_tokens })
    }

    /// The next-token logits after image + prompt and the `forced` tokens, and
    /// for each of `branches` the logits after that one token more. Each branch
    /// is decoded at the same position and removed from the cache again, so the
    /// two-level distribution of a two-digit bin costs one decode per branch.
    pub fn branch_logits(
        &mut self,
        obs: &Observation,
        forced: &[u32],
        branches: &[u32],
    ) -> Result<(Vec<f32>, Vec<Vec<f32>>), LlamaError> {
        let (mut n_past, _, _) = self.prompt(obs)?;
        let mut batch = LlamaBatch::new(1, 1);
        for &t in forced {
            self.decode_one(&mut batch, LlamaToken(t as i32), n_past)?;
            n_past += 1;
        }
        let first = self.ctx.get_logits_ith(-1).to_vec();
        let mut rest = Vec::with_capacity(branches.len());
        for &t in branches {
            self.decode_one(&mut batch, LlamaToken(t as i32), n_past)?;
            rest.push(self.ctx.get_logits_ith(-1).to_vec());
            self.ctx
                .clear_kv_cache_seq(Some(0), Some(n_past as u32), None)
                .map_err(|e| run_err("cache rollback")(e.to_string()))?;
        }
        Ok((first, rest))
    }

    /// Decodes after image + prompt with the caller choosing every token:
    /// `choose` gets the tokens chosen so far and the logits at the next
    /// position, and returns the next token or `None` to end. At most
    /// `max_tokens` tokens; returns the tokens chosen. Teacher forcing (score a
    /// given text) and decoders with their own constraints are both this.
    pub fn decode_with(
        &mut self,
        obs: &Observation,
        max_tokens: usize,
        mut choose: impl FnMut(&[u32], &[f32]) -> Option<u32>,
    ) -> Result<Vec<u32>, LlamaError> {
        let (mut n_past, _, _) = self.prompt(obs)?;
        let mut batch = LlamaBatch::new(1, 1);
        let mut tokens = Vec::new();
        while tokens.len() < max_tokens {
            let Some(t) = choose(&tokens, self.ctx.get_logits_ith(-1)) else { break };
            tokens.push(t);
            if tokens.len() < max_tokens {
                self.decode_one(&mut batch, LlamaToken(t as i32), n_past)?;
                n_past += 1;
            }
        }
        Ok(tokens)
    }

    /// Evaluates image + prompt only (what one control step costs before decoding);
    /// returns the logits of the last position.
    pub fn prompt_logits(&mut self, obs: &Observation) -> Result<Vec<f32>, LlamaError> {
        self.prompt(obs)?;
        Ok(self.ctx.get_logits_ith(-1).to_vec())
    }
}
