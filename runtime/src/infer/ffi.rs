//! Every call into llama.cpp, ggml and mtmd that the project makes, over
//! `llama-cpp-sys-2`: the only `unsafe` of the inference layer.
//!
//! Ownership is what keeps each pointer valid, and it is written in the types:
//!
//! * [`RawModel`] owns a `llama_model` (freed on drop).
//! * [`RawAdapter`], [`RawContext`], [`RawProjector`] and [`RawSampler`] each
//!   hold an `Arc<RawModel>` (and a context an `Arc` of every adapter set on
//!   it), so the model outlives everything that points into it whatever the
//!   order a user drops them in.
//! * [`RawChunks`] owns a tokenized prompt; a [`RawChunk`] borrows it.
//! * Slices handed out (logits, chunk tokens, encoder output) are sized by what
//!   this layer knows (the vocabulary, llama.cpp's own counts) and borrow the
//!   object whose next call would overwrite them.
//!
//! `Send` and `Sync` are argued per type below; nothing else here is shared.
//!
//! Longer than the project's ~600-line guide on purpose: it is the one file
//! with `unsafe` for llama.cpp, every wrapper small, so that all of it can be
//! audited in one read.

use llama_cpp_sys_2 as sys;
use std::ffi::{c_char, CStr, CString};
use std::path::Path;
use std::ptr::NonNull;
use std::sync::Arc;

/// A C string of a path or text, or `None` when it holds a NUL byte.
fn c_string(bytes: &[u8]) -> Option<CString> {
    CString::new(bytes).ok()
}

/// A `llama_model` owned by this handle.
#[derive(Debug)]
pub(crate) struct RawModel(NonNull<sys::llama_model>);

// SAFETY: a llama_model is immutable after loading; llama.cpp documents using
// one model from several contexts on several threads, and every accessor used
// here only reads it. Freeing happens once, in `Drop`, when no `Arc` is left.
unsafe impl Send for RawModel {}
// SAFETY: as above: shared access is read-only.
unsafe impl Sync for RawModel {}

impl Drop for RawModel {
    fn drop(&mut self) {
        // SAFETY: loaded in `RawModel::load`, freed once; every object that
        // points into it holds an `Arc<RawModel>` and is gone by now.
        unsafe { sys::llama_model_free(self.0.as_ptr()) }
    }
}

/// Reads a string through a C function that fills a buffer and returns the
/// length it needs (negative on failure).
fn read_c_string(mut fill: impl FnMut(*mut c_char, usize) -> i32) -> Option<String> {
    let mut buf = vec![0u8; 256];
    loop {
        let n = fill(buf.as_mut_ptr().cast(), buf.len());
        if n < 0 {
            return None;
        }
        let n = n as usize;
        if n < buf.len() {
            buf.truncate(n);
            return Some(String::from_utf8_lossy(&buf).into_owned());
        }
        buf.resize(n + 1, 0);
    }
}

impl RawModel {
    /// Loads a GGUF (weights memory-mapped; `vocab_only`: the vocabulary and metadata only).
    pub fn load(path: &Path, n_gpu_layers: u32, vocab_only: bool) -> Option<Self> {
        let p = c_string(path.as_os_str().as_encoded_bytes())?;
        // SAFETY: default parameters, then plain fields.
        let mut mp = unsafe { sys::llama_model_default_params() };
        mp.n_gpu_layers = n_gpu_layers.min(i32::MAX as u32) as i32;
        mp.vocab_only = vocab_only;
        // Mapped, as the runtime always loaded it (llama.cpp's default "auto"
        // may read the weights into buffers of its own instead).
        mp.load_mode = sys::LLAMA_LOAD_MODE_MMAP;
        // SAFETY: a valid C string; llama.cpp returns null on failure.
        NonNull::new(unsafe { sys::llama_model_load_from_file(p.as_ptr(), mp) }).map(RawModel)
    }

    fn ptr(&self) -> *mut sys::llama_model {
        self.0.as_ptr()
    }

    fn vocab(&self) -> *const sys::llama_vocab {
        // SAFETY: a live model; the vocabulary lives as long as the model.
        unsafe { sys::llama_model_get_vocab(self.ptr()) }
    }

    /// Vocabulary size.
    pub fn n_vocab(&self) -> i32 {
        // SAFETY: a live model's vocabulary.
        unsafe { sys::llama_vocab_n_tokens(self.vocab()) }
    }

    /// Width of the decoder.
    pub fn n_embd(&self) -> i32 {
        // SAFETY: a live model.
        unsafe { sys::llama_model_n_embd(self.ptr()) }
    }

    /// Width of the decoder's input rows (image embeddings are this wide).
    pub fn n_embd_inp(&self) -> i32 {
        // SAFETY: a live model.
        unsafe { sys::llama_model_n_embd_inp(self.ptr()) }
    }

    /// Attention heads.
    pub fn n_head(&self) -> i32 {
        // SAFETY: a live model.
        unsafe { sys::llama_model_n_head(self.ptr()) }
    }

