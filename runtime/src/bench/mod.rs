//! The latency benchmark behind `aerodpo-fly bench`, and the seeded synthetic
//! observations it (and the tests) use.
//!
//! For each observation: the plain path, the bare llama-cpp-2 `mtmd` loop on the
//! same prompt and the same tokens (its own llama-cpp-2 context, see [`bare`]), and the fast
//! path (a second policy on the same files, so its KV prefix survives between
//! observations), in an order that rotates from one observation to the next.
//! Reported: median and p90 per stage, and `runtime / bare` of the median totals.

mod bare;

use crate::llama::{DecideError, DecodeMode, LlamaConfig, LlamaPolicy, LoadError};
use crate::policy::{Observation, Policy, StageTimings};
use aerodpo_core::{DirectionHint, UserTurn};
pub use bare::{BareError, BareLoop, BareModel, BareTimings};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::path::Path;

/// Object descriptions used for synthetic observations.
pub const DESCRIPTIONS: [&str; 8] = [
    "a red water tower on a flat roof",
    "a white delivery van parked by the curb",
    "a blue shipping container next to a crane",
    "a yellow taxi at the street corner",
    "a green dome on top of a tall building",
    "a small park with a fountain",
    "a black car in the parking lot",
    "a tall antenna mast with red lights",
];

/// One synthetic observation (owned).
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticObs {
    /// RGB8 mosaic.
    pub rgb: Vec<u8>,
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    /// Hint.
    pub hint: DirectionHint,
    /// Description.
    pub description: &'static str,
}

/// A structured random mosaic: a sky-to-ground gradient with boxes ("buildings")
/// in the front view, and blocks with roads in the down view.
pub fn random_mosaic(rng: &mut ChaCha8Rng, view: u32) -> Vec<u8> {
    let (w, h) = (view as usize, 2 * view as usize);
    let mut px = vec![0u8; w * h * 3];
    let sky = [rng.gen_range(90..200u8), rng.gen_range(120..220u8), rng.gen_range(180..255u8)];
    let ground = [rng.gen_range(40..120u8), rng.gen_range(40..120u8), rng.gen_range(30..90u8)];
    let horizon = rng.gen_range(w / 4..3 * w / 4);
    for y in 0..w {
        for x in 0..w {
            let c = if y < horizon { sky } else { ground };
            let t = (y * 40 / w) as u8;
            let i = (y * w + x) * 3;
            px[i] = c[0].saturating_sub(t);
            px[i + 1] = c[1].saturating_sub(t);
            px[i + 2] = c[2].saturating_sub(t / 2);
        }
    }
    let rect = |px: &mut [u8], y0: usize, y1: usize, x0: usize, x1: usize, c: [u8; 3]| {
        for y in y0..y1.min(h) {
            for x in x0..x1.min(w) {
                let i = (y * w + x) * 3;
                px[i..i + 3].copy_from_slice(&c);
            }
        }
    };
    for _ in 0..rng.gen_range(2..7) {
        let bw = rng.gen_range(w / 12..w / 3).max(1);
        let x0 = rng.gen_range(0..w);
        let top = rng.gen_range(w / 8..horizon.max(w / 8 + 1));
        let c = [rng.gen(), rng.gen(), rng.gen()];
        rect(&mut px, top, w, x0, x0 + bw, c);
    }
    // Down view: ground colour, a road grid and roofs.
    rect(&mut px, w, h, 0, w, ground);
    let road = [rng.gen_range(60..110u8); 3];
    let rx = rng.gen_range(0..w);
    let ry = rng.gen_range(w..h);
    rect(&mut px, w, h, rx, rx + w / 10 + 1, road);
    rect(&mut px, ry, ry + w / 10 + 1, 0, w, road);
    for _ in 0..rng.gen_range(3..9) {
        let s = rng.gen_range(w / 10..w / 4).max(1);
        let x0 = rng.gen_range(0..w);
        let y0 = rng.gen_range(w..h);
        rect(&mut px, y0, y0 + s, x0, x0 + s, [rng.gen(), rng.gen(), rng.gen()]);
    }
    px
}

/// `n` seeded observations of `view`-sized views with random hints and descriptions.
pub fn synthetic_observations(seed: u64, n: usize, view: u32) -> Vec<SyntheticObs> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| SyntheticObs {
            rgb: random_mosaic(&mut rng, view),
            width: view,
            height: 2 * view,
            hint: DirectionHint::ALL[rng.gen_range(0..DirectionHint::ALL.len())],
            description: DESCRIPTIONS[rng.gen_range(0..DESCRIPTIONS.len())],
        })
        .collect()
}

