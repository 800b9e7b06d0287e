//! [`Session`]: a decoder context and the projector on a [`Model`], with the
//! operations the project needs — tokenize a prompt with its image, prefill
//! it, read logits, decode tokens or embedding rows, trim the cache, score
//! given texts by teacher forcing, and decode under the action grammar.

use super::error::InferError;
use super::ffi::{self, ContextParams, RawChunk, RawChunks, RawContext, RawProjector};
use super::model::{Adapter, Model};
use super::params::{CacheType, FlashAttention};
use crate::gguf::{GgufHeader, TensorInfo};
use std::collections::HashMap;
use std::os::unix::fs::FileExt;
use std::path::Path;

/// An RGB8 image: pixels, width, height.
pub type Image<'a> = (&'a [u8], u32, u32);

/// The settings of a [`Session`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SessionParams {
    /// Context length, tokens.
    pub n_ctx: u32,
    /// Entries one decoder call takes.
    pub n_batch: u32,
    /// Decoder threads.
    pub n_threads: u32,
    /// Prompt/batch (and vision encoder) threads.
    pub n_threads_batch: u32,
    /// Flash attention in the decoder.
    pub flash_attn: FlashAttention,
    /// Element type of the K cache.
    pub cache_type_k: CacheType,
    /// Element type of the V cache.
    pub cache_type_v: CacheType,
    /// Run the projector on the GPU.
    pub use_gpu: bool,
    /// Prepare input-embedding rows of text tokens (see [`Session::can_merge`]).
    pub merge_rows: bool,
    /// Sequences the cache holds at once. 1 (the default, as the flight runs):
    /// the prompt alone, and [`Session::score`] decodes one text per call.
    /// Above 1 the cache is unified and `score` decodes up to `n_seq_max − 1`
    /// texts per call, each on its own sequence sharing the prompt's cells.
    pub n_seq_max: u32,
}

impl Default for SessionParams {
    fn default() -> Self {
        SessionParams {
            n_ctx: 2048,
            n_batch: 512,
            n_threads: 2,
            n_threads_batch: 2,
            flash_attn: FlashAttention::Auto,
            cache_type_k: CacheType::F16,
            cache_type_v: CacheType::F16,
            use_gpu: false,
            merge_rows: false,
            n_seq_max: 1,
        }
    }
}

/// The media marker the prompt carries where the image goes (mtmd's default).
pub fn image_marker() -> &'static str {
    "<__media__>"
}

/// Rows of the text model's `token_embd` read on demand from the GGUF file and
/// converted to f32 by ggml's own row converter (what the decoder's first
/// layer computes for a token), cached per token.
#[derive(Debug)]
struct TokenRows {
    file: std::fs::File,
    /// File offset of row 0.
    start: u64,
    ty: u32,
    row_bytes: usize,
    n_embd: usize,
    n_vocab: usize,
    cache: HashMap<i32, Box<[f32]>>,
    buf: Vec<u8>,
}

/// The cache holds the template's and the actions' tokens; descriptions change
/// with missions, so it is dropped when it grows past this many rows.
const MAX_CACHED_ROWS: usize = 4096;

impl TokenRows {
    fn open(path: &Path, n_embd: usize) -> Option<Self> {
        let hdr = GgufHeader::read(path).ok()?;
        // ggml's CPU kernels for block-quantized matrices compute a row
        // differently depending on where it sits in a batch (measured: merging
        // moved 2–3 % of the decisions of the tiny model's q8_0 and q4_k_m
        // forms, two calls none), so only decoders whose matrices (the output
        // and a tied embedding included) are all float merge.
        if !hdr.tensors.iter().filter(|t| t.dims.len() == 2).all(|t| ffi::is_float_type(t.ggml_type)) {
            return None;
        }
        let te: &TensorInfo = hdr.tensor("token_embd.weight")?;
        if te.dims.len() != 2 || te.dims[0] as usize != n_embd {
            return None;
        }
        let row_bytes = ffi::row_size(te.ggml_type, n_embd);
        let start = hdr.data_start + te.offset;
        let n_vocab = te.dims[1] as usize;
        if row_bytes == 0 || start + (row_bytes * n_vocab) as u64 > hdr.file_len {
            return None;
        }
        // A type without a converter cannot be merged.
        ffi::row_to_f32(te.ggml_type, &vec![0; row_bytes], &mut vec![0.0; n_embd])?;
        Some(TokenRows {
            file: std::fs::File::open(path).ok()?,
            start,
            ty: te.ggml_type,
            row_bytes,
            n_embd,
            n_vocab,
            cache: HashMap::new(),
            buf: vec![0; row_bytes],
        })
    }

