//! `aerodpo-fly bench`: decision latency per stage, plain and fast paths, and the
//! ratio to a bare llama-cpp-2 `mtmd` loop on the same prompt.

use super::model_args::ModelArgs;
use aerodpo_runtime::bench::run_bench;
use anyhow::{bail, Result};
use std::collections::BTreeMap;
use std::process::ExitCode;

pub(crate) fn bench(
    model: ModelArgs,
    n: usize,
    warmup: usize,
    view: Option<u32>,
    seed: u64,
    json: bool,
) -> Result<ExitCode> {
    if model.plain {
        bail!("--plain has no meaning for bench: it measures both paths");
    }
    let files = aerodpo_runtime::ModelFiles::discover(&model.model, &BTreeMap::new())?;
    let view = view.or_else(|| files.card.as_ref().and_then(|c| c.mosaic).map(|[w, _]| w)).unwrap_or(96);
    if view == 0 || view > aerodpo_core::frame::MAX_VIEW_SIZE {
        bail!("--view {view} is outside 1..={}", aerodpo_core::frame::MAX_VIEW_SIZE);
    }
    let bar = indicatif::ProgressBar::new((n + warmup) as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {elapsed}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    bar.set_prefix("bench");
    let r = run_bench(&model.model, &model.config(), n, warmup, view, seed, |i, _| bar.set_position(i as u64))?;
    bar.finish_and_clear();
    if json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        let row = |name: &str, q: &aerodpo_runtime::bench::StageQuantiles| {
            println!(
                "{name:<6} total {:>7.3} / {:>7.3}  tokenize {:>6.3} / {:>6.3}  encode {:>6.3} / {:>6.3}  prefill {:>6.3} / {:>6.3}  decode {:>6.3} / {:>6.3}",
                q.total_ms.median, q.total_ms.p90, q.tokenize_ms.median, q.tokenize_ms.p90, q.encode_ms.median,
                q.encode_ms.p90, q.prefill_ms.median, q.prefill_ms.p90, q.decode_ms.median, q.decode_ms.p90
            )
        };
        println!(
            "{} observations of {}×{} px, threads {:?}, flash attention {:?}, KV cache {}/{}, image + text {} (ms, median / p90)",
            r.observations,
            r.mosaic[0],
            r.mosaic[1],
            r.threads,
            r.flash_attn,
            r.kv_cache[0],
            r.kv_cache[1],
            if r.merged_image_text { "in one call" } else { "in two calls" }
        );
        row("plain", &r.plain);
        row("fast", &r.fast);
        println!(
            "bare   total {:>7.3} / {:>7.3}  tokenize {:>6.3} / {:>6.3}  eval {:>6.3} / {:>6.3}  decode {:>6.3} / {:>6.3}",
            r.bare.total_ms.median, r.bare.total_ms.p90, r.bare.tokenize_ms.median, r.bare.tokenize_ms.p90,
            r.bare.eval_ms.median, r.bare.eval_ms.p90, r.bare.decode_ms.median, r.bare.decode_ms.p90
        );
        println!(
            "runtime / bare: plain {:.3} [{:.3}, {:.3}], fast {:.3} [{:.3}, {:.3}] (95 % bootstrap; floor {:.3}: encode + prefill only); fast == plain on {:.1}%",
            r.ratio_plain,
            r.ratio_plain_ci95[0],
            r.ratio_plain_ci95[1],
            r.ratio_fast,
            r.ratio_fast_ci95[0],
            r.ratio_fast_ci95[1],
            r.ratio_fast_floor,
            100.0 * r.agreement
        );
        println!(
            "decoder calls per decision: plain {:.2}, fast {:.2}; {:.2} action tokens; bare greedy == runtime tokens on {:.1}%",
            r.mean_decode_calls[0],
            r.mean_decode_calls[1],
            r.mean_tokens,
            100.0 * r.bare_greedy_agreement
        );
        println!(
            "fast path drafts: {:.2} tokens decoded, {:.2} kept per decision",
            r.mean_drafted_tokens, r.mean_accepted_draft_tokens
        );
    }
    Ok(ExitCode::SUCCESS)
}
