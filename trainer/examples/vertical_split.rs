//! Where a model's vertical choice goes when it flies forward: the model flies
//! test routes; at every state where it moves forward, its distribution over the
//! two-digit down bin `DD` (given its own `FF ` prefix) is computed in full, and
//! three vertical classes are compared: climb (bins 0..=44, ≥ 0.5 m up), level
//! (45..=53) and descend (54..=98). Greedy decoding picks a bin digit by digit;
//! a class whose mass is spread over several first digits can hold more
//! probability than level and still lose to it. Prints, by the teacher's class
//! at that state, the model's greedy class, the class holding the most mass and
//! the class of the distribution's median bin.
//! `cargo run -p aerodpo-trainer --example vertical_split -- MODEL_DIR [ROUTES] [SPLIT] [LOOKAHEAD] [OVERHEAD]`
use aerodpo_sim::{Catalog, Episode, Pilot, ReactiveExpert, Split};
use aerodpo_trainer::{gguf, llama, obs::Observation};
use std::collections::BTreeMap;

fn class_of_bin(bin: usize) -> usize {
    match bin {
        0..=44 => 0,
        45..=53 => 1,
        _ => 2,
    }
}

const CLASS: [&str; 3] = ["climb", "level", "descend"];

fn softmax(logits: &[f32], ids: &[u32]) -> Vec<f64> {
    let m = ids.iter().map(|&i| logits[i as usize]).fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f64> = ids.iter().map(|&i| f64::from(logits[i as usize] - m).exp()).collect();
    let s: f64 = e.iter().sum();
    e.into_iter().map(|x| x / s).collect()
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = std::path::PathBuf::from(args.get(1).expect("MODEL_DIR"));
    let n: u32 = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(30);
    let split: Split = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(Split::Seen);
    let lookahead: f32 = args.get(4).map(|s| s.parse()).transpose()?.unwrap_or(15.0);
    let overhead: f32 = args.get(5).map(|s| s.parse()).transpose()?.unwrap_or(3.0);
    let mut teacher = ReactiveExpert::with_lookahead(lookahead)
        .and_then(|e| e.with_overhead_landing(overhead))
        .map_err(anyhow::Error::msg)?;
    let mut pilot = aerodpo_trainer::eval::load_pilot(&dir, 96, 1)?;
    let tok = llama::Tokenizer::from_gguf(&dir.join(gguf::MODEL_FILE))?;
    let runner = llama::Gguf::load(&dir.join(gguf::MODEL_FILE), &dir.join(gguf::MMPROJ_FILE), 1)?;
    let mut session = runner.session(512)?;
    let digits: Vec<u32> = (0..10).map(|k| tok.tokenize(&format!("{k}{k} 49 49"), false)[0]).collect();
    let cat = Catalog::new();
    // (teacher class, greedy class, most-mass class, median bin's class) → count;
    // and mass sums by teacher class.
    let mut table = BTreeMap::<(usize, usize, usize, usize), u32>::new();
    let mut mass = [[0f64; 3]; 3];
    let mut count = [0u32; 3];
    for i in 0..n {
        let route = cat.route(split, i)?;
        let mut ep = Episode::new(cat.world(route.map), route);
        pilot.reset(&ep);
        while !ep.is_done() {
            let d = pilot.decide(&ep)?;
            let t = teacher.decide(&ep)?;
            if !d.is_stop() && !t.is_stop() && d.bins.forward > 9 && t.action().forward_m >= 0.5 {
                let obs = Observation::of_episode(&ep, 96)?;
                let text = d.to_string();
                let forced: Vec<u32> = tok.tokenize(&text, false)[..3].to_vec();
                let (first, rest) = session.branch_logits(&obs, &forced, &digits)?;
                let p1 = softmax(&first, &digits);
                let mut classes = [0f64; 3];
                let mut bins = [0f64; 99];
                for (a, row) in rest.iter().enumerate() {
                    let allowed = if a == 9 { &digits[..9] } else { &digits[..] };
                    let p2 = softmax(row, allowed);
                    for (b, q) in p2.iter().enumerate() {
                        classes[class_of_bin(10 * a + b)] += p1[a] * q;
                        bins[10 * a + b] = p1[a] * q;
                    }
                }
                let mut acc = 0.0;
                let median = bins.iter().position(|p| {
                    acc += p;
                    acc >= 0.5
                });
                let med = class_of_bin(median.unwrap_or(98));
                let tc = class_of_bin(usize::from(t.bins.down));
                let gc = class_of_bin(usize::from(d.bins.down));
                let mc = (0..3).max_by(|&x, &y| classes[x].total_cmp(&classes[y])).expect("three classes");
                *table.entry((tc, gc, mc, med)).or_default() += 1;
                for c in 0..3 {
                    mass[tc][c] += classes[c];
                }
                count[tc] += 1;
            }
            ep.step(&d);
        }
    }
    println!("forward states where both move forward, over {n} {} routes", split.name());
    for tc in 0..3 {
        if count[tc] == 0 {
            continue;
        }
        let m: Vec<String> =
            (0..3).map(|c| format!("{} {:.3}", CLASS[c], mass[tc][c] / f64::from(count[tc]))).collect();
        println!("teacher {:>8}: {} states, mean model mass {}", CLASS[tc], count[tc], m.join(", "));
    }
    println!("(teacher, greedy, most mass, median bin) → states:");
    for ((tc, gc, mc, med), c) in &table {
        println!("  {:>8} {:>8} {:>8} {:>8} {c}", CLASS[*tc], CLASS[*gc], CLASS[*mc], CLASS[*med]);
    }
    Ok(())
}