    /// Appends the input embedding of `token` to `out`.
    fn push(&mut self, token: i32, out: &mut Vec<f32>) -> std::io::Result<()> {
        if !self.cache.contains_key(&token) {
            if token < 0 || token as usize >= self.n_vocab {
                return Err(std::io::Error::other(format!("token {token} is outside the vocabulary")));
            }
            if self.cache.len() >= MAX_CACHED_ROWS {
                self.cache.clear();
            }
            self.file.read_exact_at(&mut self.buf, self.start + (token as u64) * self.row_bytes as u64)?;
            let mut row = vec![0f32; self.n_embd].into_boxed_slice();
            ffi::row_to_f32(self.ty, &self.buf, &mut row).ok_or_else(|| std::io::Error::other("row conversion"))?;
            self.cache.insert(token, row);
        }
        out.extend_from_slice(&self.cache[&token]);
        Ok(())
    }
}

/// Tokenized prompt chunks (text and image).
pub struct Chunks(RawChunks);

/// One chunk of [`Chunks`].
#[derive(Clone, Copy)]
pub struct Chunk<'a>(RawChunk<'a>);

impl Chunks {
    /// Chunks.
    pub fn len(&self) -> usize {
        self.0.len()
    }
    /// No chunks.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Chunk `i`.
    pub fn get(&self, i: usize) -> Option<Chunk<'_>> {
        self.0.get(i).map(Chunk)
    }
    /// Decoder positions all chunks take.
    pub fn total_positions(&self) -> i32 {
        self.0.total_positions()
    }
    /// The chunks as (is text, text tokens, token count).
    pub fn flat(&self) -> Vec<(bool, Vec<i32>, usize)> {
        (0..self.len())
            .filter_map(|i| self.get(i))
            .map(|c| (c.is_text(), c.text_tokens().to_vec(), c.n_tokens()))
            .collect()
    }
}

impl<'a> Chunk<'a> {
    /// A text chunk (otherwise an image).
    pub fn is_text(&self) -> bool {
        self.0.is_text()
    }
    /// The text tokens (empty for an image chunk).
    pub fn text_tokens(&self) -> &'a [i32] {
        self.0.text_tokens()
    }
    /// Tokens (text tokens, or image embeddings).
    pub fn n_tokens(&self) -> usize {
        self.0.n_tokens()
    }
}

/// What [`Session::prefill`] evaluated.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Prefill {
    /// The next free position (the prompt's length in positions).
    pub n_past: i32,
    /// Text tokens before the image.
    pub before: Vec<i32>,
    /// Image embeddings.
    pub image_tokens: usize,
    /// Text tokens after the image.
    pub after: Vec<i32>,
}

/// A decoder context and projector on a [`Model`]. See the module docs.
pub struct Session {
    proj: ffi::RawProjector,
    ctx: RawContext,
    model: Model,
    /// Input embeddings of tokens, where merging image and text is exact.
    token_rows: Option<TokenRows>,
    /// Rows being assembled for the next [`Session::decode_rows`].
    pending: Vec<f32>,
    /// Context length, positions.
    n_ctx: u32,
    /// The last [`Session::prefill`]'s length and the logits of its last
    /// position, while the cache still holds that prompt (see [`Session::score`]).
    prefilled: Option<(i32, Vec<f32>)>,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session")
            .field("model", &self.model)
            .field("n_batch", &self.ctx.capacity())
            .finish_non_exhaustive()
    }
}

