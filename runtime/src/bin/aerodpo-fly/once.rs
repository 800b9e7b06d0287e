//! `aerodpo-fly once`: one decision on a mosaic PNG with per-stage timings.

use super::model_args::ModelArgs;
use aerodpo_core::{DirectionHint, UserTurn};
use aerodpo_runtime::frames::{FrameSource, PngFrameSource};
use aerodpo_runtime::{LlamaPolicy, Observation, Policy};
use anyhow::{anyhow, Result};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

pub(crate) fn once(model: ModelArgs, image: PathBuf, object: String, bearing_deg: f64, json: bool) -> Result<ExitCode> {
    let mut src = PngFrameSource::open(&image)?;
    let hint = DirectionHint::from_bearing_deg(bearing_deg)?;
    let turn = UserTurn::new(hint, &object)?;
    let mut policy = LlamaPolicy::load(&model.model, &model.config())?;
    let out = src
        .latest(Duration::ZERO, |view| {
            let obs = Observation::from_frame(view, &turn);
            policy.decide(&obs)
        })?
        .ok_or_else(|| anyhow!("{} yielded no frame", image.display()))??;
    let a = out.decision.action();
    let pieces: Vec<String> =
        policy.last_tokens().iter().map(|&t| String::from_utf8_lossy(&policy.piece(t)).into_owned()).collect();
    if json {
        let v = serde_json::json!({
            "decision": out.decision.to_string(),
            "bins": out.decision.bins,
            "land": out.decision.land,
            "stop": out.decision.is_stop(),
            "action": a,
            "hint": hint.text().trim_end(),
            "tokens": policy.last_tokens().to_vec(),
            "pieces": pieces,
            "timings_ms": out.timings,
            "prompt_tokens": out.prompt_tokens,
            "generated_tokens": out.generated_tokens,
            "decode_calls": out.decode_calls,
            "drafted_tokens": out.drafted_tokens,
            "accepted_draft_tokens": out.accepted_draft_tokens,
            "decode": policy.mode(),
            "threads": policy.threads(),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        let t = out.timings;
        println!("decision  {}", out.decision);
        println!(
            "action    forward {:.2} m, down {:.2} m, yaw {:.3} rad{}",
            a.forward_m,
            a.down_m,
            a.yaw_rad,
            if out.decision.is_stop() { " (stop)" } else { "" }
        );
        println!("hint      {:?}", hint.text());
        println!("tokens    {pieces:?}");
        println!(
            "timings   tokenize {:.2} ms, encode {:.2} ms, prefill {:.2} ms, decode {:.2} ms, total {:.2} ms",
            t.tokenize_ms, t.encode_ms, t.prefill_ms, t.decode_ms, t.total_ms
        );
    }
    Ok(ExitCode::SUCCESS)
}