    /// Decoder layers.
    pub fn n_layer(&self) -> i32 {
        // SAFETY: a live model.
        unsafe { sys::llama_model_n_layer(self.ptr()) }
    }

    /// Parameters.
    pub fn n_params(&self) -> u64 {
        // SAFETY: a live model.
        unsafe { sys::llama_model_n_params(self.ptr()) }
    }

    /// The context length it was trained with.
    pub fn n_ctx_train(&self) -> i32 {
        // SAFETY: a live model.
        unsafe { sys::llama_model_n_ctx_train(self.ptr()) }
    }

    /// A GGUF metadata value as text.
    pub fn meta_str(&self, key: &str) -> Option<String> {
        let k = c_string(key.as_bytes())?;
        // SAFETY: a live model, a valid key, a buffer of `len` bytes.
        read_c_string(|buf, len| unsafe { sys::llama_model_meta_val_str(self.ptr(), k.as_ptr(), buf, len) })
    }

    /// The default chat template (`tokenizer.chat_template`).
    pub fn chat_template(&self) -> Option<String> {
        // SAFETY: a live model; null asks for the default template; the result
        // is a NUL-terminated string owned by the model (copied here).
        let p = unsafe { sys::llama_model_chat_template(self.ptr(), std::ptr::null()) };
        // SAFETY: non-null: a C string of the model's metadata.
        (!p.is_null()).then(|| unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned())
    }

    /// The bytes a token stands for (`special`: control tokens rendered as their text).
    pub fn piece(&self, token: i32, special: bool) -> Vec<u8> {
        if token < 0 || token >= self.n_vocab() {
            return Vec::new();
        }
        let mut buf = vec![0u8; 32];
        loop {
            // SAFETY: a live vocabulary, a token in range and a buffer of its length.
            let n = unsafe {
                sys::llama_token_to_piece(self.vocab(), token, buf.as_mut_ptr().cast(), buf.len() as i32, 0, special)
            };
            if n >= 0 {
                buf.truncate(n as usize);
                return buf;
            }
            buf.resize((-n) as usize, 0);
        }
    }

    /// Whether a token ends generation.
    pub fn is_eog(&self, token: i32) -> bool {
        // SAFETY: a live vocabulary; llama.cpp range-checks the token.
        token >= 0 && token < self.n_vocab() && unsafe { sys::llama_vocab_is_eog(self.vocab(), token) }
    }

    /// Tokens of `text`.
    pub fn tokenize(&self, text: &[u8], add_special: bool, parse_special: bool) -> Vec<i32> {
        if text.len() > i32::MAX as usize / 2 {
            return Vec::new();
        }
        let mut out = vec![0i32; text.len() + 8];
        loop {
            // SAFETY: a live vocabulary; `text` is read for its length; `out`
            // has room for `out.len()` tokens.
            let n = unsafe {
                sys::llama_tokenize(
                    self.vocab(),
                    text.as_ptr().cast(),
                    text.len() as i32,
                    out.as_mut_ptr(),
                    out.len() as i32,
                    add_special,
                    parse_special,
                )
            };
            if n >= 0 {
                out.truncate(n as usize);
                return out;
            }
            if n == i32::MIN {
                return Vec::new();
            }
            out.resize((-n) as usize, 0);
        }
    }
}

/// Applies a chat template to one user turn (llama.cpp's built-in templates).
pub(crate) fn apply_chat_template(template: &str, role: &str, content: &str, add_assistant: bool) -> Option<String> {
    let (t, r, c) = (c_string(template.as_bytes())?, c_string(role.as_bytes())?, c_string(content.as_bytes())?);
    let msg = sys::llama_chat_message { role: r.as_ptr(), content: c.as_ptr() };
    // SAFETY: valid C strings that outlive the call; one message; a buffer of `len` bytes.
    read_c_string(|buf, len| unsafe {
        sys::llama_chat_apply_template(t.as_ptr(), &msg, 1, add_assistant, buf, len.min(i32::MAX as usize) as i32)
    })
}

/// A LoRA adapter of a [`RawModel`].
#[derive(Debug)]
pub(crate) struct RawAdapter {
    ptr: NonNull<sys::llama_adapter_lora>,
    _model: Arc<RawModel>,
}

// SAFETY: an adapter is read-only after loading (its tensors are used by the
// contexts it is set on); it is freed once, when the last `Arc` goes.
unsafe impl Send for RawAdapter {}
// SAFETY: as above.
unsafe impl Sync for RawAdapter {}

impl RawAdapter {
    pub fn load(model: &Arc<RawModel>, path: &Path) -> Option<Self> {
        let p = c_string(path.as_os_str().as_encoded_bytes())?;
        // SAFETY: a live model and a valid C string; null on failure.
        let ptr = NonNull::new(unsafe { sys::llama_adapter_lora_init(model.ptr(), p.as_ptr()) })?;
        Some(RawAdapter { ptr, _model: model.clone() })
    }
}