impl Session {
    /// A context on `model` with `adapters` (adapter, scale) applied and the
    /// projector `mmproj`.
    pub fn new(
        model: &Model,
        mmproj: &Path,
        adapters: &[(Adapter, f32)],
        p: &SessionParams,
    ) -> Result<Self, InferError> {
        let threads = |n: u32| n.clamp(1, i32::MAX as u32) as i32;
        let cp = ContextParams {
            n_ctx: p.n_ctx,
            n_batch: p.n_batch,
            n_threads: threads(p.n_threads),
            n_threads_batch: threads(p.n_threads_batch),
            flash_attn: p.flash_attn.llama(),
            type_k: p.cache_type_k.ggml(),
            type_v: p.cache_type_v.ggml(),
            n_seq_max: p.n_seq_max,
        };
        let raw_adapters: Vec<_> = adapters.iter().map(|(a, s)| (a.raw.clone(), *s)).collect();
        let ctx = RawContext::new(model.raw(), cp, &raw_adapters).map_err(|what| match what {
            "adapters" => InferError::SetAdapters { model: model.path().to_path_buf() },
            _ => InferError::Context {
                path: model.path().to_path_buf(),
                n_ctx: p.n_ctx,
                flash_attn: p.flash_attn,
                cache_k: p.cache_type_k.name(),
                cache_v: p.cache_type_v.name(),
            },
        })?;
        let proj = RawProjector::load(model.raw(), mmproj, image_marker(), p.use_gpu, threads(p.n_threads_batch))
            .ok_or_else(|| InferError::Projector { mmproj: mmproj.to_path_buf(), model: model.path().to_path_buf() })?;
        // Merging the text after the image into the image's decoder call feeds
        // the text as embedding rows: exact where the decoder takes plain
        // positions and causal attention over the image (adapters of the token
        // embeddings are refused when a model directory is read).
        let token_rows = if p.merge_rows && proj.plain_positions() && ctx.row_width() == model.n_embd() as usize {
            TokenRows::open(model.path(), ctx.row_width())
        } else {
            None
        };
        Ok(Session {
            proj,
            ctx,
            model: model.clone(),
            token_rows,
            pending: Vec::new(),
            n_ctx: p.n_ctx,
            prefilled: None,
        })
    }

    /// Context length, positions.
    pub fn n_ctx(&self) -> u32 {
        self.n_ctx
    }

    /// The model.
    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Entries one decoder call takes.
    pub fn batch_capacity(&self) -> usize {
        self.ctx.capacity()
    }

    /// Whether the projector has a vision encoder.
    pub fn supports_vision(&self) -> bool {
        self.proj.supports_vision()
    }

    /// Whether [`Session::push_token_rows`] can take text as embedding rows.
    pub fn can_merge(&self) -> bool {
        self.token_rows.is_some()
    }

    /// Tokenizes `text` (with the image marker where the image goes, if any).
    pub fn tokenize(&self, text: &str, add_special: bool, image: Option<Image<'_>>) -> Result<Chunks, InferError> {
        self.proj.tokenize(text, add_special, image).map(Chunks).map_err(InferError::Tokenize)
    }

    /// Evaluates `chunks` from position `n_past` (text decoded, images encoded
    /// then decoded), logits for the last position if `logits_last`; the next
    /// free position.
    pub fn eval_chunks(&mut self, chunks: &Chunks, n_past: i32, logits_last: bool) -> Result<i32, InferError> {
        self.prefilled = None;
        self.proj.eval_chunks(&mut self.ctx, &chunks.0, n_past, logits_last).map_err(InferError::Eval)
    }

    /// Runs the vision encoder on an image chunk and appends its output rows
    /// to the rows of the next [`Session::decode_rows`].
    pub fn encode_into_rows(&mut self, chunk: Chunk<'_>) -> Result<(), InferError> {
        let out = self.proj.encode(chunk.0).map_err(InferError::Eval)?;
        self.pending.extend_from_slice(out);
        Ok(())
    }

    /// Appends the input embeddings of `tokens` to the pending rows.
    pub fn push_token_rows(&mut self, tokens: &[i32]) -> Result<(), InferError> {
        let rows = self
            .token_rows
            .as_mut()
            .ok_or_else(|| InferError::Eval("this model's text cannot be merged as rows".into()))?;
        for &t in tokens {
            rows.push(t, &mut self.pending).map_err(|e| InferError::Eval(format!("token_embd: {e}")))?;
        }
        Ok(())
    }

    /// Pending rows.
    pub fn pending_rows(&self) -> usize {
        self.pending.len() / self.ctx.row_width()
    }

    /// Drops the pending rows.
    pub fn clear_rows(&mut self) {
        self.pending.clear();
    }

    /// Decodes the pending rows from position `pos`, with logits where
    /// `logits(i)` (i = row index); the rows are consumed.
    pub fn decode_rows(&mut self, pos: i32, logits: impl Fn(usize) -> bool) -> Result<(), InferError> {
        self.prefilled = None;
        let r = self.ctx.decode_rows(&self.pending, pos, logits);
        self.pending.clear();
        r.map_err(|e| InferError::Decode(e.to_string()))
    }

