//! The llama.cpp context and multimodal projector behind a
//! [`LlamaPolicy`](crate::llama::LlamaPolicy), over `llama-cpp-sys-2`.
//!
//! llama-cpp-2 0.1.160 loads the model, its vocabulary, chat template and
//! grammar sampler, and the runtime keeps using it for those. Its context and
//! `mtmd` types, though, keep their llama.cpp pointers private and its batch
//! carries no embeddings, so three things a decision needs cannot be done
//! through them: decoding the image embeddings together with the text after
//! them in one decoder call, applying several LoRA adapters at once, and
//! reading the vision encoder's output. [`Engine`] owns the context and the
//! projector itself, created from the llama-cpp-2 model, and exposes exactly
//! the calls the policy makes, each one safe.

use crate::gguf::{GgufHeader, TensorInfo};
use llama_cpp_2::model::LlamaModel;
use llama_cpp_sys_2 as sys;
use std::collections::HashMap;
use std::ffi::CString;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::ptr::NonNull;

/// The settings the context and projector are made with.
#[derive(Debug, Clone, Copy)]
pub(crate) struct EngineParams {
    pub n_ctx: u32,
    pub n_batch: u32,
    pub n_threads: i32,
    pub n_threads_batch: i32,
    /// llama.cpp's flash-attention type (−1 auto, 0 off, 1 on).
    pub flash_attn: i32,
    pub type_k: sys::ggml_type,
    pub type_v: sys::ggml_type,
    pub use_gpu: bool,
    /// Whether to prepare input-embedding rows of text tokens (see [`Engine::can_merge`]).
    pub merge_rows: bool,
}

/// Why the engine could not be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub(crate) enum EngineError {
    #[error("the llama-cpp-2 model handle does not match the model it wraps")]
    ModelHandle,
    #[error("llama.cpp could not create the context")]
    Context,
    #[error("mtmd could not load the projector")]
    Projector,
    #[error("llama.cpp could not load the LoRA adapter {0}")]
    Adapter(PathBuf),
    #[error("llama.cpp refused the LoRA adapters")]
    SetAdapters,
    #[error("{0} is not a valid C string")]
    Path(PathBuf),
}

/// The raw llama.cpp model behind a llama-cpp-2 [`LlamaModel`].
///
/// `LlamaModel` is `#[repr(transparent)]` over its (non-null) `llama_model`
/// pointer in the pinned llama-cpp-2 version; the pointer read that way is
/// checked against the wrapper before it is used (parameter count, width,
/// layers, vocabulary), so a different layout is an error, not a bad pointer.
fn model_ptr(model: &LlamaModel) -> Result<*mut sys::llama_model, EngineError> {
    const _: () = assert!(std::mem::size_of::<LlamaModel>() == std::mem::size_of::<*mut sys::llama_model>());
    // SAFETY: `LlamaModel` is exactly one pointer wide (asserted above) and
    // repr(transparent) over `NonNull<llama_model>`; reading it as a pointer
    // reads that field. It is only dereferenced by llama.cpp after the checks.
    let ptr = unsafe { *(model as *const LlamaModel as *const *mut sys::llama_model) };
    if ptr.is_null() {
        return Err(EngineError::ModelHandle);
    }
    // SAFETY: `ptr` is the model's handle if the layout holds; if it did not,
    // the size assertion above would have failed at compile time.
    let ok = unsafe {
        sys::llama_model_n_params(ptr) == model.n_params()
            && sys::llama_model_n_embd(ptr) == model.n_embd()
            && sys::llama_model_n_layer(ptr) as u32 == model.n_layer()
    };
    if ok {
        Ok(ptr)
    } else {
        Err(EngineError::ModelHandle)
    }
}

