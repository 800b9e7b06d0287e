//! Which direction hints the stops of a demonstration directory come with: per
//! hint, the expert's own stops, relabelled stops (learner, near-target,
//! perturbed and start states), the expert's moves and relabelled moves. A hint
//! that is rare among the moves but common among the stops predicts a landing
//! by itself (see `sft --stop-hints` and `--balance-hints`).
//!
//! `cargo run -p aerodpo-trainer --example hint_stops -- DEMOS_DIR [DEMOS_DIR …]`
use aerodpo_core::DirectionHint;
use aerodpo_trainer::demos;

fn main() -> anyhow::Result<()> {
    let dirs: Vec<String> = std::env::args().skip(1).collect();
    if dirs.is_empty() {
        anyhow::bail!("usage: hint_stops DEMOS_DIR [DEMOS_DIR …]");
    }
    for d in &dirs {
        let samples = demos::read_dir(std::path::Path::new(d))?;
        // [expert stops, relabelled stops, expert moves, relabelled moves] per hint.
        let mut n = [[0usize; 4]; DirectionHint::ALL.len()];
        for s in &samples {
            let i = usize::from(demos::hint_index(s.hint));
            n[i][usize::from(!s.is_landing()) * 2 + usize::from(s.perturbed)] += 1;
        }
        println!("{d}: {} samples", samples.len());
        println!(
            "  {:15} {:>12} {:>16} {:>12} {:>16}",
            "hint", "expert stops", "relabelled stops", "expert moves", "relabelled moves"
        );
        for (h, c) in DirectionHint::ALL.iter().zip(n) {
            println!("  {:15} {:>12} {:>16} {:>12} {:>16}", h.name(), c[0], c[1], c[2], c[3]);
        }
    }
    Ok(())
}