impl Drop for RawAdapter {
    fn drop(&mut self) {
        // SAFETY: made in `load`, freed once (llama.cpp also takes it off the
        // model's list); contexts it was set on hold an `Arc` of it, so none is left.
        unsafe { sys::llama_adapter_lora_free(self.ptr.as_ptr()) }
    }
}

/// The settings a context is made with.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ContextParams {
    pub n_ctx: u32,
    pub n_batch: u32,
    pub n_threads: i32,
    pub n_threads_batch: i32,
    /// llama.cpp's flash-attention type (−1 auto, 0 off, 1 on).
    pub flash_attn: i32,
    pub type_k: sys::ggml_type,
    pub type_v: sys::ggml_type,
    /// Sequences the cache holds at once (1: the prompt alone); above 1 the
    /// cache is unified, so a copied prompt shares its cells.
    pub n_seq_max: u32,
}

/// A decoder context with its two reusable batches (tokens, embedding rows).
pub(crate) struct RawContext {
    ctx: NonNull<sys::llama_context>,
    tokens: sys::llama_batch,
    rows: sys::llama_batch,
    cap: usize,
    n_embd_inp: usize,
    n_vocab: usize,
    n_seq: u32,
    _adapters: Vec<Arc<RawAdapter>>,
    _model: Arc<RawModel>,
}

// SAFETY: the context and its batches are owned here and used through
// `&mut self` for every call that changes them; llama.cpp contexts are not tied
// to the thread that made them. Not `Sync`: no shared use is offered.
unsafe impl Send for RawContext {}

impl Drop for RawContext {
    fn drop(&mut self) {
        // SAFETY: made in `RawContext::new`, freed once, before the model and
        // adapters it points into (held by this context).
        unsafe {
            sys::llama_batch_free(self.tokens);
            sys::llama_batch_free(self.rows);
            sys::llama_free(self.ctx.as_ptr());
        }
    }
}

/// Why a context call failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub(crate) enum CallError {
    #[error("{0}")]
    Failed(String),
}

fn failed(s: impl Into<String>) -> CallError {
    CallError::Failed(s.into())
}