/// Rows of the text model's `token_embd` read on demand from the GGUF file and
/// converted to f32 by ggml's own row converter (what the decoder's first
/// layer computes for a token), cached per token.
#[derive(Debug)]
struct TokenRows {
    file: std::fs::File,
    /// File offset of row 0.
    start: u64,
    row_bytes: usize,
    n_embd: usize,
    n_vocab: usize,
    /// ggml's converter of the tensor's type (`None`: the rows are f32 already).
    to_float: Option<unsafe extern "C" fn(*const std::ffi::c_void, *mut f32, i64)>,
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
        let float = |t: &TensorInfo| {
            matches!(t.ggml_type as sys::ggml_type, sys::GGML_TYPE_F32 | sys::GGML_TYPE_F16 | sys::GGML_TYPE_BF16)
        };
        if !hdr.tensors.iter().filter(|t| t.dims.len() == 2).all(float) {
            return None;
        }
        let te: &TensorInfo = hdr.tensor("token_embd.weight")?;
        if te.dims.len() != 2 || te.dims[0] as usize != n_embd {
            return None;
        }
        let ty = te.ggml_type as sys::ggml_type;
        let to_float = if ty == sys::GGML_TYPE_F32 {
            None
        } else {
            // SAFETY: ggml's type table is static; unknown types give null.
            Some(unsafe { sys::ggml_get_type_traits(ty).as_ref()? }.to_float?)
        };
        // SAFETY: a pure size computation.
        let row_bytes = unsafe { sys::ggml_row_size(ty, n_embd as i64) };
        let start = hdr.data_start + te.offset;
        let n_vocab = te.dims[1] as usize;
        if start + (row_bytes * n_vocab) as u64 > hdr.file_len {
            return None;
        }
        Some(TokenRows {
            file: std::fs::File::open(path).ok()?,
            start,
            row_bytes,
            n_embd,
            n_vocab,
            to_float,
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
            match self.to_float {
                // SAFETY: `buf` holds one row of `n_embd` values of the tensor's
                // type and `row` has room for `n_embd` floats.
                Some(f) => unsafe { f(self.buf.as_ptr().cast(), row.as_mut_ptr(), self.n_embd as i64) },
                None => {
                    for (d, c) in row.iter_mut().zip(self.buf.chunks_exact(4)) {
                        *d = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                    }
                }
            }
            self.cache.insert(token, row);
        }
        out.extend_from_slice(&self.cache[&token]);
        Ok(())
    }
}

/// Tokenized prompt chunks (text and image), owned.
pub(crate) struct Chunks(NonNull<sys::mtmd_input_chunks>);

/// One chunk, borrowed from its [`Chunks`].
#[derive(Clone, Copy)]
pub(crate) struct Chunk<'a> {
    ptr: *const sys::mtmd_input_chunk,
    _of: std::marker::PhantomData<&'a Chunks>,
}

impl Chunks {
    pub fn len(&self) -> usize {
        // SAFETY: a live chunk list.
        unsafe { sys::mtmd_input_chunks_size(self.0.as_ptr()) }
    }

    pub fn get(&self, i: usize) -> Option<Chunk<'_>> {
        if i >= self.len() {
            return None;
        }
        // SAFETY: `i` is in range; the chunk lives as long as the list.
        let ptr = unsafe { sys::mtmd_input_chunks_get(self.0.as_ptr(), i) };
        (!ptr.is_null()).then_some(Chunk { ptr, _of: std::marker::PhantomData })
    }

    /// Decoder positions all chunks take.
    pub fn total_positions(&self) -> i32 {
        // SAFETY: a live chunk list.
        unsafe { sys::mtmd_helper_get_n_pos(self.0.as_ptr()) }
    }
}

impl Drop for Chunks {
    fn drop(&mut self) {
        // SAFETY: owned, freed once.
        unsafe { sys::mtmd_input_chunks_free(self.0.as_ptr()) }
    }
}