    /// Decodes `tokens` from position `pos`, with logits where `logits(i)`.
    pub fn decode_tokens(
        &mut self,
        tokens: &[i32],
        pos: i32,
        logits: impl Fn(usize) -> bool,
    ) -> Result<(), InferError> {
        self.ctx.decode_tokens(tokens, pos, logits).map_err(|e| InferError::Decode(e.to_string()))
    }

    /// The logits of batch row `i` of the last call (−1: the last row with
    /// logits), one per vocabulary entry.
    pub fn logits(&self, i: i32) -> Result<&[f32], InferError> {
        self.ctx.logits(i).map_err(|e| InferError::Decode(e.to_string()))
    }

    /// Forgets the whole cache.
    pub fn clear(&mut self) {
        self.prefilled = None;
        self.ctx.clear();
    }

    /// Trims the cache to positions `..pos` (what follows is forgotten).
    pub fn trim(&mut self, pos: i32) -> Result<(), InferError> {
        if self.prefilled.as_ref().is_some_and(|(n, _)| pos < *n) {
            self.prefilled = None;
        }
        if self.ctx.forget_from(pos) {
            Ok(())
        } else {
            Err(InferError::Decode(format!("the cache could not drop positions from {pos}")))
        }
    }

    /// Waits for the last call; llama.cpp's decoder timers (prompt + generation), ms.
    pub fn decoder_ms(&self) -> f64 {
        self.ctx.decoder_ms()
    }

    /// Evaluates `prompt` (with the image marker where `image` goes) from an
    /// empty cache, with the logits of its last position.
    pub fn prefill(&mut self, prompt: &str, image: Image<'_>) -> Result<Prefill, InferError> {
        let chunks = self.tokenize(prompt, true, Some(image))?;
        let (mut before, mut after, mut image_tokens) = (Vec::new(), Vec::new(), 0);
        for i in 0..chunks.len() {
            let Some(c) = chunks.get(i) else { continue };
            if !c.is_text() {
                image_tokens += c.n_tokens();
            } else if image_tokens == 0 {
                before.extend_from_slice(c.text_tokens());
            } else {
                after.extend_from_slice(c.text_tokens());
            }
        }
        let need = chunks.total_positions().max(0) as u32;
        if need >= self.n_ctx {
            return Err(InferError::ContextFull { need, n_ctx: self.n_ctx });
        }
        self.clear();
        let n_past = self.eval_chunks(&chunks, 0, true)?;
        self.prefilled = Some((n_past, self.logits(-1)?.to_vec()));
        Ok(Prefill { n_past, before, image_tokens, after })
    }

    /// Teacher-forced log-probabilities after the last [`Session::prefill`]:
    /// for each of `texts` (token ids), the natural-log probability of each of
    /// its tokens given the prompt and the tokens of the text before it. Each
    /// text is decoded after the prompt (logits for every row) and trimmed off
    /// again, so the texts do not see each other and the cache holds the prompt
    /// alone afterwards: scoring again gives the same figures. With
    /// [`SessionParams::n_seq_max`] above 1, up to `n_seq_max − 1` texts share
    /// one decoder call, each on its own sequence over the prompt's cells.
    /// Fails when the cache no longer holds that prompt (cleared, trimmed into
    /// it, or overwritten by another evaluation).
    pub fn score(&mut self, texts: &[&[i32]]) -> Result<Vec<Vec<f32>>, InferError> {
        let Some((n_past, first)) = self.prefilled.take() else {
            return Err(InferError::Decode("score needs a prefilled prompt in the cache".into()));
        };
        let r = if self.ctx.n_seq() > 1 {
            self.score_batched(n_past, &first, texts)
        } else {
            self.score_after(n_past, &first, texts)
        };
        // The cache holds the prompt again whatever happened (a failed call is trimmed too).
        for seq in 1..self.ctx.n_seq() as i32 {
            self.ctx.forget_sequence(seq);
        }
        let trimmed = self.ctx.forget_from(n_past);
        if trimmed {
            self.prefilled = Some((n_past, first));
        }
        r
    }