impl RawContext {
    /// Creates a context on `model` and sets `adapters` (with their scales).
    pub fn new(
        model: &Arc<RawModel>,
        p: ContextParams,
        adapters: &[(Arc<RawAdapter>, f32)],
    ) -> Result<Self, &'static str> {
        if p.n_batch == 0 || p.n_batch > i32::MAX as u32 {
            return Err("the batch size is out of range");
        }
        // SAFETY: default parameters, then plain fields.
        let mut cp = unsafe { sys::llama_context_default_params() };
        cp.n_ctx = p.n_ctx;
        cp.n_batch = p.n_batch;
        cp.n_ubatch = p.n_batch;
        cp.n_threads = p.n_threads;
        cp.n_threads_batch = p.n_threads_batch;
        cp.no_perf = false;
        cp.flash_attn_type = p.flash_attn as _;
        cp.type_k = p.type_k;
        cp.type_v = p.type_v;
        cp.n_seq_max = p.n_seq_max.max(1);
        cp.kv_unified = p.n_seq_max > 1;
        // SAFETY: a live model (held by the context from here on).
        let ctx = NonNull::new(unsafe { sys::llama_init_from_model(model.ptr(), cp) }).ok_or("context")?;
        let n_embd_inp = model.n_embd_inp().max(1);
        let mut c = RawContext {
            ctx,
            // SAFETY: plain allocations of `n_batch` entries, freed with `c`.
            tokens: unsafe { sys::llama_batch_init(p.n_batch as i32, 0, 1) },
            rows: unsafe { sys::llama_batch_init(p.n_batch as i32, n_embd_inp, 1) },
            cap: p.n_batch as usize,
            n_embd_inp: n_embd_inp as usize,
            n_vocab: model.n_vocab().max(0) as usize,
            n_seq: p.n_seq_max.max(1),
            _adapters: adapters.iter().map(|(a, _)| a.clone()).collect(),
            _model: model.clone(),
        };
        if !adapters.is_empty() {
            let mut handles: Vec<*mut sys::llama_adapter_lora> = adapters.iter().map(|(a, _)| a.ptr.as_ptr()).collect();
            let mut scales: Vec<f32> = adapters.iter().map(|(_, s)| *s).collect();
            // SAFETY: a live context and adapters of its model (held by the
            // context); two arrays of equal length.
            let rc = unsafe {
                sys::llama_set_adapters_lora(c.ctx.as_ptr(), handles.as_mut_ptr(), handles.len(), scales.as_mut_ptr())
            };
            if rc != 0 {
                return Err("adapters");
            }
        }
        c.rows.n_tokens = 0;
        Ok(c)
    }

    /// Entries one decoder call takes.
    pub fn capacity(&self) -> usize {
        self.cap
    }

    /// Width of an embedding row.
    pub fn row_width(&self) -> usize {
        self.n_embd_inp
    }

    /// Decodes `tokens` from position `pos`, with logits where `logits(i)`.
    pub fn decode_tokens(&mut self, tokens: &[i32], pos: i32, logits: impl Fn(usize) -> bool) -> Result<(), CallError> {
        self.decode_runs(&[(0, tokens)], pos, logits)
    }

    /// Sequences the cache holds at once.
    pub fn n_seq(&self) -> u32 {
        self.n_seq
    }

    /// Decodes several token runs in one call, run `k` as sequence `seq` from
    /// position `pos`, every row with logits (rows in the order given).
    pub fn decode_sequences(&mut self, runs: &[(i32, &[i32])], pos: i32) -> Result<(), CallError> {
        self.decode_runs(runs, pos, |_| true)
    }

    /// One decoder call over token runs, each on its sequence from `pos`, with
    /// logits for batch row `i` where `logits(i)`.
    fn decode_runs(
        &mut self,
        runs: &[(i32, &[i32])],
        pos: i32,
        logits: impl Fn(usize) -> bool,
    ) -> Result<(), CallError> {
        let n: usize = runs.iter().map(|(_, t)| t.len()).sum();
        if n == 0 || n > self.cap {
            return Err(failed(format!("{n} tokens for a batch of {}", self.cap)));
        }
        if let Some((seq, _)) = runs.iter().find(|(s, _)| *s < 0 || *s as u32 >= self.n_seq) {
            return Err(failed(format!("sequence {seq} of a cache of {} sequences", self.n_seq)));
        }
        let mut i = 0;
        for &(seq, tokens) in runs {
            for (j, &t) in tokens.iter().enumerate() {
                // SAFETY: the batch was made for `cap` tokens with one sequence
                // id each; `i < n ≤ cap`.
                unsafe {
                    *self.tokens.token.add(i) = t;
                    *self.tokens.pos.add(i) = pos + j as i32;
                    *self.tokens.n_seq_id.add(i) = 1;
                    *(*self.tokens.seq_id.add(i)) = seq;
                    *self.tokens.logits.add(i) = i8::from(logits(i));
                }
                i += 1;
            }
        }
        self.tokens.n_tokens = n as i32;
        // SAFETY: a live context and a filled batch whose sequence ids are
        // below the context's `n_seq_max` (checked above).
        let rc = unsafe { sys::llama_decode(self.ctx.as_ptr(), self.tokens) };
        if rc == 0 {
            Ok(())
        } else {
            Err(failed(format!("llama_decode returned {rc}")))
        }
    }

    /// Makes positions `0..len` of sequence 0 also those of sequence `dst`.
    pub fn share_prefix(&mut self, dst: i32, len: i32) -> bool {
        if dst <= 0 || dst as u32 >= self.n_seq {
            return false;
        }
        // SAFETY: a live context; `dst` is one of its sequences.
        unsafe { sys::llama_memory_seq_cp(sys::llama_get_memory(self.ctx.as_ptr()), 0, dst, 0, len) };
        true
    }

    /// Forgets every position of sequence `seq`.
    pub fn forget_sequence(&mut self, seq: i32) -> bool {
        if seq < 0 || seq as u32 >= self.n_seq {
            return false;
        }
        // SAFETY: a live context; `seq` is one of its sequences.
        unsafe { sys::llama_memory_seq_rm(sys::llama_get_memory(self.ctx.as_ptr()), seq, -1, -1) }
    }

    /// Decodes embedding rows (`rows.len()` a multiple of the row width) from
    /// position `pos`, with logits where `logits(i)`.
    pub fn decode_rows(&mut self, rows: &[f32], pos: i32, logits: impl Fn(usize) -> bool) -> Result<(), CallError> {
        let w = self.n_embd_inp;
        let n = rows.len() / w;
        if n == 0 || n > self.cap || !rows.len().is_multiple_of(w) {
            return Err(failed(format!("{} floats are not 1..={} rows of {w}", rows.len(), self.cap)));
        }
        // SAFETY: the batch was made for `cap` rows of `w` floats and one
        // sequence id each; `n ≤ cap` and `rows` holds `n · w` floats.
        unsafe {
            std::ptr::copy_nonoverlapping(rows.as_ptr(), self.rows.embd, n * w);
            for i in 0..n {
                *self.rows.pos.add(i) = pos + i as i32;
                *self.rows.n_seq_id.add(i) = 1;
                *(*self.rows.seq_id.add(i)) = 0;
                *self.rows.logits.add(i) = i8::from(logits(i));
            }
        }
        self.rows.n_tokens = n as i32;
        // SAFETY: a live context and a filled batch.
        let rc = unsafe { sys::llama_decode(self.ctx.as_ptr(), self.rows) };
        if rc == 0 {
            Ok(())
        } else {
            Err(failed(format!("llama_decode returned {rc}")))
        }
    }

    /// The logits of batch row `i` of the last call (−1: the last row with
    /// logits), one per vocabulary entry.
    pub fn logits(&self, i: i32) -> Result<&[f32], CallError> {
        // SAFETY: a live context; llama.cpp returns null for a row without
        // logits (it range-checks `i` against the last batch).
        let p = unsafe { sys::llama_get_logits_ith(self.ctx.as_ptr(), i) };
        if p.is_null() {
            return Err(failed(format!("no logits for row {i}")));
        }
        // SAFETY: a logits row of this context holds n_vocab floats; the slice
        // borrows `self`, and every call that overwrites it takes `&mut self`.
        Ok(unsafe { std::slice::from_raw_parts(p, self.n_vocab) })
    }

    /// Forgets the whole cache.
    pub fn clear(&mut self) {
        // SAFETY: a live context.
        unsafe { sys::llama_memory_clear(sys::llama_get_memory(self.ctx.as_ptr()), true) }
    }

    /// Forgets positions `from..` of the sequence.
    pub fn forget_from(&mut self, from: i32) -> bool {
        // SAFETY: a live context.
        unsafe { sys::llama_memory_seq_rm(sys::llama_get_memory(self.ctx.as_ptr()), 0, from, -1) }
    }

    /// Waits for the last call; llama.cpp's decoder timers (prompt + generation), ms.
    pub fn decoder_ms(&self) -> f64 {
        // SAFETY: a live context.
        let d = unsafe {
            sys::llama_synchronize(self.ctx.as_ptr());
            sys::llama_perf_context(self.ctx.as_ptr())
        };
        d.t_p_eval_ms + d.t_eval_ms
    }
}

