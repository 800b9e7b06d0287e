//! What the levers beyond llama-cpp-2's safe API would buy a decision, measured
//! with raw `llama-cpp-sys-2` calls on one model directory.
//!
//! ```sh
//! cargo run -p aerodpo-runtime --example prefill_levers -- models/aerodpo-tiny-sft --threads 2 --n 60
//! ```
//!
//! Two levers beyond what llama-cpp-2's safe types do; the runtime's engine
//! (`src/engine.rs`) took the second, merged with the drafts of its fast path:
//!
//! * **pool** — a persistent threadpool (`llama_attach_threadpool`) instead of
//!   the threads ggml creates and joins in every graph computation; paused while
//!   the vision encoder runs on its own threads (a polling pool beside it slows
//!   both).
//! * **merged** — the image embeddings and the text after them in one decoder
//!   call (the text as rows of `token_embd`), instead of one call per chunk.
//!
//! Each observation's prompt and action tokens come from the runtime's fast path;
//! every variant evaluates that prompt and decodes those tokens, on one raw
//! context, in rotation. Printed: median milliseconds per decision and the ratio
//! to `bare` (what `mtmd_helper_eval_chunks` + one call per token gives, i.e. the
//! bench's bare loop). `fast-like` adds what the fast path does besides: the
//! prompt head stays in the KV cache and the last token is not decoded.
//!
//! Only for models whose decoder uses plain positions (not M-RoPE) and causal
//! attention over the image, with an F16 or F32 `token_embd` (the tiny models).

use aerodpo_core::UserTurn;
use aerodpo_runtime::bench::synthetic_observations;
use aerodpo_runtime::gguf::GgufHeader;
use aerodpo_runtime::llama::{LlamaConfig, LlamaPolicy};
use aerodpo_runtime::policy::{Observation, Policy};
use anyhow::{bail, ensure, Context, Result};
use clap::Parser;
use llama_cpp_sys_2 as sys;
use std::ffi::CString;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser)]
struct Args {
    /// Model directory (model.gguf + mmproj.gguf).
    model: PathBuf,
    /// Threads of the decoder and the vision encoder.
    #[arg(long, default_value_t = 2)]
    threads: i32,
    /// Synthetic observations (each measured once per variant after a warm-up round).
    #[arg(long, default_value_t = 60)]
    n: usize,
    /// Poll level of the persistent pool (0: sleep at once; ggml's default is 50).
    #[arg(long, default_value_t = 50)]
    poll: u32,
}

/// Raw llama.cpp objects (never freed: the process ends after measuring).
struct Raw {
    ctx: *mut sys::llama_context,
    /// A second context on the same model for `fast-like`, whose head stays cached.
    ctx_fast: *mut sys::llama_context,
    /// The context the next call uses, and whether the pool is attached to it.
    cur: std::cell::Cell<(*mut sys::llama_context, bool)>,
    mtmd: *mut sys::mtmd_context,
    pool: *mut sys::ggml_threadpool,
    token_embd: Vec<f32>,
    n_embd: usize,
}

struct Chunks(*mut sys::mtmd_input_chunks);

impl Drop for Chunks {
    fn drop(&mut self) {
        // SAFETY: created by `mtmd_input_chunks_init`, freed once.
        unsafe { sys::mtmd_input_chunks_free(self.0) }
    }
}

impl Raw {
    fn tokenize(&self, prompt: &str, rgb: &[u8], w: u32, h: u32) -> Result<Chunks> {
        let text = CString::new(prompt)?;
        // SAFETY: the bitmap copies `rgb` (w·h·3 bytes, checked by the caller) and is freed after tokenizing.
        unsafe {
            let bm = sys::mtmd_bitmap_init(w, h, rgb.as_ptr());
            let chunks = Chunks(sys::mtmd_input_chunks_init());
            let t = sys::mtmd_input_text {
                text: text.as_ptr(),
                text_len: prompt.len(),
                add_special: true,
                parse_special: true,
            };
            let bms = [bm as *const sys::mtmd_bitmap];
            let rc = sys::mtmd_tokenize(self.mtmd, chunks.0, &t, bms.as_ptr(), 1);
            sys::mtmd_bitmap_free(bm);
            ensure!(rc == 0, "mtmd_tokenize returned {rc}");
            Ok(chunks)
        }
    }