    /// [`Session::score`] with the texts spread over sequences `1..n_seq`, as
    /// many per decoder call as the sequences and the batch allow.
    fn score_batched(&mut self, n_past: i32, first: &[f32], texts: &[&[i32]]) -> Result<Vec<Vec<f32>>, InferError> {
        let mut out: Vec<Vec<f32>> = Vec::with_capacity(texts.len());
        for &text in texts {
            let lp = match text.first() {
                Some(&t0) => vec![log_softmax_at(first, t0)?],
                None => Vec::new(),
            };
            out.push(lp);
        }
        let seqs = self.ctx.n_seq() as usize - 1;
        let cap = self.batch_capacity();
        let mut pending: Vec<usize> = (0..texts.len()).filter(|&k| texts[k].len() > 1).collect();
        for &k in &pending {
            let n = texts[k].len() - 1;
            if n > cap || n_past as u64 + n as u64 > self.n_ctx as u64 {
                return Err(InferError::Decode(format!(
                    "a text of {} tokens after {n_past} prompt positions does not fit a batch of {cap} and a context of {}",
                    texts[k].len(),
                    self.n_ctx
                )));
            }
        }
        while !pending.is_empty() {
            // The next group: at most one text per sequence, within one batch.
            let mut group = Vec::new();
            let mut rows = 0;
            while let Some(&k) = pending.first() {
                let n = texts[k].len() - 1;
                if group.len() == seqs || rows + n > cap {
                    break;
                }
                group.push(k);
                rows += n;
                pending.remove(0);
            }
            for (j, _) in group.iter().enumerate() {
                let seq = j as i32 + 1;
                if !(self.ctx.forget_sequence(seq) && self.ctx.share_prefix(seq, n_past)) {
                    return Err(InferError::Decode(format!(
                        "the cache could not share the prompt with sequence {seq}"
                    )));
                }
            }
            let runs: Vec<(i32, &[i32])> =
                group.iter().enumerate().map(|(j, &k)| (j as i32 + 1, &texts[k][..texts[k].len() - 1])).collect();
            self.ctx.decode_sequences(&runs, n_past).map_err(|e| InferError::Decode(e.to_string()))?;
            let mut row = 0;
            for &k in &group {
                for &t in &texts[k][1..] {
                    let logits = self.ctx.logits(row).map_err(|e| InferError::Decode(e.to_string()))?;
                    out[k].push(log_softmax_at(logits, t)?);
                    row += 1;
                }
            }
        }
        Ok(out)
    }

    fn score_after(&mut self, n_past: i32, first: &[f32], texts: &[&[i32]]) -> Result<Vec<Vec<f32>>, InferError> {
        let mut out = Vec::with_capacity(texts.len());
        for &text in texts {
            let mut lp = Vec::with_capacity(text.len());
            let Some((&t0, rest)) = text.split_first() else {
                out.push(lp);
                continue;
            };
            lp.push(log_softmax_at(first, t0)?);
            if !rest.is_empty() {
                let n = text.len() - 1;
                if n > self.batch_capacity() || n_past as u64 + n as u64 > self.n_ctx as u64 {
                    return Err(InferError::Decode(format!(
                        "a text of {} tokens after {n_past} prompt positions does not fit a batch of {} and a context of {}",
                        text.len(),
                        self.batch_capacity(),
                        self.n_ctx
                    )));
                }
                if !self.ctx.forget_from(n_past) {
                    return Err(InferError::Decode(format!("the cache could not drop positions from {n_past}")));
                }
                self.ctx.decode_tokens(&text[..n], n_past, |_| true).map_err(|e| InferError::Decode(e.to_string()))?;
                for (i, &t) in rest.iter().enumerate() {
                    let row = self.ctx.logits(i as i32).map_err(|e| InferError::Decode(e.to_string()))?;
                    lp.push(log_softmax_at(row, t)?);
                }
            }
            out.push(lp);
        }
        Ok(out)
    }
}

/// `ln softmax(logits)[token]`, in f64 with the maximum subtracted.
fn log_softmax_at(logits: &[f32], token: i32) -> Result<f32, InferError> {
    let Some(&x) = usize::try_from(token).ok().and_then(|t| logits.get(t)) else {
        return Err(InferError::Decode(format!("token {token} is outside the vocabulary of {}", logits.len())));
    };
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max) as f64;
    let sum: f64 = logits.iter().map(|&l| (l as f64 - max).exp()).sum();
    Ok((x as f64 - max - sum.ln()) as f32)
}
