//! [`LlamaPolicy`]: its state, loading, introspection and the steps both
//! decoding paths share (the paths themselves: `plain.rs`, `fast.rs`).

use super::config::{self, physical_cores, DecodeMode, LlamaConfig, MAX_ACTION_DRAFTS};
use super::error::{DecideError, LoadError};
use crate::action_tokens::{ActionText, ActionVocab, DraftBook};
use crate::infer::{
    image_marker, Chunks, FlashAttention, Image, InferError, Model, ModelParams, Sampler, Session, SessionParams,
};
use crate::model_dir::{ModelFiles, ModelSummary};
use crate::policy::{Observation, Policy, PolicyOutput, StageTimings};
use aerodpo_core::grammar::{action_gbnf, ACTION_GBNF_ROOT};
use aerodpo_core::Decision;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

/// The process-wide llama.cpp backend (see [`crate::infer::backend`]).
pub fn backend() -> Result<&'static llama_cpp_2::llama_backend::LlamaBackend, LoadError> {
    Ok(crate::infer::backend()?)
}

/// The cached prompt head (everything before the image) and its KV length.
#[derive(Debug)]
pub(super) struct Prefix {
    pub(super) text: String,
    pub(super) n_pos: i32,
}

/// The llama.cpp policy. See the module docs.
pub struct LlamaPolicy {
    pub(super) plain_sampler: Sampler,
    pub(super) session: Session,
    pub(super) model: Model,
    pub(super) files: ModelFiles,
    pub(super) summary: ModelSummary,
    pub(super) marker: String,
    pub(super) vocab: ActionVocab,
    pub(super) bias: BTreeMap<i32, f32>,
    pub(super) prefix: Option<Prefix>,
    pub(super) prefix_ok: Option<bool>,
    pub(super) expect_size: Option<(u32, u32)>,
    pub(super) n_ctx: u32,
    pub(super) n_batch: u32,
    pub(super) n_threads: u32,
    pub(super) n_threads_batch: u32,
    pub(super) mode: DecodeMode,
    pub(super) batch_forced: bool,
    pub(super) last_tokens: Vec<i32>,
    /// Earlier actions (fast path drafts).
    pub(super) drafts: DraftBook<i32>,
    /// Whether the text after the image tokenizes apart from it (checked once).
    pub(super) rest_ok: Option<bool>,
    /// The text after the image and its tokens (changes only with the turn).
    pub(super) rest: (String, Vec<i32>),
    pub(super) prompt: String,
    /// The tokenized prompt head and its text (constant across steps: tokenized once).
    pub(super) head_chunks: Option<(String, Chunks)>,
    /// Token ids and logits flags of the next decoder call (reused).
    pub(super) ids: Vec<i32>,
    pub(super) flags: Vec<bool>,
    pub(super) n_vocab: usize,
    /// The chat template as text around the user turn (see `template_frame`).
    pub(super) frame: Option<(String, String)>,
    /// The settings it was loaded with.
    pub(super) cfg: LlamaConfig,
}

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
pub(super) const MAX_ACTION_TOKENS: usize = aerodpo_core::action::MAX_ACTION_TEXT_LEN + 1;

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
        let cores = physical_cores();
        let n_threads = cfg.n_threads.unwrap_or(cores).max(1);
        let n_threads_batch = cfg.n_threads_batch.unwrap_or(cores).max(1);
        let model = Model::load(&files.model, &ModelParams { n_gpu_layers: cfg.n_gpu_layers, vocab_only: false })?;
        config::check_cache_types(&model, cfg)?;
        if model.chat_template().is_none() {
            return Err(InferError::NoChatTemplate { path: files.model.clone() }.into());
        }
        // Never run past the trained context (the prompt is far shorter anyway).
        let n_train = model.n_ctx_train();
        let n_ctx = if n_train > 0 { cfg.n_ctx.min(n_train) } else { cfg.n_ctx };
        let marker = image_marker().to_string();
        let mut adapters = Vec::with_capacity(files.adapters.len());
        for a in &files.adapters {
            adapters.push((model.adapter(&a.path)?, a.scale));
        }
        let params = SessionParams {
            n_ctx,
            n_batch: cfg.n_batch,
            n_threads,
            n_threads_batch,
            flash_attn: cfg.flash_attn,
            cache_type_k: cfg.cache_type_k,
            cache_type_v: cfg.cache_type_v,
            use_gpu: cfg.n_gpu_layers > 0,
            merge_rows: cfg.merge_image_text,
            n_seq_max: 1,
        };
        let session = Session::new(&model, &files.mmproj, &adapters, &params)?;
        if !session.supports_vision() {
            return Err(LoadError::NoVision { mmproj: files.mmproj.clone() });
        }
        // Both paths choose among the canonical spellings of action texts only
        // (what the tokenizer gives them, so what the model was trained on).
        let vocab = ActionVocab::canonical(model.tokens(true).map(|(t, piece)| (t, piece, model.is_eog(t))), |text| {
            model.tokenize(text, false, false)
        })
        .map_err(|e| LoadError::Vocab { path: files.model.clone(), reason: e.to_string() })?;
        let plain_sampler = plain_sampler(&model, &BTreeMap::new())?;
        let expect_size = files.card.as_ref().and_then(|c| c.mosaic).map(|[w, h]| (w, h));
        let frame = template_frame(&model, &marker);
        if frame.is_none() {
            tracing::info!("the chat template transforms the user turn; it is applied every step");
        }
        Ok(LlamaPolicy {
            plain_sampler,
            session,
            n_vocab: model.n_vocab(),
            model,
            files,
            summary,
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
            head_chunks: None,
            ids: Vec::with_capacity(cfg.n_batch as usize),
            flags: Vec::with_capacity(cfg.n_batch as usize),
            frame,
            cfg: cfg.clone(),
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
        self.session.can_merge()
    }
    /// The settings it was loaded with.
    pub fn config(&self) -> &LlamaConfig {
        &self.cfg
    }
    /// The context length in use (the setting, at most the trained context).
    pub fn n_ctx(&self) -> u32 {
        self.n_ctx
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
    pub fn last_tokens(&self) -> &[i32] {
        &self.last_tokens
    }
    /// The model (for tokenizing or inspecting the vocabulary).
    pub fn model(&self) -> &Model {
        &self.model
    }
    /// The piece of a token as the grammar sees it.
    pub fn piece(&self, t: i32) -> Vec<u8> {
        self.model.piece(t, true)
    }
    /// The tokens of the canonical spelling of action texts (the tokenizer's:
    /// digits, the space, ` LAND` as the vocabulary has it), end of generation excluded.
    pub fn action_token_ids(&self) -> Vec<i32> {
        (0..self.n_vocab as i32).filter(|&t| self.vocab.piece(t).is_some()).collect()
    }

    /// The tokens llama.cpp's action grammar admits after accepting `prefix`,
    /// over the whole vocabulary (end of generation included), ascending.
    pub fn grammar_allowed(&self, prefix: &[i32]) -> Result<Vec<i32>, LoadError> {
        let mut g = Sampler::grammar(&self.model, action_gbnf(), ACTION_GBNF_ROOT, &[], false)
            .map_err(|e| LoadError::Grammar { path: self.files.model.clone(), reason: e.to_string() })?;
        for &t in prefix {
            g.accept(t);
        }
        Ok(g.admitted(0..self.n_vocab as i32))
    }

    /// The tokens the fast path's automaton admits after `text`, ascending (`None` if `text` is no action prefix).
    pub fn automaton_allowed(&self, text: &str) -> Option<Vec<i32>> {
        let mut t = ActionText::default();
        if !text.is_empty() && !t.push(text.as_bytes()) {
            return None;
        }
        Some(self.vocab.allowed_ids(&t))
    }

    /// The canonical tokens that may start after `text` (end of generation
    /// included, whether or not the text is complete), ascending: what the plain
    /// path hands llama.cpp's grammar sampler. `None` if `text` is no action prefix.
    pub fn canonical_candidates(&self, text: &str) -> Option<Vec<i32>> {
        let mut t = ActionText::default();
        if !text.is_empty() && !t.push(text.as_bytes()) {
            return None;
        }
        Some(self.vocab.candidates(&t).collect())
    }

    /// The canonical spelling of an action text (the tokens both paths produce
    /// for it), or `None` when the table does not spell it exactly one way.
    pub fn canonical_spelling(&self, text: &str) -> Option<Vec<i32>> {
        self.vocab.spell(text.as_bytes())
    }

    /// Adds `bias` to the logits of the given tokens before every greedy choice
    /// (both paths). Used to steer a random-init model to varied actions in
    /// tests and benches; empty by default. Non-finite biases are rejected.
    pub fn set_logit_bias(&mut self, bias: &[(i32, f32)]) -> Result<(), LoadError> {
        let mut m = BTreeMap::new();
        for &(t, b) in bias {
            if !b.is_finite() || t < 0 || t as usize >= self.n_vocab {
                return Err(LoadError::Config(format!("logit bias {b} for token {t} is not usable")));
            }
            m.insert(t, b);
        }
        self.plain_sampler = plain_sampler(&self.model, &m)?;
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
        apply_template(&self.model, &content)
    }

    /// The prompt of `obs` through llama.cpp's chat template every time (what
    /// [`LlamaPolicy::prompt_text`] gives; kept to check the template frame).
    pub fn prompt_text_templated(&self, obs: &Observation<'_>) -> Result<String, DecideError> {
        apply_template(&self.model, &obs.turn().with_image_marker(&self.marker)?)
    }

    /// Whether the prompt is assembled from the template's frame instead of calling the template each step.
    pub fn uses_template_frame(&self) -> bool {
        self.frame.is_some()
    }

    /// The mosaic size every observation must have (`model.toml`'s `mosaic`), if any.
    pub fn expected_size(&self) -> Option<(u32, u32)> {
        self.expect_size
    }

    pub(super) fn check_obs(&self, obs: &Observation<'_>) -> Result<(), DecideError> {
        if let Some((w, h)) = self.expect_size {
            if (obs.width(), obs.height()) != (w, h) {
                return Err(DecideError::FrameSize { got_w: obs.width(), got_h: obs.height(), want_w: w, want_h: h });
            }
        }
        Ok(())
    }

    /// The observation's image as the projector takes it: the mosaic itself, or
    /// the stretched square when mmproj.gguf says `aerodpo.image_fit = "stretch"`.
    pub(super) fn fitted<'a>(&self, obs: &Observation<'a>) -> Result<aerodpo_core::Fitted<'a>, DecideError> {
        Ok(self.summary.image_fit.apply(obs.rgb(), obs.width(), obs.height(), self.summary.image_size)?)
    }

    pub(super) fn tokenize(
        &self,
        text: &str,
        add_special: bool,
        image: Option<Image<'_>>,
    ) -> Result<Chunks, DecideError> {
        Ok(self.session.tokenize(text, add_special, image)?)
    }

    /// Evaluates `chunks` from `n_past`; returns the new position and (encode, prefill) ms.
    pub(super) fn eval(&mut self, chunks: &Chunks, n_past: i32, logits: bool) -> Result<(i32, f64, f64), DecideError> {
        let need = n_past as u32 + chunks.total_positions() as u32 + MAX_ACTION_TOKENS as u32;
        if need > self.n_ctx {
            return Err(DecideError::ContextFull { need, n_ctx: self.n_ctx });
        }
        let before = self.session.decoder_ms();
        let t0 = Instant::now();
        let n = self.session.eval_chunks(chunks, n_past, logits)?;
        let after = self.session.decoder_ms();
        let wall = t0.elapsed().as_secs_f64() * 1e3;
        // llama.cpp times its own decoder calls; the rest of the evaluation is the
        // vision encoder (plus negligible glue).
        let dec = after - before;
        let prefill = dec.clamp(0.0, wall);
        Ok((n, wall - prefill, prefill))
    }

    pub(super) fn decode_one(&mut self, tokens: &[i32], n_past: i32) -> Result<(), DecideError> {
        let last = tokens.len().saturating_sub(1);
        Ok(self.session.decode_tokens(tokens, n_past, |i| i == last)?)
    }

    /// The greedy choice under the grammar from the logits of batch row `row`.
    pub(super) fn choose(&self, text: &ActionText, row: i32) -> Result<i32, DecideError> {
        let logits = self.session.logits(row)?;
        let bias = &self.bias;
        self.vocab
            .choose(text, logits, |id| bias.get(&id).copied().unwrap_or(0.0))
            .ok_or_else(|| DecideError::Stuck { text: text.as_str().to_string() })
    }

    pub(super) fn finish(&self, text: &str) -> Result<Decision, DecideError> {
        Decision::parse(text).map_err(|source| DecideError::Parse { text: text.to_string(), source })
    }

    /// The decision of the action text a path decoded, with its timings (the
    /// decision started at `t0`, generation at `t1`) and counts.
    pub(super) fn output(&self, text: &str, t: Stages, c: Counts) -> Result<PolicyOutput, DecideError> {
        let decision = self.finish(text)?;
        Ok(PolicyOutput {
            decision,
            timings: StageTimings {
                tokenize_ms: t.tokenize_ms,
                encode_ms: t.encode_ms,
                prefill_ms: t.prefill_ms,
                decode_ms: t.t1.elapsed().as_secs_f64() * 1e3,
                total_ms: t.t0.elapsed().as_secs_f64() * 1e3,
            },
            prompt_tokens: c.prompt_tokens,
            reused_tokens: c.reused_tokens,
            generated_tokens: self.last_tokens.len() as u32,
            decode_calls: c.decode_calls,
            drafted_tokens: c.drafted_tokens,
            accepted_draft_tokens: c.accepted_draft_tokens,
        })
    }

    /// The tokenized prompt head (the constant template text before the image),
    /// taken out of the cache or tokenized when the head changed. Put it back
    /// with [`LlamaPolicy::keep_head`].
    pub(super) fn take_head(&mut self, head: &str) -> Result<(String, Chunks), DecideError> {
        match self.head_chunks.take() {
            Some((text, chunks)) if text == head => Ok((text, chunks)),
            _ => Ok((head.to_string(), self.tokenize(head, true, None)?)),
        }
    }

    pub(super) fn keep_head(&mut self, head: (String, Chunks)) {
        self.head_chunks = Some(head);
    }
}