    /// One decoder call over `rows` (embeddings) or `tokens`, from position `pos`, logits for the last.
    fn ctx(&self) -> *mut sys::llama_context {
        self.cur.get().0
    }

    fn decode(&self, tokens: &[i32], rows: &[f32], pos: i32) -> Result<()> {
        let n = if rows.is_empty() { tokens.len() } else { rows.len() / self.n_embd };
        let embd = if rows.is_empty() { 0 } else { self.n_embd as i32 };
        // SAFETY: the batch holds `n` entries (token or embedding rows), filled in full before decoding.
        unsafe {
            let mut b = sys::llama_batch_init(n as i32, embd, 1);
            if rows.is_empty() {
                std::ptr::copy_nonoverlapping(tokens.as_ptr(), b.token, n);
            } else {
                std::ptr::copy_nonoverlapping(rows.as_ptr(), b.embd, rows.len());
            }
            for i in 0..n {
                *b.pos.add(i) = pos + i as i32;
                *b.n_seq_id.add(i) = 1;
                **b.seq_id.add(i) = 0;
                *b.logits.add(i) = i8::from(i + 1 == n);
            }
            b.n_tokens = n as i32;
            let rc = sys::llama_decode(self.ctx(), b);
            sys::llama_batch_free(b);
            ensure!(rc == 0, "llama_decode returned {rc}");
        }
        Ok(())
    }

    fn decode_each(&self, tokens: &[i32], pos: i32) -> Result<()> {
        for (i, &t) in tokens.iter().enumerate() {
            self.decode(&[t], &[], pos + i as i32)?;
        }
        Ok(())
    }

    /// Uses `ctx` for the next calls, with the pool attached or not.
    fn select(&self, ctx: *mut sys::llama_context, pool: bool) {
        let (prev, had) = self.cur.get();
        // SAFETY: the pool outlives the contexts' use of it; detaching restores ggml's own threads.
        unsafe {
            if had {
                sys::llama_detach_threadpool(prev);
                sys::ggml_threadpool_pause(self.pool);
            }
            if pool {
                sys::ggml_threadpool_resume(self.pool);
                sys::llama_attach_threadpool(ctx, self.pool, self.pool);
            }
        }
        self.cur.set((ctx, pool));
    }

    /// `mtmd_helper_eval_chunks`, then one call per token: the bench's bare loop.
    fn bare(&self, prompt: &str, rgb: &[u8], w: u32, h: u32, tokens: &[i32]) -> Result<f64> {
        let t0 = Instant::now();
        let chunks = self.tokenize(prompt, rgb, w, h)?;
        let mut n_past = 0;
        // SAFETY: valid context, projector and chunks.
        unsafe {
            sys::llama_memory_clear(sys::llama_get_memory(self.ctx()), true);
            let rc = sys::mtmd_helper_eval_chunks(self.mtmd, self.ctx(), chunks.0, 0, 0, 512, true, &mut n_past);
            ensure!(rc == 0, "mtmd_helper_eval_chunks returned {rc}");
        }
        self.decode_each(tokens, n_past)?;
        Ok(t0.elapsed().as_secs_f64() * 1e3)
    }