/// Median and p90 of one quantity, ms.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Quantiles {
    /// Median.
    pub median: f64,
    /// 90th percentile.
    pub p90: f64,
}

/// Median and p90 of a sample (nearest rank).
pub fn quantiles(v: &[f64]) -> Quantiles {
    if v.is_empty() {
        return Quantiles::default();
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let at = |q: f64| s[((q * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1];
    Quantiles { median: at(0.5), p90: at(0.9) }
}

/// Per-stage quantiles of a path.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageQuantiles {
    /// Template + tokenize + image preprocessing.
    pub tokenize_ms: Quantiles,
    /// Vision encoder.
    pub encode_ms: Quantiles,
    /// Prompt prefill.
    pub prefill_ms: Quantiles,
    /// Action decoding.
    pub decode_ms: Quantiles,
    /// Whole decision.
    pub total_ms: Quantiles,
}

fn stage_quantiles(t: &[StageTimings]) -> StageQuantiles {
    let q = |f: fn(&StageTimings) -> f64| quantiles(&t.iter().map(f).collect::<Vec<_>>());
    StageQuantiles {
        tokenize_ms: q(|t| t.tokenize_ms),
        encode_ms: q(|t| t.encode_ms),
        prefill_ms: q(|t| t.prefill_ms),
        decode_ms: q(|t| t.decode_ms),
        total_ms: q(|t| t.total_ms),
    }
}

/// Quantiles of the bare loop.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct BareQuantiles {
    /// Tokenize + preprocessing.
    pub tokenize_ms: Quantiles,
    /// Encode + prefill.
    pub eval_ms: Quantiles,
    /// Generation.
    pub decode_ms: Quantiles,
    /// Whole.
    pub total_ms: Quantiles,
}

/// The benchmark result (`aerodpo-fly bench --json`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BenchReport {
    /// Model directory.
    pub model: String,
    /// Observations measured (after warm-up).
    pub observations: usize,
    /// Mosaic size.
    pub mosaic: [u32; 2],
    /// Threads (decoder, batch).
    pub threads: [u32; 2],
    /// Flash attention as asked for (both paths and the bare loop share the context).
    pub flash_attn: crate::llama::FlashAttention,
    /// KV cache element types (K, V).
    pub kv_cache: [&'static str; 2],
    /// Whether the fast path decoded the image, the text after it and the draft
    /// in one call ([`LlamaPolicy::merges_text_with_image`]).
    pub merged_image_text: bool,
    /// Plain path.
    pub plain: StageQuantiles,
    /// Fast path.
    pub fast: StageQuantiles,
    /// Bare llama-cpp-2 mtmd loop.
    pub bare: BareQuantiles,
    /// Median plain total / median bare total.
    pub ratio_plain: f64,
    /// Median fast total / median bare total.
    pub ratio_fast: f64,
    /// 95 % interval of `ratio_plain` over the observations (paired percentile
    /// bootstrap, see [`ratio_interval`]): how far this run's ratio could move on
    /// other observations of the same machine state.
    pub ratio_plain_ci95: [f64; 2],
    /// 95 % interval of `ratio_fast` (as `ratio_plain_ci95`).
    pub ratio_fast_ci95: [f64; 2],
    /// Median of the fast path's image encode + prompt prefill / median bare
    /// total: the ratio the fast path would reach if tokenizing and decoding the
    /// action cost nothing (the evaluation of the image and the text after it
    /// is the same work in every path; the fast path's prefill includes the draft
    /// decoded with the text after the image).
    pub ratio_fast_floor: f64,
    /// Fraction of observations where the fast path gave the plain path's decision.
    pub agreement: f64,
    /// Mean action tokens per decision.
    pub mean_tokens: f64,
    /// Mean decoder calls per decision: plain, fast.
    pub mean_decode_calls: [f64; 2],
    /// Mean prompt positions reused from the KV cache by the fast path.
    pub mean_reused_tokens: f64,
    /// Mean draft tokens (earlier actions) the fast path decoded per decision.
    pub mean_drafted_tokens: f64,
    /// Mean draft tokens it kept (greedy decoding confirmed them) per decision.
    pub mean_accepted_draft_tokens: f64,
    /// Fraction of observations where the bare loop's unconstrained greedy picks
    /// were exactly the runtime's tokens (then end of generation).
    pub bare_greedy_agreement: f64,
}

/// Resamples of [`ratio_interval`].
pub const BOOTSTRAP_RESAMPLES: usize = 1000;

/// The 95 % percentile-bootstrap interval of `median(num) / median(den)`,
/// resampling observations with their pair (`num[i]` and `den[i]` were measured
/// on the same observation, back to back): `BOOTSTRAP_RESAMPLES` resamples
/// drawn from a generator seeded with `seed`. `[NaN, NaN]` for empty or
/// unequal inputs.
pub fn ratio_interval(num: &[f64], den: &[f64], seed: u64) -> [f64; 2] {
    if num.is_empty() || num.len() != den.len() {
        return [f64::NAN, f64::NAN];
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = num.len();
    let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
    let mut ratios: Vec<f64> = (0..BOOTSTRAP_RESAMPLES)
        .map(|_| {
            for k in 0..n {
                let i = rng.gen_range(0..n);
                a[k] = num[i];
                b[k] = den[i];
            }
            quantiles(&a).median / quantiles(&b).median
        })
        .collect();
    ratios.sort_by(f64::total_cmp);
    let at = |q: f64| ratios[((q * ratios.len() as f64) as usize).min(ratios.len() - 1)];
    [at(0.025), at(0.975)]
}

/// Why the benchmark failed.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    /// Loading failed.
    #[error(transparent)]
    Load(#[from] LoadError),
    /// A decision failed.
    #[error(transparent)]
    Decide(#[from] DecideError),
    /// The bare loop failed.
    #[error(transparent)]
    Bare(#[from] BareError),
    /// Bad arguments.
    #[error("{0}")]
    Args(String),
}

/// Runs the benchmark: `warmup` + `n` observations of `view`-px views.
pub fn run_bench(
    dir: &Path,
    cfg: &LlamaConfig,
    n: usize,
    warmup: usize,
    view: u32,
    seed: u64,
    mut progress: impl FnMut(usize, usize),
) -> Result<BenchReport, BenchError> {
    if n == 0 {
        return Err(BenchError::Args("need at least one observation".into()));
    }
    let mut plain = LlamaPolicy::load(dir, &LlamaConfig { mode: DecodeMode::Plain, ..cfg.clone() })?;
    let mut fast = LlamaPolicy::load(dir, &LlamaConfig { mode: DecodeMode::Fast, ..cfg.clone() })?;
    plain.set_expected_size(None);
    fast.set_expected_size(None);
    let mut bare_model = BareModel::load(&plain)?;
    let mut bare = bare_model.open()?;
    let obs = synthetic_observations(seed, warmup + n, view);
    let (mut tp, mut tf, mut tb) = (Vec::new(), Vec::new(), Vec::<BareTimings>::new());
    let (mut agree, mut toks, mut calls_p, mut calls_f, mut reused) = (0usize, 0usize, 0usize, 0usize, 0usize);
    let (mut drafted, mut accepted) = (0usize, 0usize);
    let mut greedy_agree = 0usize;
    for (i, o) in obs.iter().enumerate() {
        let turn = UserTurn::new(o.hint, o.description).map_err(DecideError::from)?;
        let ob = Observation::new(&o.rgb, o.width, o.height, &turn).map_err(|e| BenchError::Args(e.to_string()))?;
        // The order rotates so that no path always runs right after another
        // one's caches were warmed (plain and bare read the same mapped weights); the bare
        // loop never runs first (it needs the action tokens), which if anything
        // favours it.
        let prompt = plain.prompt_text(&ob)?;
        let (p, b, f) = match i % 4 {
            0 => {
                let p = plain.decide(&ob)?;
                let tokens = plain.last_tokens().to_vec();
                let b = bare.run(&prompt, &ob, &tokens)?;
                (p, b, fast.decide(&ob)?)
            }
            1 => {
                let f = fast.decide(&ob)?;
                let tokens = fast.last_tokens().to_vec();
                let b = bare.run(&prompt, &ob, &tokens)?;
                (plain.decide(&ob)?, b, f)
            }
            2 => {
                let p = plain.decide(&ob)?;
                let tokens = plain.last_tokens().to_vec();
                let f = fast.decide(&ob)?;
                (p, bare.run(&prompt, &ob, &tokens)?, f)
            }
            _ => {
                let f = fast.decide(&ob)?;
                let p = plain.decide(&ob)?;
                let tokens = plain.last_tokens().to_vec();
                (p, bare.run(&prompt, &ob, &tokens)?, f)
            }
        };
        progress(i + 1, obs.len());
        if i < warmup {
            continue;
        }
        tp.push(p.timings);
        tf.push(f.timings);
        tb.push(b);
        agree += usize::from(p.decision == f.decision);
        toks += p.generated_tokens as usize;
        calls_p += p.decode_calls as usize;
        calls_f += f.decode_calls as usize;
        reused += f.reused_tokens as usize;
        drafted += f.drafted_tokens as usize;
        accepted += f.accepted_draft_tokens as usize;
        greedy_agree += usize::from(b.greedy_agrees);
    }
    let bq = |f: fn(&BareTimings) -> f64| quantiles(&tb.iter().map(f).collect::<Vec<_>>());
    let bare = BareQuantiles {
        tokenize_ms: bq(|t| t.tokenize_ms),
        eval_ms: bq(|t| t.eval_ms),
        decode_ms: bq(|t| t.decode_ms),
        total_ms: bq(|t| t.total_ms),
    };
    let (plain_q, fast_q) = (stage_quantiles(&tp), stage_quantiles(&tf));
    let totals = |t: &[StageTimings]| t.iter().map(|t| t.total_ms).collect::<Vec<_>>();
    let bare_totals: Vec<f64> = tb.iter().map(|t| t.total_ms).collect();
    let m = n as f64;
    Ok(BenchReport {
        model: dir.display().to_string(),
        observations: n,
        mosaic: [view, 2 * view],
        threads: {
            let (a, b) = plain.threads();
            [a, b]
        },
        flash_attn: cfg.flash_attn,
        kv_cache: [cfg.cache_type_k.name(), cfg.cache_type_v.name()],
        merged_image_text: fast.merges_text_with_image(),
        ratio_plain: plain_q.total_ms.median / bare.total_ms.median,
        ratio_fast: fast_q.total_ms.median / bare.total_ms.median,
        ratio_plain_ci95: ratio_interval(&totals(&tp), &bare_totals, seed),
        ratio_fast_ci95: ratio_interval(&totals(&tf), &bare_totals, seed.wrapping_add(1)),
        ratio_fast_floor: quantiles(&tf.iter().map(|t| t.encode_ms + t.prefill_ms).collect::<Vec<_>>()).median
            / bare.total_ms.median,
        plain: plain_q,
        fast: fast_q,
        bare,
        agreement: agree as f64 / m,
        mean_tokens: toks as f64 / m,
        mean_decode_calls: [calls_p as f64 / m, calls_f as f64 / m],
        mean_reused_tokens: reused as f64 / m,
        mean_drafted_tokens: drafted as f64 / m,
        mean_accepted_draft_tokens: accepted as f64 / m,
        bare_greedy_agreement: greedy_agree as f64 / m,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_nearest_rank() {
        let v: Vec<f64> = (1..=10).map(f64::from).collect();
        assert_eq!(quantiles(&v), Quantiles { median: 5.0, p90: 9.0 });
        assert_eq!(quantiles(&[3.0]), Quantiles { median: 3.0, p90: 3.0 });
        assert_eq!(quantiles(&[]), Quantiles::default());
    }

    #[test]
    fn ratio_interval_brackets_the_ratio_and_narrows_with_more_observations() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        // Paired totals: the numerator 0.9 × the denominator, with noise.
        let draw = |rng: &mut ChaCha8Rng, n: usize| -> (Vec<f64>, Vec<f64>) {
            (0..n)
                .map(|_| {
                    let d = 9.0 + rng.gen_range(-1.0..1.0);
                    (0.9 * d + rng.gen_range(-0.3..0.3), d)
                })
                .unzip()
        };
        let (n20, d20) = draw(&mut rng, 20);
        let (n400, d400) = draw(&mut rng, 400);
        let point = |n: &[f64], d: &[f64]| quantiles(n).median / quantiles(d).median;
        let small = ratio_interval(&n20, &d20, 1);
        let large = ratio_interval(&n400, &d400, 1);
        for (ci, p) in [(small, point(&n20, &d20)), (large, point(&n400, &d400))] {
            assert!(ci[0] <= p && p <= ci[1], "{ci:?} does not hold the ratio {p}");
        }
        assert!(large[0] < 0.9 && 0.9 < large[1], "{large:?} misses the true ratio 0.9");
        assert!(large[1] - large[0] < small[1] - small[0], "{large:?} is not narrower than {small:?}");
        assert_eq!(ratio_interval(&n20, &d20, 1), small, "seeded");
        assert!(ratio_interval(&[], &[], 1)[0].is_nan());
        assert!(ratio_interval(&[1.0], &[1.0, 2.0], 1)[1].is_nan());
    }

    #[test]
    fn synthetic_observations_are_seeded() {
        let a = synthetic_observations(7, 3, 32);
        let b = synthetic_observations(7, 3, 32);
        assert_eq!(a, b);
        assert_ne!(a[0].rgb, a[1].rgb);
        assert_eq!(a[0].rgb.len(), 32 * 64 * 3);
        assert_ne!(synthetic_observations(8, 1, 32)[0].rgb, a[0].rgb);
    }
}