/// The multimodal projector (vision encoder) of a model.
pub(crate) struct RawProjector {
    ptr: NonNull<sys::mtmd_context>,
    n_embd_inp: usize,
    _model: Arc<RawModel>,
}

// SAFETY: owned, used through `&mut self` for encoding and `&self` only for
// tokenizing and queries, which do not change it; not tied to a thread.
unsafe impl Send for RawProjector {}

impl Drop for RawProjector {
    fn drop(&mut self) {
        // SAFETY: made in `RawProjector::load`, freed once, before the model it points into.
        unsafe { sys::mtmd_free(self.ptr.as_ptr()) }
    }
}

impl RawProjector {
    pub fn load(model: &Arc<RawModel>, path: &Path, marker: &str, use_gpu: bool, n_threads: i32) -> Option<Self> {
        let p = c_string(path.as_os_str().as_encoded_bytes())?;
        let m = c_string(marker.as_bytes())?;
        // SAFETY: default parameters, then plain fields; the strings outlive
        // the call (mtmd copies the marker); a live model.
        let ptr = unsafe {
            let mut mp = sys::mtmd_context_params_default();
            mp.use_gpu = use_gpu;
            mp.print_timings = false;
            mp.n_threads = n_threads;
            mp.media_marker = m.as_ptr();
            mp.warmup = false;
            sys::mtmd_init_from_file(p.as_ptr(), model.ptr(), mp)
        };
        Some(RawProjector {
            ptr: NonNull::new(ptr)?,
            n_embd_inp: model.n_embd_inp().max(1) as usize,
            _model: model.clone(),
        })
    }

    pub fn supports_vision(&self) -> bool {
        // SAFETY: a live projector.
        unsafe { sys::mtmd_support_vision(self.ptr.as_ptr()) }
    }

    /// Whether the decoder takes plain positions and causal attention over images.
    pub fn plain_positions(&self) -> bool {
        // SAFETY: a live projector.
        unsafe {
            !sys::mtmd_decode_use_mrope(self.ptr.as_ptr())
                && !sys::mtmd_decode_use_non_causal(self.ptr.as_ptr(), std::ptr::null())
        }
    }

    /// Tokenizes `text` (with the image marker where `rgb` goes, if any).
    pub fn tokenize(
        &self,
        text: &str,
        add_special: bool,
        image: Option<(&[u8], u32, u32)>,
    ) -> Result<RawChunks, String> {
        let bitmap = match image {
            Some((rgb, w, h)) => {
                if rgb.len() != w as usize * h as usize * 3 {
                    return Err(format!("{} bytes for a {w}×{h} RGB image", rgb.len()));
                }
                // SAFETY: `rgb` holds w·h·3 bytes (checked); mtmd copies them.
                Some(
                    NonNull::new(unsafe { sys::mtmd_bitmap_init(w, h, rgb.as_ptr()) })
                        .ok_or_else(|| "mtmd could not make a bitmap".to_string())?,
                )
            }
            None => None,
        };
        // SAFETY: an allocation; owned by `RawChunks` from here on.
        let chunks = unsafe { sys::mtmd_input_chunks_init() };
        let Some(chunks) = NonNull::new(chunks).map(RawChunks) else {
            if let Some(b) = bitmap {
                // SAFETY: made above, not used again.
                unsafe { sys::mtmd_bitmap_free(b.as_ptr()) }
            }
            return Err("mtmd could not allocate chunks".into());
        };
        let input =
            sys::mtmd_input_text { text: text.as_ptr().cast(), text_len: text.len(), add_special, parse_special: true };
        let bm: Vec<*const sys::mtmd_bitmap> = bitmap.iter().map(|b| b.as_ptr().cast_const()).collect();
        // SAFETY: a live projector and chunk list; `input` points into `text`
        // for its length; the array holds `bm.len()` live bitmaps.
        let rc = unsafe { sys::mtmd_tokenize(self.ptr.as_ptr(), chunks.0.as_ptr(), &input, bm.as_ptr(), bm.len()) };
        if let Some(b) = bitmap {
            // SAFETY: made above, no longer used (the chunks hold their own copy).
            unsafe { sys::mtmd_bitmap_free(b.as_ptr()) }
        }
        match rc {
            0 => Ok(chunks),
            1 => Err("the number of images does not match the markers in the prompt".into()),
            2 => Err("the image could not be preprocessed".into()),
            r => Err(format!("mtmd_tokenize returned {r}")),
        }
    }