impl<'a> Chunk<'a> {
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
        // SAFETY: a live text chunk; llama.cpp returns its token array and length.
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

/// The decoder context and its two reusable batches (tokens, embedding rows).
struct Ctx {
    ctx: NonNull<sys::llama_context>,
    tokens: sys::llama_batch,
    rows: sys::llama_batch,
}

impl Drop for Ctx {
    fn drop(&mut self) {
        // SAFETY: made in `Engine::new`, freed once.
        unsafe {
            sys::llama_batch_free(self.tokens);
            sys::llama_batch_free(self.rows);
            sys::llama_free(self.ctx.as_ptr());
        }
    }
}

/// The projector (vision encoder).
struct Projector(NonNull<sys::mtmd_context>);

impl Drop for Projector {
    fn drop(&mut self) {
        // SAFETY: made in `Engine::new`, freed once.
        unsafe { sys::mtmd_free(self.0.as_ptr()) }
    }
}

/// Decoder context + projector + reusable batches. See the module docs.
pub(crate) struct Engine {
    mtmd: Projector,
    c: Ctx,
    cap: usize,
    n_embd: usize,
    /// Input embeddings of tokens, where merging image and text is exact.
    token_rows: Option<TokenRows>,
    /// Rows being assembled for the next [`Engine::decode_rows`].
    pending: Vec<f32>,
}

// SAFETY: the engine owns its llama.cpp objects and is used through `&mut self`
// only; llama.cpp contexts are not tied to the thread that made them.
unsafe impl Send for Engine {}

impl Engine {
    /// Creates the context and projector on `model`, applies `adapters`
    /// (path, scale) and prepares batches of `n_batch` entries.
    pub fn new(
        model: &LlamaModel,
        model_path: &Path,
        mmproj: &Path,
        marker: &str,
        adapters: &[(PathBuf, f32)],
        p: EngineParams,
    ) -> Result<Self, EngineError> {
        let mptr = model_ptr(model)?;
        // The width of the decoder's input rows (image embeddings are this wide;
        // wider than the model's width for decoders that take extra image features).
        // SAFETY: the checked model handle.
        let n_embd = unsafe { sys::llama_model_n_embd_inp(mptr) }.max(1);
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
        // SAFETY: `mptr` is the checked model handle; the model outlives the
        // engine (the policy drops the engine first).
        let ctx = NonNull::new(unsafe { sys::llama_init_from_model(mptr, cp) }).ok_or(EngineError::Context)?;
        let c = Ctx {
            ctx,
            // SAFETY: plain allocations, freed with `c`.
            tokens: unsafe { sys::llama_batch_init(p.n_batch as i32, 0, 1) },
            rows: unsafe { sys::llama_batch_init(p.n_batch as i32, n_embd, 1) },
        };
        let mut handles = Vec::with_capacity(adapters.len());
        let mut scales = Vec::with_capacity(adapters.len());
        for (path, scale) in adapters {
            let cs = CString::new(path.as_os_str().as_encoded_bytes()).map_err(|_| EngineError::Path(path.clone()))?;
            // SAFETY: a valid model handle and C string; the adapter is freed
            // with the model.
            let a = unsafe { sys::llama_adapter_lora_init(mptr, cs.as_ptr()) };
            if a.is_null() {
                return Err(EngineError::Adapter(path.clone()));
            }
            handles.push(a);
            scales.push(*scale);
        }
        if !handles.is_empty() {
            // SAFETY: live context and adapters of its model; arrays of equal length.
            let rc = unsafe {
                sys::llama_set_adapters_lora(c.ctx.as_ptr(), handles.as_mut_ptr(), handles.len(), scales.as_mut_ptr())
            };
            if rc != 0 {
                return Err(EngineError::SetAdapters);
            }
        }
        let path = CString::new(mmproj.as_os_str().as_encoded_bytes()).map_err(|_| EngineError::Path(mmproj.into()))?;
        let marker = CString::new(marker).map_err(|_| EngineError::Path(PathBuf::from(marker)))?;
        // SAFETY: default parameters, then plain fields; the strings outlive
        // the call (mtmd copies the marker).
        let mtmd = unsafe {
            let mut mp = sys::mtmd_context_params_default();
            mp.use_gpu = p.use_gpu;
            mp.print_timings = false;
            mp.n_threads = p.n_threads_batch;
            mp.media_marker = marker.as_ptr();
            mp.warmup = false;
            sys::mtmd_init_from_file(path.as_ptr(), mptr, mp)
        };
        let mtmd = Projector(NonNull::new(mtmd).ok_or(EngineError::Projector)?);
        // Merging the text after the image into the image's decoder call feeds
        // the text as embedding rows: exact where the decoder takes plain
        // positions and causal attention over the image (adapters of the token
        // embeddings are refused when the directory is read).
        // SAFETY: a live projector.
        let plain_positions = unsafe {
            !sys::mtmd_decode_use_mrope(mtmd.0.as_ptr())
                && !sys::mtmd_decode_use_non_causal(mtmd.0.as_ptr(), std::ptr::null())
        };
        let token_rows = if p.merge_rows && plain_positions && n_embd == model.n_embd() {
            TokenRows::open(model_path, n_embd as usize)
        } else {
            None
        };
        Ok(Engine { mtmd, c, cap: p.n_batch as usize, n_embd: n_embd as usize, token_rows, pending: Vec::new() })
    }