    /// The head as its own call (or kept: `head` holds its length), then the image
    /// embeddings and the following text as one call, then one call per token.
    fn merged(&self, prompt: &str, rgb: &[u8], w: u32, h: u32, tokens: &[i32], head: &mut Option<i32>) -> Result<f64> {
        let t0 = Instant::now();
        let chunks = self.tokenize(prompt, rgb, w, h)?;
        let mut rows: Vec<f32> = Vec::with_capacity(256 * self.n_embd);
        let mut pos = None;
        // SAFETY: chunk pointers come from `chunks`, alive for this call; the
        // encoder's output holds n_tokens · n_embd floats after a successful encode.
        unsafe {
            let mem = sys::llama_get_memory(self.ctx());
            let pooled = self.cur.get().1;
            for i in 0..sys::mtmd_input_chunks_size(chunks.0) {
                let ch = sys::mtmd_input_chunks_get(chunks.0, i);
                let text = sys::mtmd_input_chunk_get_type(ch) == sys::MTMD_INPUT_CHUNK_TYPE_TEXT;
                let mut nt = 0usize;
                if text && pos.is_none() {
                    let tp = sys::mtmd_input_chunk_get_tokens_text(ch, &mut nt);
                    let n_head = match *head {
                        Some(n) => n,
                        None => {
                            sys::llama_memory_clear(mem, true);
                            self.decode(std::slice::from_raw_parts(tp, nt), &[], 0)?;
                            nt as i32
                        }
                    };
                    *head = Some(n_head);
                    sys::llama_memory_seq_rm(mem, 0, n_head, -1);
                    pos = Some(n_head);
                } else if text {
                    let tp = sys::mtmd_input_chunk_get_tokens_text(ch, &mut nt);
                    for &t in std::slice::from_raw_parts(tp, nt) {
                        let o = t as usize * self.n_embd;
                        rows.extend_from_slice(&self.token_embd[o..o + self.n_embd]);
                    }
                } else {
                    ensure!(pos.is_some(), "the prompt does not start with text");
                    if pooled {
                        sys::ggml_threadpool_pause(self.pool);
                    }
                    let rc = sys::mtmd_encode_chunk(self.mtmd, ch);
                    if pooled {
                        sys::ggml_threadpool_resume(self.pool);
                    }
                    ensure!(rc == 0, "mtmd_encode_chunk returned {rc}");
                    let n = sys::mtmd_input_chunk_get_n_tokens(ch);
                    rows.extend_from_slice(std::slice::from_raw_parts(
                        sys::mtmd_get_output_embd(self.mtmd),
                        n * self.n_embd,
                    ));
                }
            }
        }
        let pos = pos.context("the prompt has no text before the image")?;
        self.decode(&[], &rows, pos)?;
        self.decode_each(tokens, pos + (rows.len() / self.n_embd) as i32)?;
        Ok(t0.elapsed().as_secs_f64() * 1e3)
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() -> Result<()> {
    let a = Args::parse();
    ensure!(a.threads >= 1 && a.n >= 1, "--threads and --n must be at least 1");
    let cfg = LlamaConfig {
        n_threads: Some(a.threads as u32),
        n_threads_batch: Some(a.threads as u32),
        ..Default::default()
    };
    let mut policy = LlamaPolicy::load(&a.model, &cfg)?;
    let obs = synthetic_observations(7, a.n, 96);
    let mut items = Vec::with_capacity(obs.len());
    for o in &obs {
        let turn = UserTurn::new(o.hint, o.description)?;
        let ob = Observation::new(&o.rgb, o.width, o.height, &turn)?;
        policy.decide(&ob)?;
        let tokens: Vec<i32> = policy.last_tokens().iter().map(|t| t.0).collect();
        ensure!(!tokens.is_empty(), "the fast path produced no token");
        items.push((policy.prompt_text(&ob)?, tokens));
    }
    let files = policy.files().clone();
    drop(policy);

    let hdr = GgufHeader::read(&files.model)?;
    let te = hdr.tensor("token_embd.weight").context("model.gguf has no token_embd.weight")?.clone();
    let (n_embd, n_vocab) = (te.dims[0] as usize, te.dims[1] as usize);
    let bytes = std::fs::read(&files.model)?;
    let start = (hdr.data_start + te.offset) as usize;
    let mut token_embd = vec![0f32; n_embd * n_vocab];
    match te.ggml_type {
        0 => {
            let raw = bytes.get(start..start + 4 * token_embd.len()).context("token_embd past the end")?;
            for (d, c) in token_embd.iter_mut().zip(raw.chunks_exact(4)) {
                *d = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            }
        }
        1 => {
            let raw = bytes.get(start..start + 2 * token_embd.len()).context("token_embd past the end")?;
            let halves: Vec<u16> = raw.chunks_exact(2).map(|c| u16::from_le_bytes([c[0], c[1]])).collect();
            // SAFETY: `halves` and `token_embd` both hold n_embd · n_vocab elements.
            unsafe { sys::ggml_fp16_to_fp32_row(halves.as_ptr(), token_embd.as_mut_ptr(), token_embd.len() as i64) };
        }
        t => bail!("token_embd.weight has ggml type {t}; this probe reads F32 and F16 only"),
    }

    let mpath = CString::new(files.model.to_str().context("model path is not UTF-8")?)?;
    let ppath = CString::new(files.mmproj.to_str().context("mmproj path is not UTF-8")?)?;
    // SAFETY: plain llama.cpp setup; every pointer is checked before use.
    let raw = unsafe {
        let model = sys::llama_model_load_from_file(mpath.as_ptr(), sys::llama_model_default_params());
        ensure!(!model.is_null(), "llama.cpp could not load {}", files.model.display());
        let mut cp = sys::llama_context_default_params();
        (cp.n_ctx, cp.n_batch, cp.n_ubatch) = (2048, 512, 512);
        (cp.n_threads, cp.n_threads_batch) = (a.threads, a.threads);
        let ctx = sys::llama_init_from_model(model, cp);
        let ctx_fast = sys::llama_init_from_model(model, cp);
        ensure!(!ctx.is_null() && !ctx_fast.is_null(), "no context");
        let mut mp = sys::mtmd_context_params_default();
        (mp.use_gpu, mp.print_timings, mp.warmup, mp.n_threads) = (false, false, false, a.threads);
        let mtmd = sys::mtmd_init_from_file(ppath.as_ptr(), model, mp);
        ensure!(!mtmd.is_null(), "mtmd could not load {}", files.mmproj.display());
        ensure!(!sys::mtmd_decode_use_mrope(mtmd), "this probe handles plain positions only");
        ensure!(
            !sys::mtmd_decode_use_non_causal(mtmd, std::ptr::null()),
            "this probe handles causal image attention only"
        );
        let mut tpp = sys::ggml_threadpool_params_default(a.threads);
        tpp.poll = a.poll;
        let pool = sys::ggml_threadpool_new(&mut tpp);
        ensure!(!pool.is_null(), "no threadpool");
        sys::ggml_threadpool_pause(pool);
        Raw { ctx, ctx_fast, cur: std::cell::Cell::new((ctx, false)), mtmd, pool, token_embd, n_embd }
    };

    let names = ["bare", "bare+pool", "merged", "merged+pool", "fast-like"];
    let mut t: Vec<Vec<f64>> = vec![Vec::new(); names.len()];
    let mut kept = None;
    for round in 0..2 {
        for (k, (prompt, tokens)) in items.iter().enumerate() {
            let o = &obs[k];
            let (rgb, w, h) = (&o.rgb, o.width, o.height);
            for j in 0..names.len() {
                // Rotate the order: whoever runs first after another observation pays cold caches.
                let v = (j + k) % names.len();
                raw.select(if v == 4 { raw.ctx_fast } else { raw.ctx }, v % 2 == 1 || v == 4);
                let ms = match v {
                    0 | 1 => raw.bare(prompt, rgb, w, h, tokens)?,
                    2 | 3 => raw.merged(prompt, rgb, w, h, tokens, &mut None)?,
                    _ => raw.merged(prompt, rgb, w, h, &tokens[..tokens.len() - 1], &mut kept)?,
                };
                if round == 1 {
                    t[v].push(ms);
                }
            }
        }
    }
    raw.select(raw.ctx, false);
    let bare = median(t[0].clone());
    println!("{} observations, {} threads, pool poll {}", items.len(), a.threads, a.poll);
    for (n, v) in names.iter().zip(t) {
        let m = median(v);
        println!("{n:>12}: {m:7.3} ms  ({:.3} × bare)", m / bare);
    }
    Ok(())
}