    /// Evaluates `chunks` from `n_past` on `ctx` (text decoded, images encoded
    /// then decoded), logits for the last position if `logits_last`.
    pub fn eval_chunks(
        &mut self,
        ctx: &mut RawContext,
        chunks: &RawChunks,
        n_past: i32,
        logits_last: bool,
    ) -> Result<i32, String> {
        let mut new_past = 0;
        // SAFETY: a live projector, context and chunk list; the batch size is
        // the context's own.
        let rc = unsafe {
            sys::mtmd_helper_eval_chunks(
                self.ptr.as_ptr(),
                ctx.ctx.as_ptr(),
                chunks.0.as_ptr(),
                n_past,
                0,
                ctx.cap as i32,
                logits_last,
                &mut new_past,
            )
        };
        if rc == 0 {
            Ok(new_past)
        } else {
            Err(format!("mtmd_helper_eval_chunks returned {rc}"))
        }
    }

    /// Runs the vision encoder on an image chunk; its output rows (one per image token).
    pub fn encode(&mut self, chunk: RawChunk<'_>) -> Result<&[f32], String> {
        if chunk.is_text() {
            return Err("not an image chunk".into());
        }
        // SAFETY: a live projector and chunk.
        let rc = unsafe { sys::mtmd_encode_chunk(self.ptr.as_ptr(), chunk.ptr) };
        if rc != 0 {
            return Err(format!("mtmd_encode_chunk returned {rc}"));
        }
        // SAFETY: a live projector.
        let out = unsafe { sys::mtmd_get_output_embd(self.ptr.as_ptr()) };
        if out.is_null() {
            return Err("the encoder gave no output".into());
        }
        // SAFETY: after a successful encode the output holds one row of the
        // decoder's input width per image token; it lives until the next
        // encode, which needs `&mut self`.
        Ok(unsafe { std::slice::from_raw_parts(out, chunk.n_tokens() * self.n_embd_inp) })
    }
}

/// Tokenized prompt chunks (text and image), owned.
pub(crate) struct RawChunks(NonNull<sys::mtmd_input_chunks>);

// SAFETY: an owned heap object, not tied to a thread.
unsafe impl Send for RawChunks {}

impl Drop for RawChunks {
    fn drop(&mut self) {
        // SAFETY: owned, freed once.
        unsafe { sys::mtmd_input_chunks_free(self.0.as_ptr()) }
    }
}

/// One chunk, borrowed from its [`RawChunks`].
#[derive(Clone, Copy)]
pub(crate) struct RawChunk<'a> {
    ptr: *const sys::mtmd_input_chunk,
    _of: std::marker::PhantomData<&'a RawChunks>,
}

impl RawChunks {
    pub fn len(&self) -> usize {
        // SAFETY: a live chunk list.
        unsafe { sys::mtmd_input_chunks_size(self.0.as_ptr()) }
    }

    pub fn get(&self, i: usize) -> Option<RawChunk<'_>> {
        if i >= self.len() {
            return None;
        }
        // SAFETY: `i` is in range; the chunk lives as long as the list.
        let ptr = unsafe { sys::mtmd_input_chunks_get(self.0.as_ptr(), i) };
        (!ptr.is_null()).then_some(RawChunk { ptr, _of: std::marker::PhantomData })
    }

    /// Decoder positions all chunks take.
    pub fn total_positions(&self) -> i32 {
        // SAFETY: a live chunk list.
        unsafe { sys::mtmd_helper_get_n_pos(self.0.as_ptr()) }
    }
}

impl<'a> RawChunk<'a> {
    pub fn is_text(&self) -> bool {
        // SAFETY: a live chunk.
        unsafe { sys::mtmd_input_chunk_get_type(self.ptr) == sys::MTMD_INPUT_CHUNK_TYPE_TEXT }
    }