    /// Whether [`Engine::decode_rows`] can take text as embedding rows.
    pub fn can_merge(&self) -> bool {
        self.token_rows.is_some()
    }

    pub fn supports_vision(&self) -> bool {
        // SAFETY: a live projector.
        unsafe { sys::mtmd_support_vision(self.mtmd.0.as_ptr()) }
    }

    /// Tokenizes `text` (with the image marker where `rgb` goes, if any).
    pub fn tokenize(&self, text: &str, add_special: bool, image: Option<(&[u8], u32, u32)>) -> Result<Chunks, String> {
        let bitmap = match image {
            Some((rgb, w, h)) => {
                if rgb.len() != w as usize * h as usize * 3 {
                    return Err(format!("{} bytes for a {w}×{h} RGB image", rgb.len()));
                }
                // SAFETY: `rgb` holds w·h·3 bytes (checked); mtmd copies them.
                NonNull::new(unsafe { sys::mtmd_bitmap_init(w, h, rgb.as_ptr()) })
                    .ok_or_else(|| "mtmd could not make a bitmap".to_string())
                    .map(Some)?
            }
            None => None,
        };
        // SAFETY: allocation; owned by `Chunks` from here on.
        let chunks =
            Chunks(NonNull::new(unsafe { sys::mtmd_input_chunks_init() }).ok_or("mtmd could not allocate chunks")?);
        let input =
            sys::mtmd_input_text { text: text.as_ptr().cast(), text_len: text.len(), add_special, parse_special: true };
        let bm: Vec<*const sys::mtmd_bitmap> = bitmap.iter().map(|b| b.as_ptr().cast_const()).collect();
        // SAFETY: live projector and chunk list; `input` points into `text`
        // for its length; the bitmap array holds `bm.len()` live bitmaps.
        let rc = unsafe { sys::mtmd_tokenize(self.mtmd.0.as_ptr(), chunks.0.as_ptr(), &input, bm.as_ptr(), bm.len()) };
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

    /// Evaluates `chunks` from position `n_past` (text decoded, images encoded
    /// then decoded), logits for the last position if `logits_last`.
    pub fn eval_chunks(&mut self, chunks: &Chunks, n_past: i32, logits_last: bool) -> Result<i32, String> {
        let mut new_past = 0;
        // SAFETY: live projector, context and chunk list.
        let rc = unsafe {
            sys::mtmd_helper_eval_chunks(
                self.mtmd.0.as_ptr(),
                self.c.ctx.as_ptr(),
                chunks.0.as_ptr(),
                n_past,
                0,
                self.cap as i32,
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

    /// Runs the vision encoder on an image chunk and appends its output
    /// embeddings to the rows of the next [`Engine::decode_rows`].
    pub fn encode_into_rows(&mut self, chunk: Chunk<'_>) -> Result<(), String> {
        if chunk.is_text() {
            return Err("not an image chunk".into());
        }
        // SAFETY: live projector and chunk.
        let rc = unsafe { sys::mtmd_encode_chunk(self.mtmd.0.as_ptr(), chunk.ptr) };
        if rc != 0 {
            return Err(format!("mtmd_encode_chunk returned {rc}"));
        }
        let n = chunk.n_tokens() * self.n_embd;
        // SAFETY: after a successful encode the projector's output holds
        // n_tokens · n_embd floats.
        let out = unsafe { sys::mtmd_get_output_embd(self.mtmd.0.as_ptr()) };
        if out.is_null() {
            return Err("the encoder gave no output".into());
        }
        self.pending.extend_from_slice(unsafe { std::slice::from_raw_parts(out, n) });
        Ok(())
    }

    /// Appends the input embeddings of `tokens` to the pending rows.
    pub fn push_token_rows(&mut self, tokens: &[i32]) -> Result<(), String> {
        let rows = self.token_rows.as_mut().ok_or("this model's text cannot be merged as rows")?;
        for &t in tokens {
            rows.push(t, &mut self.pending).map_err(|e| format!("token_embd: {e}"))?;
        }
        Ok(())
    }

    /// Pending rows.
    pub fn pending_rows(&self) -> usize {
        self.pending.len() / self.n_embd.max(1)
    }

    /// Drops the pending rows.
    pub fn clear_rows(&mut self) {
        self.pending.clear();
    }

    /// Decodes the pending rows from position `pos`, with logits where
    /// `logits(i)` (i = row index); the rows are consumed.
    pub fn decode_rows(&mut self, pos: i32, logits: impl Fn(usize) -> bool) -> Result<(), String> {
        let n = self.pending_rows();
        if n == 0 || n > self.cap {
            self.pending.clear();
            return Err(format!("{n} rows for a batch of {}", self.cap));
        }
        // SAFETY: the batch was made for `cap` rows of `n_embd` floats and one
        // sequence id each; `n ≤ cap`.
        unsafe {
            std::ptr::copy_nonoverlapping(self.pending.as_ptr(), self.c.rows.embd, n * self.n_embd);
            for i in 0..n {
                *self.c.rows.pos.add(i) = pos + i as i32;
                *self.c.rows.n_seq_id.add(i) = 1;
                *(*self.c.rows.seq_id.add(i)) = 0;
                *self.c.rows.logits.add(i) = i8::from(logits(i));
            }
        }
        self.c.rows.n_tokens = n as i32;
        self.pending.clear();
        // SAFETY: a live context and a filled batch.
        let rc = unsafe { sys::llama_decode(self.c.ctx.as_ptr(), self.c.rows) };
        if rc == 0 {
            Ok(())
        } else {
            Err(format!("llama_decode returned {rc}"))
        }
    }

    /// Decodes `tokens` from position `pos`, with logits where `logits(i)`.
    pub fn decode_tokens(&mut self, tokens: &[i32], pos: i32, logits: impl Fn(usize) -> bool) -> Result<(), String> {
        let n = tokens.len();
        if n == 0 || n > self.cap {
            return Err(format!("{n} tokens for a batch of {}", self.cap));
        }
        // SAFETY: the batch was made for `cap` tokens with one sequence id each.
        unsafe {
            for (i, &t) in tokens.iter().enumerate() {
                *self.c.tokens.token.add(i) = t;
                *self.c.tokens.pos.add(i) = pos + i as i32;
                *self.c.tokens.n_seq_id.add(i) = 1;
                *(*self.c.tokens.seq_id.add(i)) = 0;
                *self.c.tokens.logits.add(i) = i8::from(logits(i));
            }
        }
        self.c.tokens.n_tokens = n as i32;
        // SAFETY: a live context and a filled batch.
        let rc = unsafe { sys::llama_decode(self.c.ctx.as_ptr(), self.c.tokens) };
        if rc == 0 {
            Ok(())
        } else {
            Err(format!("llama_decode returned {rc}"))
        }
    }

    /// The logits of batch row `i` of the last call (−1: the last row with logits).
    pub fn logits(&self, i: i32, n_vocab: usize) -> Result<&[f32], String> {
        // SAFETY: a live context; llama.cpp returns null for a row without logits.
        let p = unsafe { sys::llama_get_logits_ith(self.c.ctx.as_ptr(), i) };
        if p.is_null() {
            return Err(format!("no logits for row {i}"));
        }
        // SAFETY: a logits row holds n_vocab floats and lives until the next call.
        Ok(unsafe { std::slice::from_raw_parts(p, n_vocab) })
    }

    /// Forgets the whole cache.
    pub fn clear(&mut self) {
        // SAFETY: a live context.
        unsafe { sys::llama_memory_clear(sys::llama_get_memory(self.c.ctx.as_ptr()), true) }
    }

    /// Forgets positions `from..` of the sequence.
    pub fn forget_from(&mut self, from: i32) -> Result<(), String> {
        // SAFETY: a live context.
        let ok = unsafe { sys::llama_memory_seq_rm(sys::llama_get_memory(self.c.ctx.as_ptr()), 0, from, -1) };
        if ok {
            Ok(())
        } else {
            Err(format!("the cache could not drop positions from {from}"))
        }
    }

    /// Waits for the last call and returns llama.cpp's decoder timers (prompt, generation) in ms.
    pub fn decoder_ms(&self) -> f64 {
        // SAFETY: a live context.
        let d = unsafe {
            sys::llama_synchronize(self.c.ctx.as_ptr());
            sys::llama_perf_context(self.c.ctx.as_ptr())
        };
        d.t_p_eval_ms + d.t_eval_ms
    }
}
