//! Can the image pathway learn at all? Trains a model on [`SquareTask`] (one
//! coloured square in one of 3 × 3 cells of a grey view, answered by its cell;
//! only the image tells it) and prints the training loss and the held-out
//! accuracy every 50 steps. `--save` writes the result as a checkpoint that
//! `aerodpo-train sft --init` can start from.
//!
//! `cargo run -p aerodpo-trainer --example image_pathway -- --config configs/small.toml --steps 400`
use aerodpo_trainer::obs::{MosaicView, SquareTask};
use aerodpo_trainer::{checkpoint, config::ModelConfig, init, llama::Tokenizer, sft, train};
use candle_core::Device;
use clap::Parser;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;

#[derive(Parser, Debug)]
struct Args {
    /// Model config (TOML).
    #[arg(long)]
    config: PathBuf,
    /// Start from this checkpoint instead of a seeded initialisation.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Optimiser steps.
    #[arg(long, default_value_t = 400)]
    steps: u64,
    /// Smallest square side, px.
    #[arg(long, default_value_t = 16)]
    min_square: usize,
    /// Largest square side, px.
    #[arg(long, default_value_t = 16)]
    max_square: usize,
    /// `front`, `down` or `both` (then the answer also names the view).
    #[arg(long, default_value = "front")]
    view: String,
    /// Squares of six colours instead of red only.
    #[arg(long)]
    any_colour: bool,
    /// Squares of other colours beside the one the description names.
    #[arg(long, default_value_t = 0)]
    distractors: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Seed of the initialisation.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Write the trained model here as a checkpoint.
    #[arg(long)]
    save: Option<PathBuf>,
    /// Put the instruction before the image (the model contract has it after).
    #[arg(long)]
    text_first: bool,
}

fn main() -> anyhow::Result<()> {
    let a = Args::parse();
    let in_view = match a.view.as_str() {
        "front" => Some(MosaicView::Front),
        "down" => Some(MosaicView::Down),
        "both" => None,
        v => anyhow::bail!("--view must be front, down or both, got {v:?}"),
    };
    let dev = Device::Cpu;
    let (cfg, vm) = match &a.init {
        Some(p) => checkpoint::load(p, &dev)?,
        None => {
            let cfg = ModelConfig::from_file(&a.config)?;
            let vm = init::init(&cfg, a.seed, &dev)?;
            (cfg, vm)
        }
    };
    let task = SquareTask {
        view: cfg.mosaic.view_size,
        min_square: a.min_square,
        max_square: a.max_square,
        in_view,
        any_colour: a.any_colour,
        distractors: a.distractors,
    };
    let mut tok = Tokenizer::for_config(&cfg)?;
    tok.set_text_first(a.text_first);
    let o = sft::SftOptions { steps: a.steps, lr: a.lr, warmup_steps: 20, seed: a.seed, ..Default::default() };
    let mut opt = sft::AdamW::new(&vm.varmap)?;
    let mut held = ChaCha8Rng::seed_from_u64(99);
    let test: Vec<_> = (0..72).map(|_| task.sample(&mut held)).collect();
    let accuracy = || train::cell_accuracy(&vm.model, &tok, &task, &test, &dev);
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed + 1);
    println!("step\tloss\theld_out_accuracy (chance {:.3})", 1.0 / task.answers().len() as f64);
    println!("0\t-\t{:.3}", accuracy()?);
    let mut window = Vec::new();
    for step in 0..a.steps {
        let (x, acts) = if a.text_first {
            // The prompt before the image varies with the colour's name: a batch
            // takes samples whose prompts are as long as its first one's.
            let answers = task.answers();
            let len = |o: &aerodpo_trainer::obs::Observation| -> anyhow::Result<usize> {
                let turn = aerodpo_core::UserTurn::new(o.hint, &o.description)?;
                Ok(tok.prompt_tokens(&turn)?.prefix.len())
            };
            let (first, i) = task.sample(&mut rng);
            let want = len(&first)?;
            let (mut x, mut acts) = (vec![first], vec![answers[i].clone()]);
            while x.len() < o.batch_size {
                let (s, i) = task.sample(&mut rng);
                if len(&s)? == want {
                    x.push(s);
                    acts.push(answers[i].clone());
                }
            }
            (x, acts)
        } else {
            task.batch(&mut rng, o.batch_size)
        };
        let b = train::ActionBatch::new(&vm.model, &tok, &x, &acts, &dev)?;
        let loss = train::action_loss(&vm.model, &b)?;
        window.push(loss.to_scalar::<f32>()?);
        opt.step(&loss.backward()?, &o, o.lr_at(step), step + 1)?;
        if (step + 1) % 50 == 0 || step + 1 == a.steps {
            let mean = window.iter().sum::<f32>() / window.len() as f32;
            window.clear();
            println!("{}\t{mean:.4}\t{:.3}", step + 1, accuracy()?);
        }
    }
    if let Some(dir) = &a.save {
        checkpoint::save(dir, &cfg, &vm.varmap)?;
        println!("saved {}", dir.display());
    }
    Ok(())
}
