//! What a stop taken by its own probability would give: the model flies routes
//! with its stop refused (where the deployed greedy decoder stops, the best
//! action that is not `00 49 49` is flown instead), and at every step the
//! model's probability of the stop bins `00 49 49` (six digits, each
//! normalised over the digit tokens) is logged with the distance to the target
//! and the hint. Since the flight until the first stop is the same whatever
//! the stop rule, the success of "stop once `log p(stop) ≥ t`" is exact for
//! every threshold `t` from one flight, and so is the greedy decoder's own
//! (its first stop). Prints SR by threshold and writes the log as JSON lines.
//! `cargo run -p aerodpo-trainer --example stop_threshold -- MODEL_DIR SPLIT START N OUT.jsonl`
use aerodpo_core::{ActionBins, Decision, SUCCESS_RADIUS_M};
use aerodpo_sim::{Catalog, Episode, Pilot, Split, Status};
use aerodpo_trainer::{gguf, llama, obs::Observation};
use std::io::Write;

/// Greedy over the action's digits (separators forced, bins at most 98); with
/// `ban_stop`, the last yaw digit of `00 49 4` may not be `9`.
fn choose_digit(tokens: &[u32], logits: &[f32], digits: &[u32; 10], space: u32, ban_stop: bool) -> Option<u32> {
    let pos = tokens.len();
    if pos == 2 || pos == 5 {
        return Some(space);
    }
    if pos >= 8 {
        return None;
    }
    let mut allowed: Vec<usize> = (0..10).collect();
    if pos % 3 == 1 && tokens[pos - 1] == digits[9] {
        allowed.retain(|&k| k != 9);
    }
    let stop_prefix = [digits[0], digits[0], space, digits[4], digits[9], space, digits[4]];
    if ban_stop && pos == 7 && tokens == stop_prefix {
        allowed.retain(|&k| k != 9);
    }
    allowed
        .into_iter()
        .max_by(|&a, &b| logits[digits[a] as usize].total_cmp(&logits[digits[b] as usize]))
        .map(|k| digits[k])
}

fn log_softmax_at(logits: &[f32], ids: &[u32], pick: u32) -> f64 {
    let m = ids.iter().map(|&i| logits[i as usize]).fold(f32::NEG_INFINITY, f32::max);
    let s: f64 = ids.iter().map(|&i| f64::from(logits[i as usize] - m).exp()).sum();
    f64::from(logits[pick as usize] - m) - s.ln()
}

fn bins_of(tokens: &[u32], digits: &[u32; 10]) -> anyhow::Result<ActionBins> {
    let d = |i: usize| digits.iter().position(|&t| t == tokens[i]).map(|k| k as u8).unwrap_or(0);
    ActionBins::new(10 * d(0) + d(1), 10 * d(3) + d(4), 10 * d(6) + d(7)).map_err(anyhow::Error::msg)
}

fn main() -> anyhow::Result<()> {
    let a: Vec<String> = std::env::args().collect();
    if a.len() < 6 {
        anyhow::bail!("usage: stop_threshold MODEL_DIR SPLIT START N OUT.jsonl");
    }
    let dir = std::path::PathBuf::from(&a[1]);
    let split: Split = a[2].parse()?;
    let (start, n): (u32, u32) = (a[3].parse()?, a[4].parse()?);
    // As `eval --episodes`: capped at the split's size.
    let n = n.min(split.len().saturating_sub(start));
    anyhow::ensure!(n > 0, "no routes of split {} from {start} (it has {})", split.name(), split.len());
    let mut out = std::io::BufWriter::new(std::fs::File::create(&a[5])?);
    let mut pilot = aerodpo_trainer::eval::load_pilot(&dir, 96, 1)?;
    let tok = llama::Tokenizer::from_gguf(&dir.join(gguf::MODEL_FILE))?;
    let runner = llama::Gguf::load(&dir.join(gguf::MODEL_FILE), &dir.join(gguf::MMPROJ_FILE), 1)?;
    let mut session = runner.session(512)?;
    let stop_text = tok.tokenize("00 49 49", false);
    anyhow::ensure!(stop_text.len() == 8, "the stop bins are not one token per character: {stop_text:?}");
    let space = stop_text[2];
    let mut digits = [0u32; 10];
    for (k, d) in digits.iter_mut().enumerate() {
        *d = tok.tokenize(&format!("{k}{k} 49 49"), false)[0];
    }
    let cat = Catalog::new();
    // Per episode and step: log p(stop), the distance to the target, whether greedy stops.
    let mut episodes: Vec<Vec<(f64, f32, bool)>> = Vec::new();
    for i in start..start + n {
        let route = cat.route(split, i)?;
        let mut ep = Episode::new(cat.world(route.map), route);
        pilot.reset(&ep);
        let mut steps = Vec::new();
        while !ep.is_done() {
            let g = pilot.decide(&ep)?;
            let obs = Observation::of_episode(&ep, 96)?;
            let mut lp = 0.0;
            session.decode_with(&obs, 8, |t, logits| {
                let next = stop_text[t.len()];
                if t.len() != 2 && t.len() != 5 {
                    let ids: Vec<u32> = if t.len() % 3 == 1 && t[t.len() - 1] == digits[9] {
                        digits[..9].to_vec()
                    } else {
                        digits.to_vec()
                    };
                    lp += log_softmax_at(logits, &ids, next);
                }
                Some(next)
            })?;
            let d = ep.distance_to_target();
            writeln!(
                out,
                "{{\"split\":\"{}\",\"route\":{i},\"step\":{},\"dist\":{d:.2},\"hint\":\"{}\",\"logp_stop\":{lp:.4},\"greedy_stop\":{}}}",
                split.name(),
                ep.steps(),
                ep.hint().name(),
                g.is_stop()
            )?;
            steps.push((lp, d, g.is_stop()));
            let mv = if g.is_stop() {
                let t = session.decode_with(&obs, 8, |t, l| choose_digit(t, l, &digits, space, true))?;
                Decision { bins: bins_of(&t, &digits)?, land: false }
            } else {
                g
            };
            ep.step(&mv);
        }
        let end = match ep.status() {
            Status::Ended(r) => format!("{r:?}"),
            s => format!("{s:?}"),
        };
        writeln!(out, "{{\"split\":\"{}\",\"route\":{i},\"end\":\"{end}\"}}", split.name())?;
        eprintln!("route {i}: {} steps, {end}", ep.steps());
        episodes.push(steps);
    }
    out.flush()?;
    let sr = |stop: &dyn Fn(f64, bool) -> bool| {
        let ok = episodes
            .iter()
            .filter(|s| s.iter().find(|&&(lp, _, g)| stop(lp, g)).is_some_and(|&(_, d, _)| d <= SUCCESS_RADIUS_M))
            .count();
        100.0 * ok as f64 / episodes.len().max(1) as f64
    };
    println!("{} routes of {} from {start}", episodes.len(), split.name());
    println!("greedy's own stop: SR {:.1} %", sr(&|_, g| g));
    for t in [-0.1, -0.2, -0.3, -0.5, -0.7, -1.0, -1.5, -2.0, -3.0, -4.0, -5.0] {
        println!("stop at log p ≥ {t:>5}: SR {:.1} %", sr(&|lp, _| lp >= t));
    }
    Ok(())
}