/// When a decision's stages started and what the prompt stages took.
pub(super) struct Stages {
    pub t0: Instant,
    pub t1: Instant,
    pub tokenize_ms: f64,
    pub encode_ms: f64,
    pub prefill_ms: f64,
}

/// What a decoding path counted (see [`PolicyOutput`]).
#[derive(Default)]
pub(super) struct Counts {
    pub prompt_tokens: u32,
    pub reused_tokens: u32,
    pub decode_calls: u32,
    pub drafted_tokens: u32,
    pub accepted_draft_tokens: u32,
}

/// Appends `rest` to `joined`; a text chunk at the end of `joined` and one at
/// the start of `rest` are one chunk when the texts are tokenized together.
pub(super) fn join_chunks(joined: &mut Vec<(bool, Vec<i32>, usize)>, mut rest: Vec<(bool, Vec<i32>, usize)>) {
    if let (Some(last), Some(first)) = (joined.last_mut(), rest.first()) {
        if last.0 && first.0 {
            last.1.extend_from_slice(&first.1);
            last.2 += first.2;
            rest.remove(0);
        }
    }
    joined.extend(rest);
}

fn apply_template(model: &Model, content: &str) -> Result<String, DecideError> {
    model.chat_prompt(content).map_err(|e| DecideError::Template(e.to_string()))
}