    /// The text tokens (empty for an image chunk).
    pub fn text_tokens(&self) -> &'a [i32] {
        if !self.is_text() {
            return &[];
        }
        let mut n = 0usize;
        // SAFETY: a live text chunk; mtmd returns its token array and length,
        // which live as long as the chunk list borrowed for 'a.
        unsafe {
            let p = sys::mtmd_input_chunk_get_tokens_text(self.ptr, &mut n);
            if p.is_null() || n == 0 {
                &[]
            } else {
                std::slice::from_raw_parts(p, n)
            }
        }
    }

    /// Tokens (text tokens, or image embeddings).
    pub fn n_tokens(&self) -> usize {
        // SAFETY: a live chunk.
        unsafe { sys::mtmd_input_chunk_get_n_tokens(self.ptr) }
    }
}

/// A llama.cpp sampler chain (logit bias, grammar, greedy).
pub(crate) struct RawSampler {
    ptr: NonNull<sys::llama_sampler>,
    _model: Arc<RawModel>,
}

// SAFETY: an owned heap object (the grammar keeps a pointer to the model's
// vocabulary, which the held `Arc` keeps alive); used through `&mut self`.
unsafe impl Send for RawSampler {}

impl Drop for RawSampler {
    fn drop(&mut self) {
        // SAFETY: made in `RawSampler::new`, freed once (a chain frees its members).
        unsafe { sys::llama_sampler_free(self.ptr.as_ptr()) }
    }
}

/// One candidate token for a sampler: id and logit.
pub(crate) type Candidate = sys::llama_token_data;

/// A candidate with a logit (its probability unset).
pub(crate) fn candidate(id: i32, logit: f32) -> Candidate {
    sys::llama_token_data { id, logit, p: 0.0 }
}

impl RawSampler {
    /// A chain of: logit bias (when `bias` is not empty), the GBNF grammar
    /// `gbnf` from rule `root` (when given), greedy (when `greedy`).
    pub fn new(
        model: &Arc<RawModel>,
        bias: &[(i32, f32)],
        grammar: Option<(&str, &str)>,
        greedy: bool,
    ) -> Result<Self, String> {
        // SAFETY: default parameters; an empty chain owned from here on.
        let chain = unsafe { sys::llama_sampler_chain_init(sys::llama_sampler_chain_default_params()) };
        let s = RawSampler {
            ptr: NonNull::new(chain).ok_or("llama.cpp could not make a sampler chain")?,
            _model: model.clone(),
        };
        if !bias.is_empty() {
            let b: Vec<sys::llama_logit_bias> =
                bias.iter().map(|&(token, bias)| sys::llama_logit_bias { token, bias }).collect();
            // SAFETY: `b` holds `b.len()` entries (copied by llama.cpp).
            let p = unsafe { sys::llama_sampler_init_logit_bias(model.n_vocab(), b.len() as i32, b.as_ptr()) };
            s.add(p)?;
        }
        if let Some((gbnf, root)) = grammar {
            let (g, r) =
                (c_string(gbnf.as_bytes()).ok_or("NUL in grammar")?, c_string(root.as_bytes()).ok_or("NUL in rule")?);
            // SAFETY: a live vocabulary (the model is held) and valid C strings;
            // null when the grammar does not parse.
            let p = unsafe { sys::llama_sampler_init_grammar(model.vocab(), g.as_ptr(), r.as_ptr()) };
            s.add(p).map_err(|_| "llama.cpp could not build the grammar".to_string())?;
        }
        if greedy {
            // SAFETY: a plain allocation.
            s.add(unsafe { sys::llama_sampler_init_greedy() })?;
        }
        Ok(s)
    }

    fn add(&self, p: *mut sys::llama_sampler) -> Result<(), String> {
        if p.is_null() {
            return Err("llama.cpp could not make a sampler".into());
        }
        // SAFETY: a live chain takes ownership of a live sampler.
        unsafe { sys::llama_sampler_chain_add(self.ptr.as_ptr(), p) };
        Ok(())
    }

    /// Applies the chain to `cands`; the index it selected (greedy), if any.
    /// Candidates it rejects get a logit of −∞.
    pub fn apply(&mut self, cands: &mut [Candidate]) -> Option<usize> {
        let mut arr =
            sys::llama_token_data_array { data: cands.as_mut_ptr(), size: cands.len(), selected: -1, sorted: false };
        // SAFETY: a live sampler; `arr` points at `cands` for its length, for the call only.
        unsafe { sys::llama_sampler_apply(self.ptr.as_ptr(), &mut arr) };
        usize::try_from(arr.selected).ok().filter(|&i| i < cands.len())
    }

    pub fn accept(&mut self, token: i32) {
        // SAFETY: a live sampler.
        unsafe { sys::llama_sampler_accept(self.ptr.as_ptr(), token) }
    }

    pub fn reset(&mut self) {
        // SAFETY: a live sampler.
        unsafe { sys::llama_sampler_reset(self.ptr.as_ptr()) }
    }
}

/// ggml element types (`ggml_type`) as the project names them.
pub(crate) type GgmlType = sys::ggml_type;

