//! llama.cpp on the trainer's side, through the runtime's inference layer
//! ([`aerodpo_runtime::infer`]): the tokenizer (a vocab-only [`Model`]) and a
//! session on a text GGUF + mmproj fed the trainer's observations, used for
//! parity checks, benchmarks, evaluation and teacher-forced scoring.
//!
//! Token ids are always llama.cpp's: the trainer never tokenizes by itself.

use aerodpo_core::grammar::{action_gbnf, ACTION_GBNF_ROOT};
use aerodpo_core::UserTurn;
use aerodpo_runtime::infer::{image_marker, Model, ModelParams, Prefill, Sampler, Session, SessionParams};
pub use aerodpo_runtime::infer::{CacheType, FlashAttention};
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

fn run_err<E: std::fmt::Display>(stage: &'static str) -> impl Fn(E) -> LlamaError {
    move |e| LlamaError::Run { stage, message: e.to_string() }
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
    model: Model,
    pieces: Vec<Vec<u8>>,
    text_first: bool,
}

impl Tokenizer {
    /// Loads the vocabulary (no weights) of a text GGUF.
    pub fn from_gguf(path: &Path) -> Result<Self, LlamaError> {
        let model =
            Model::load_vocab(path).map_err(|e| LlamaError::Load { path: path.into(), message: e.to_string() })?;
        let pieces = (0..model.n_vocab() as i32).map(|i| model.piece(i, false)).collect();
        Ok(Self { model, pieces, text_first: false })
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
        to_u32(&self.model.tokenize(text, false, parse_special))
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
        self.model.is_eog(id as i32)
    }

    /// The chat-templated prompt of one user turn with the media marker, as the
    /// runtime builds it (`llama_chat_apply_template` with the model's template).
    pub fn chat_prompt(&self, turn: &UserTurn<'_>) -> Result<String, LlamaError> {
        chat_prompt(&self.model, turn)
    }

    /// Puts the instruction before the image in [`Tokenizer::prompt_tokens`]
    /// (an experiment on the order: the model contract has the image first).
    pub fn set_text_first(&mut self, on: bool) {
        self.text_first = on;
    }

    /// The prompt tokens of one user turn, split at the image.
    pub fn prompt_tokens(&self, turn: &UserTurn<'_>) -> Result<PromptTokens, LlamaError> {
        let prompt = if self.text_first {
            self.model
                .chat_prompt(&format!("{}{}", turn.text(), image_marker()))
                .map_err(|e| LlamaError::Template { path: self.model.path().into(), message: e.to_string() })?
        } else {
            self.chat_prompt(turn)?
        };
        let marker = image_marker();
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

fn chat_prompt(model: &Model, turn: &UserTurn<'_>) -> Result<String, LlamaError> {
    let content = turn.with_image_marker(image_marker()).map_err(|e| LlamaError::Prompt(e.to_string()))?;
    model.chat_prompt(&content).map_err(|e| LlamaError::Template { path: model.path().into(), message: e.to_string() })
}

/// Numerics of a llama.cpp session (what a parity check varies).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Numerics {
    /// KV-cache element type (K and V): f16, llama.cpp's default and what the
    /// runtime uses, or f32, which removes the cache's rounding from a comparison with candle.
    pub kv: CacheType,
    /// Flash attention: auto (llama.cpp decides; on for CPU: f16 attention,
    /// ≈1e-3 relative logit deviation from f32 maths), off (plain f32
    /// attention, ≈2e-4) or on.
    pub flash_attn: FlashAttention,
}

impl Default for Numerics {
    fn default() -> Self {
        Numerics { kv: CacheType::F16, flash_attn: FlashAttention::Auto }
    }
}

/// A text GGUF + mmproj loaded once through the runtime's inference layer.
pub struct Gguf {
    model: Model,
    mmproj: PathBuf,
    threads: u32,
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

impl Gguf {
    /// Loads `model.gguf` (weights) and remembers `mmproj.gguf`.
    pub fn load(model: &Path, mmproj: &Path, threads: i32) -> Result<Self, LlamaError> {
        let m = Model::load(model, &ModelParams::default())
            .map_err(|e| LlamaError::Load { path: model.into(), message: e.to_string() })?;
        let fit = image_fit(mmproj)?;
        Ok(Self { model: m, mmproj: mmproj.into(), threads: threads.max(1) as u32, fit })
    }

    /// The model (vocabulary, template, metadata).
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Opens a decoding session with llama.cpp's defaults (F16 KV cache, flash
    /// attention chosen automatically), as a default runtime runs.
    pub fn session(&self, n_ctx: u32) -> Result<LlamaSession<'_>, LlamaError> {
        self.session_with(n_ctx, Numerics::default())
    }

    /// Opens a decoding session with explicit numerics (one batch holds the whole context).
    pub fn session_with(&self, n_ctx: u32, n: Numerics) -> Result<LlamaSession<'_>, LlamaError> {
        let params = SessionParams {
            n_ctx,
            n_batch: n_ctx,
            n_threads: self.threads,
            n_threads_batch: self.threads,
            flash_attn: n.flash_attn,
            cache_type_k: n.kv,
            cache_type_v: n.kv,
            use_gpu: false,
            merge_rows: false,
            n_seq_max: 1,
        };
        let session = Session::new(&self.model, &self.mmproj, &[], &params).map_err(run_err("session"))?;
        Ok(LlamaSession { gguf: self, session })
    }
}

/// A session of the inference layer on a [`Gguf`], fed the trainer's observations.
pub struct LlamaSession<'a> {
    gguf: &'a Gguf,
    session: Session,
}