/// The chat template around the user turn, `(before, after)`, when it is a
/// plain frame: applying it to any user turn gives `before + turn + after`
/// (checked on every direction hint with several descriptions). The prompt is
/// then assembled without calling the template each step. `None` for templates
/// that transform the content.
fn template_frame(model: &Model, marker: &str) -> Option<(String, String)> {
    const PROBE: &str = "\u{1}aerodpo-user-turn\u{1}";
    let whole = apply_template(model, PROBE).ok()?;
    let at = whole.find(PROBE)?;
    let (before, after) = (whole[..at].to_string(), whole[at + PROBE.len()..].to_string());
    for desc in ["a red water tower on a flat roof", "  padded, with <tags> & {braces}  ", "x"] {
        for hint in aerodpo_core::DirectionHint::ALL {
            let content = aerodpo_core::UserTurn::new(hint, desc).ok()?.with_image_marker(marker).ok()?;
            let want = apply_template(model, &content).ok()?;
            if want != format!("{before}{content}{after}") {
                return None;
            }
        }
    }
    Some((before, after))
}

/// The plain path's chain: the logit `bias`, llama.cpp's action grammar, greedy.
fn plain_sampler(model: &Model, bias: &BTreeMap<i32, f32>) -> Result<Sampler, LoadError> {
    let b: Vec<(i32, f32)> = bias.iter().map(|(&t, &v)| (t, v)).collect();
    Sampler::grammar(model, action_gbnf(), ACTION_GBNF_ROOT, &b, true).map_err(|e| match e {
        InferError::Grammar { path, reason } => LoadError::Grammar { path, reason },
        e => e.into(),
    })
}