/// Whether a ggml type is a float type (f32, f16, bf16).
pub(crate) fn is_float_type(ty: u32) -> bool {
    matches!(ty as sys::ggml_type, sys::GGML_TYPE_F32 | sys::GGML_TYPE_F16 | sys::GGML_TYPE_BF16)
}

/// Bytes of one row of `n` values of type `ty`.
pub(crate) fn row_size(ty: u32, n: usize) -> usize {
    // SAFETY: a pure size computation over ggml's static type table.
    unsafe { sys::ggml_row_size(ty as sys::ggml_type, n as i64) }
}

/// ggml's name of a type (`q8_0`, …).
pub(crate) fn type_name(ty: u32) -> String {
    if ty >= sys::GGML_TYPE_COUNT {
        return format!("type#{ty}");
    }
    // SAFETY: ggml's static type table, `ty` in range; null for a removed type.
    let p = unsafe { sys::ggml_type_name(ty as sys::ggml_type) };
    if p.is_null() {
        return format!("type#{ty}");
    }
    // SAFETY: a static NUL-terminated name.
    unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned()
}

/// Converts one row of type `ty` to f32 (ggml's own converter, what its CPU
/// kernels compute for the row); `None` when `bytes` is not exactly one row of
/// `out.len()` values or the type has no converter.
pub(crate) fn row_to_f32(ty: u32, bytes: &[u8], out: &mut [f32]) -> Option<()> {
    if bytes.len() != row_size(ty, out.len()) {
        return None;
    }
    if ty as sys::ggml_type == sys::GGML_TYPE_F32 {
        for (d, c) in out.iter_mut().zip(bytes.chunks_exact(4)) {
            *d = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        }
        return Some(());
    }
    // SAFETY: ggml's static type table; null for an unknown type.
    let traits = unsafe { sys::ggml_get_type_traits(ty as sys::ggml_type).as_ref()? };
    let f = traits.to_float?;
    // SAFETY: `bytes` holds one row of `out.len()` values of the type (checked
    // above) and `out` has room for as many floats.
    unsafe { f(bytes.as_ptr().cast(), out.as_mut_ptr(), out.len() as i64) };
    Some(())
}

/// llama.cpp's log text collected during one [`quantize_file`]. Its log hook
/// is process-global, so quantizations are serialised through this lock.
static QUANTIZE_LOG: std::sync::Mutex<Option<String>> = std::sync::Mutex::new(None);
static QUANTIZE_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Appends llama.cpp's log text to [`QUANTIZE_LOG`].
///
/// # Safety
/// llama.cpp calls it with a NUL-terminated string (or null) valid for the call.
unsafe extern "C" fn collect_log(_level: u32, text: *const c_char, _user: *mut std::ffi::c_void) {
    if text.is_null() {
        return;
    }
    // SAFETY: the caller's contract above.
    let t = unsafe { CStr::from_ptr(text) }.to_string_lossy();
    if let Ok(mut g) = QUANTIZE_LOG.lock() {
        if let Some(buf) = g.as_mut() {
            buf.push_str(&t);
        }
    }
}

/// Discards llama.cpp's log text.
///
/// # Safety
/// Reads nothing.
unsafe extern "C" fn silent_log(_level: u32, _text: *const c_char, _user: *mut std::ffi::c_void) {}

/// `llama_model_quantize` of `input` into `output` to file type `ftype` on
/// `threads` threads: llama.cpp's return code and its log text of the call.
/// The caller initialises the backend first (it points the log at `tracing`).
pub(crate) fn quantize_file(input: &Path, output: &Path, ftype: u32, threads: u32) -> Result<(u32, String), String> {
    let c_in = c_string(input.as_os_str().as_encoded_bytes()).ok_or("the input path holds a NUL byte")?;
    let c_out = c_string(output.as_os_str().as_encoded_bytes()).ok_or("the output path holds a NUL byte")?;
    let _g = QUANTIZE_LOCK.lock().unwrap_or_else(|p| p.into_inner());
    *QUANTIZE_LOG.lock().unwrap_or_else(|p| p.into_inner()) = Some(String::new());
    // SAFETY: plain C calls; the parameters come from llama.cpp's own defaults
    // and the strings outlive the call; the log hook only appends to a
    // mutex-guarded buffer and is silenced again before the lock is released.
    let rc = unsafe {
        sys::llama_log_set(Some(collect_log), std::ptr::null_mut());
        let mut p = sys::llama_model_quantize_default_params();
        p.ftype = ftype as _;
        p.nthread = threads.min(i32::MAX as u32) as i32;
        let rc = sys::llama_model_quantize(c_in.as_ptr(), c_out.as_ptr(), &p);
        sys::llama_log_set(Some(silent_log), std::ptr::null_mut());
        rc
    };
    let log = QUANTIZE_LOG.lock().unwrap_or_else(|p| p.into_inner()).take().unwrap_or_default();
    Ok((rc, log))
}