fn to_u32(t: &[i32]) -> Vec<u32> {
    t.iter().map(|&x| x as u32).collect()
}

impl LlamaSession<'_> {
    /// Evaluates image + prompt from an empty cache.
    fn prompt(&mut self, obs: &Observation) -> Result<Prefill, LlamaError> {
        let turn = UserTurn::new(obs.hint, &obs.description).map_err(|e| LlamaError::Prompt(e.to_string()))?;
        let prompt = chat_prompt(&self.gguf.model, &turn)?;
        let (fit, size) = self.gguf.fit;
        let img =
            fit.apply(&obs.rgb, obs.width as u32, obs.height as u32, size).map_err(|e| run_err("image fit")(e))?;
        self.session.prefill(&prompt, (&img.rgb, img.width, img.height)).map_err(run_err("prefill"))
    }

    fn decode_one(&mut self, tok: i32, pos: i32) -> Result<(), LlamaError> {
        self.session.decode_tokens(&[tok], pos, |_| true).map_err(run_err("decode"))
    }

    fn last_logits(&self) -> Result<Vec<f32>, LlamaError> {
        Ok(self.session.logits(-1).map_err(run_err("logits"))?.to_vec())
    }

    /// One grammar-constrained greedy step (at most `max_tokens` tokens), as the
    /// runtime's plain path decodes (llama.cpp's grammar and greedy samplers
    /// over the whole vocabulary), recording the logits that chose each token.
    pub fn step(&mut self, obs: &Observation, max_tokens: usize) -> Result<Step, LlamaError> {
        let pre = self.prompt(obs)?;
        let model = self.gguf.model.clone();
        let mut sampler =
            Sampler::grammar(&model, action_gbnf(), ACTION_GBNF_ROOT, &[], true).map_err(run_err("grammar"))?;
        let mut tokens = Vec::new();
        let mut logits = Vec::new();
        let mut text = Vec::new();
        for n_past in (pre.n_past..).take(max_tokens) {
            let row = self.last_logits()?;
            let tok = sampler
                .choose(row.iter().enumerate().map(|(i, &l)| (i as i32, l)))
                .ok_or_else(|| run_err("grammar")("the grammar admits no token"))?;
            sampler.accept(tok);
            logits.push(row);
            tokens.push(tok as u32);
            if model.is_eog(tok) {
                break;
            }
            text.extend_from_slice(&model.piece(tok, false));
            self.decode_one(tok, n_past)?;
        }
        Ok(Step {
            tokens,
            text: String::from_utf8_lossy(&text).into_owned(),
            logits,
            layout: (pre.before.len(), pre.image_tokens, pre.after.len()),
            chunk_tokens: (to_u32(&pre.before), to_u32(&pre.after)),
        })
    }

    /// The next-token logits after image + prompt and the `forced` tokens, and
    /// for each of `branches` the logits after that one token more. Each branch
    /// is decoded at the same position and trimmed off the cache again, so the
    /// two-level distribution of a two-digit bin costs one decode per branch.
    pub fn branch_logits(
        &mut self,
        obs: &Observation,
        forced: &[u32],
        branches: &[u32],
    ) -> Result<(Vec<f32>, Vec<Vec<f32>>), LlamaError> {
        let mut n_past = self.prompt(obs)?.n_past;
        for &t in forced {
            self.decode_one(t as i32, n_past)?;
            n_past += 1;
        }
        let first = self.last_logits()?;
        let mut rest = Vec::with_capacity(branches.len());
        for &t in branches {
            self.decode_one(t as i32, n_past)?;
            rest.push(self.last_logits()?);
            self.session.trim(n_past).map_err(run_err("cache trim"))?;
        }
        Ok((first, rest))
    }

    /// Decodes after image + prompt with the caller choosing every token:
    /// `choose` gets the tokens chosen so far and the logits at the next
    /// position, and returns the next token or `None` to end. At most
    /// `max_tokens` tokens; returns the tokens chosen.
    pub fn decode_with(
        &mut self,
        obs: &Observation,
        max_tokens: usize,
        mut choose: impl FnMut(&[u32], &[f32]) -> Option<u32>,
    ) -> Result<Vec<u32>, LlamaError> {
        let mut n_past = self.prompt(obs)?.n_past;
        let mut tokens = Vec::new();
        while tokens.len() < max_tokens {
            let logits = self.session.logits(-1).map_err(run_err("logits"))?;
            let Some(t) = choose(&tokens, logits) else { break };
            tokens.push(t);
            if tokens.len() < max_tokens {
                self.decode_one(t as i32, n_past)?;
                n_past += 1;
            }
        }
        Ok(tokens)
    }

    /// Teacher-forced log-probabilities of each of `texts` (token ids, the
    /// end-of-turn token included where the caller includes it) after image +
    /// prompt: one natural-log probability per token.
    pub fn score(&mut self, obs: &Observation, texts: &[Vec<u32>]) -> Result<Vec<Vec<f32>>, LlamaError> {
        self.prompt(obs)?;
        let ids: Vec<Vec<i32>> = texts.iter().map(|t| t.iter().map(|&x| x as i32).collect()).collect();
        let refs: Vec<&[i32]> = ids.iter().map(|v| v.as_slice()).collect();
        self.session.score(&refs).map_err(run_err("score"))
    }

    /// Evaluates image + prompt only (what one control step costs before decoding);
    /// returns the logits of the last position.
    pub fn prompt_logits(&mut self, obs: &Observation) -> Result<Vec<f32>, LlamaError> {
        self.prompt(obs)?;
        self.last_logits()
    }
}
