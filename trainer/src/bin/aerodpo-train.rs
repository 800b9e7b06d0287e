//! `aerodpo-train`: the offline trainer of the AeroDPO policy.
//!
//! `init` (random-init model as GGUF + mmproj), `export` (checkpoint → GGUF),
//! `bench` (one image step through llama.cpp), `parity`, `demos` (expert
//! demonstrations as Parquet), `sft` (behaviour cloning + export) and `eval`
//! (closed-loop metrics of an exported model through the runtime).

use aerodpo_sim::{Pilot, Split};
use aerodpo_trainer::checkpoint::{self, CONFIG_FILE};
use aerodpo_trainer::demos::{self, DemoOptions};
use aerodpo_trainer::gguf::{self, ExportDType};
use aerodpo_trainer::sft::{self, SftOptions};
use aerodpo_trainer::{init, llama, obs, ModelConfig};
use anyhow::{Context, Result};
use candle_core::Device;
use clap::{Parser, Subcommand};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "aerodpo-train",
    version,
    about = "Offline trainer of the AeroDPO tiny VLA (candle → GGUF for llama.cpp)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

/// The flights an `analyze` diagnostic looks at.
#[derive(clap::Args)]
struct FlightArgs {
    /// Model directory (model.gguf, mmproj.gguf, optional config.toml).
    #[arg(long, required_unless_present = "baseline")]
    model: Option<PathBuf>,
    /// A non-learning baseline instead: greedy-direction, expert or reactive.
    #[arg(long, conflicts_with = "model")]
    baseline: Option<String>,
    /// Split: seen, unseen-object, unseen-map (or train).
    #[arg(long, default_value = "seen")]
    split: String,
    /// Number of routes (from --start).
    #[arg(long, default_value_t = 30)]
    episodes: u32,
    /// First route.
    #[arg(long, default_value_t = 0)]
    start: u32,
    /// Side of one camera view in px (default: the model's config.toml, else 96).
    #[arg(long)]
    view_size: Option<u32>,
    /// llama.cpp threads.
    #[arg(long, default_value_t = 1)]
    threads: u32,
    /// The teacher's look-ahead, m (0 = off; as `demos --lookahead`, for the
    /// teacher a model's data was labelled by).
    #[arg(long, default_value_t = 0.0)]
    lookahead: f32,
    /// The teacher lands only within this many metres, over the target (0 = off).
    #[arg(long, default_value_t = 0.0)]
    overhead_landing: f32,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand)]
enum AnalyzeCmd {
    /// Every crash: the last decision, the teacher's at the state before it
    /// (restored bit for bit) and whether the teacher's move would have been free.
    Collisions(FlightArgs),
    /// Every stop asked for farther than the success radius from the target.
    Stops(FlightArgs),
    /// Per direction hint: stops and moves of demonstration directories.
    Hints {
        /// Demonstration directories.
        #[arg(long, num_args = 1.., required = true)]
        data: Vec<PathBuf>,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
    },
}

fn analyze(what: AnalyzeCmd) -> Result<ExitCode> {
    use aerodpo_trainer::analyze;
    let (f, collisions) = match what {
        AnalyzeCmd::Hints { data, json } => {
            for d in &data {
                let r = analyze::hint_stops(d)?;
                if json {
                    println!("{}", serde_json::json!({ "data": d, "report": r }));
                } else {
                    print!("{}: {}", d.display(), r.text());
                }
            }
            return Ok(ExitCode::SUCCESS);
        }
        AnalyzeCmd::Collisions(f) => (f, true),
        AnalyzeCmd::Stops(f) => (f, false),
    };
    let split: Split = f.split.parse()?;
    if f.episodes == 0 || f.start >= split.len() {
        anyhow::bail!(
            "--start {} and --episodes {} leave no route of {split} ({} routes)",
            f.start,
            f.episodes,
            split.len()
        );
    }
    let routes = f.start..f.start + f.episodes.min(split.len() - f.start);
    let mut teacher = aerodpo_sim::ReactiveExpert::with_lookahead(f.lookahead)
        .and_then(|e| e.with_overhead_landing(f.overhead_landing))
        .map_err(|e| anyhow::anyhow!("teacher: {e}"))?;
    let mut chosen =
        aerodpo_trainer::eval::AnyPilot::choose(f.model.as_deref(), f.baseline.as_deref(), f.view_size, f.threads)?;
    let (text, json) = if collisions {
        let r = analyze::collisions(chosen.pilot(), &mut teacher, split, routes)?;
        (r.text(), serde_json::to_string(&r)?)
    } else {
        let r = analyze::far_stops(chosen.pilot(), &mut teacher, split, routes)?;
        (r.text(), serde_json::to_string(&r)?)
    };
    if f.json {
        println!("{json}");
    } else {
        print!("{text}");
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Subcommand)]
enum Cmd {
    /// Write a random-init model: model.gguf + mmproj.gguf + config.toml in --out
    /// (and, with --checkpoint, model.safetensors to train from).
    Init {
        /// Model config (TOML), e.g. configs/tiny.toml.
        #[arg(long)]
        config: PathBuf,
        /// Seed of the initialisation (same seed, same bytes).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output directory (created if missing; files are replaced atomically).
        #[arg(long)]
        out: PathBuf,
        /// Storage of the GGUF matrices: f32 or f16 (norms and biases stay f32).
        #[arg(long, default_value = "f32")]
        dtype: ExportDType,
        /// Also write the checkpoint (model.safetensors) into --out.
        #[arg(long)]
        checkpoint: bool,
        /// Print a JSON summary on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Export a checkpoint (directory with model.safetensors + config.toml) to
    /// model.gguf + mmproj.gguf + config.toml in --out.
    Export {
        /// Checkpoint directory, or its model.safetensors.
        #[arg(long)]
        checkpoint: PathBuf,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Storage of the GGUF matrices: f32 or f16.
        #[arg(long, default_value = "f32")]
        dtype: ExportDType,
        /// Print a JSON summary on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Average checkpoints of one architecture in weight space (a model soup of
    /// fine-tunes of one ancestor): writes the averaged checkpoint (model.safetensors
    /// and config.toml, usable by `export` and `sft --init`) and average.json into
    /// --out, and its export into OUT/model.
    Average {
        /// Checkpoint directories (or their model.safetensors), two or more.
        #[arg(long = "checkpoint", required = true, num_args = 1..)]
        checkpoints: Vec<PathBuf>,
        /// Weight of each checkpoint, comma-separated, in the order given
        /// (normalised to sum 1; default: uniform).
        #[arg(long, value_delimiter = ',')]
        weights: Option<Vec<f64>>,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Storage of the exported GGUF matrices: f32 or f16.
        #[arg(long, default_value = "f16")]
        dtype: ExportDType,
        /// Print a JSON summary on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Time image + prompt steps of an exported model through llama.cpp (mtmd).
    Bench {
        /// Directory holding model.gguf and mmproj.gguf.
        #[arg(long)]
        model_dir: PathBuf,
        /// llama.cpp threads (n_threads and n_threads_batch).
        #[arg(long, default_value_t = llama::DEFAULT_THREADS)]
        threads: i32,
        /// Timed steps (after one warm-up step).
        #[arg(long, default_value_t = 20)]
        steps: usize,
        /// llama.cpp flash attention: auto, on or off.
        #[arg(long, default_value = "auto")]
        flash_attn: llama::FlashAttention,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Check that a model's export runs in llama.cpp exactly as in candle: logits at
    /// the action positions within 1e-2 relative and identical greedy action texts
    /// on seeded synthetic observations. Exits 1 when parity fails.
    Parity {
        /// Checkpoint directory (model.safetensors + config.toml) to check.
        #[arg(long, conflicts_with = "config")]
        checkpoint: Option<PathBuf>,
        /// Or: a model config, initialised with --seed.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Seed for --config.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Directory with model.gguf + mmproj.gguf to compare against; by default
        /// the model is exported (F32) to a temporary directory first.
        #[arg(long)]
        model_dir: Option<PathBuf>,
        /// Number of observations.
        #[arg(long, default_value_t = 200)]
        observations: usize,
        /// Seed of the observations.
        #[arg(long, default_value_t = 2024)]
        obs_seed: u64,
        /// llama.cpp threads (n_threads and n_threads_batch).
        #[arg(long, default_value_t = llama::DEFAULT_THREADS)]
        threads: i32,
        /// llama.cpp KV-cache precision: f16 (its default, as the runtime runs) or f32.
        #[arg(long, default_value = "f16")]
        kv: llama::CacheType,
        /// llama.cpp flash attention for the text decoder: off (f32 attention, the
        /// parity configuration), auto (llama.cpp's default: f16 attention on CPU,
        /// up to ~2e-2 relative logit deviation on trained weights) or on.
        #[arg(long, default_value = "off")]
        flash_attn: llama::FlashAttention,
        /// Print the report as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Time the candle training step (forward + backward + AdamW with clipping, as
    /// `sft` runs it) on a batch of seeded synthetic observations; the torch peer
    /// `trainer/peer/torch_step.py` times the same architecture and batch.
    StepBench {
        /// Model config (TOML).
        #[arg(long)]
        config: PathBuf,
        /// Samples per step.
        #[arg(long, default_value_t = 8)]
        batch_size: usize,
        /// Timed steps (after two warm-up steps).
        #[arg(long, default_value_t = 10)]
        steps: usize,
        /// Use candle's plain op compositions instead of the fused norms, softmax and
        /// row-broadcasts (the "before" of the speed-up; same values and gradients).
        #[arg(long)]
        unfused: bool,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Record expert demonstrations (mosaic, prompt, action text) as Parquet shards,
    /// with expert-relabelled perturbed states for recoveries. Resumable: rerun the
    /// same command after a kill and only the missing shards are recorded.
    Demos {
        /// Split the routes come from: train, seen, unseen-object or unseen-map.
        #[arg(long, default_value = "train")]
        split: String,
        /// Number of routes (from --start).
        #[arg(long)]
        routes: u32,
        /// First route.
        #[arg(long, default_value_t = 0)]
        start: u32,
        /// Output directory (demos-NNNNN.parquet, options.json, manifest.json).
        #[arg(long)]
        out: PathBuf,
        /// Routes per shard (the unit of resumption).
        #[arg(long, default_value_t = 10)]
        shard_routes: u32,
        /// Side of one camera view in px (the mosaic is view x 2*view); must match the model.
        #[arg(long, default_value_t = 96)]
        view_size: u32,
        /// Probability, per expert step, of also recording an expert-labelled perturbed state.
        #[arg(long, default_value_t = 0.3)]
        perturb_prob: f32,
        /// Largest horizontal displacement of a perturbed state, m.
        #[arg(long, default_value_t = 4.0)]
        perturb_xy: f32,
        /// Largest vertical displacement of a perturbed state, m.
        #[arg(long, default_value_t = 2.0)]
        perturb_z: f32,
        /// Largest yaw perturbation, rad.
        #[arg(long, default_value_t = 0.8)]
        perturb_yaw: f32,
        /// Seed of the perturbations (same seed and options, same bytes).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Who flies each route: expert (its states, plus perturbed ones), learner
        /// (the model of --learner flies, every state it visits is labelled by the
        /// expert: a DAgger round) or none (near-target states only).
        #[arg(long, default_value = "expert")]
        flight: demos::Flight,
        /// Model directory (model.gguf + mmproj.gguf) of the learner for --flight learner,
        /// flown through the runtime's LlamaPolicy as `eval` does.
        #[arg(long)]
        learner: Option<PathBuf>,
        /// llama.cpp threads of the learner.
        #[arg(long, default_value_t = 1)]
        learner_threads: u32,
        /// Near-target states per route: seeded poses around the target labelled LAND
        /// within --land-radius and with the expert's move otherwise.
        #[arg(long, default_value_t = 0)]
        near_target: u32,
        /// Largest horizontal distance of a near-target state from the target, m.
        #[arg(long, default_value_t = 35.0)]
        near_target_max: f32,
        /// Relabelled states (near-target, learner) within this 3-D distance of the
        /// target are labelled LAND, m (the expert's own flight lands at 8 m).
        #[arg(long, default_value_t = 8.0)]
        land_radius: f32,
        /// Who labels the states: planner (A* with global detours) or reactive (hint
        /// turns and a local field over the geometry ahead: what a policy can see).
        #[arg(long, default_value = "planner")]
        teacher: demos::Teacher,
        /// Extra states per route at the start position, turned to seeded random
        /// headings and labelled by the teacher: a start with the target behind
        /// looks like a state just past it, where the expert lands.
        #[arg(long, default_value_t = 0)]
        start_headings: u32,
        /// The reactive teacher's own landing radius, m (3-D, below the 20 m
        /// success radius): wider, it stops with the target still ahead, before
        /// it reaches what the target stands on.
        #[arg(long, default_value_t = aerodpo_sim::pilot::EXPERT_LAND_RADIUS_M)]
        teacher_land_radius: f32,
        /// The reactive teacher's look-ahead, m (0: off): it also charges each move
        /// for an obstacle on the level line beyond it, so it climbs or steers while
        /// the obstacle is still ahead rather than once the next 5 m are blocked.
        #[arg(long, default_value_t = 0.0)]
        lookahead: f32,
        /// Half-width of the reactive teacher's look-ahead corridor, m (0: the
        /// path's line alone): it then avoids what stands beside its path too.
        #[arg(long, default_value_t = 0.0)]
        lookahead_width: f32,
        /// The reactive teacher lands only within this horizontal distance of the
        /// target, over it (it also has pure vertical moves), m (0: off): its stop
        /// is then where the target fills the down view.
        #[arg(long, default_value_t = 0.0)]
        overhead_landing: f32,
        /// The reactive teacher tracks the goal's altitude within this horizontal
        /// distance of the goal, m: 40 by default (its descents then depend on a
        /// distance no camera shows); more than the map's size: all the way.
        #[arg(long, default_value_t = aerodpo_sim::REACTIVE_APPROACH_RANGE_M)]
        approach_range: f32,
        /// The reactive teacher climbs to this altitude while it is beyond the
        /// approach range, m (0: off): above the clutter a student's late or
        /// missed avoidance costs less.
        #[arg(long, default_value_t = 0.0)]
        cruise_altitude: f32,
        /// Also record, with every sample, privileged labels of what its mosaic
        /// shows in 8-px cells: mean inverse depth and the target's share of the
        /// cell (for `sft --scene-aux`; the view size must be a multiple of 8).
        #[arg(long)]
        scene_cells: bool,
        /// Print a JSON summary on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Supervised fine-tuning on demonstrations (loss on the action tokens only),
    /// AdamW with warmup + cosine, gradient clipping, checkpoints; then export
    /// model.gguf + mmproj.gguf into OUT/model, loss.png and metrics.json into OUT.
    Sft {
        /// Directories of demonstration shards (from `demos`), one or more: their
        /// samples are concatenated in the order given.
        #[arg(long, required = true, num_args = 1..)]
        data: Vec<PathBuf>,
        /// Model config (TOML), e.g. configs/tiny.toml.
        #[arg(long)]
        config: PathBuf,
        /// Run directory (checkpoints, loss.png, metrics.json, model/).
        #[arg(long)]
        out: PathBuf,
        /// Continue the run in --out from its last checkpoint (same options and data required).
        #[arg(long)]
        resume: bool,
        /// Start from this checkpoint instead of a seeded random init (or from an
        /// exported model directory: model.gguf + mmproj.gguf + config.toml, read
        /// back to F32; training-only heads start afresh).
        #[arg(long)]
        init: Option<PathBuf>,
        /// Optimiser steps.
        #[arg(long, default_value_t = 1000)]
        steps: u64,
        /// Samples per step.
        #[arg(long, default_value_t = 8)]
        batch_size: usize,
        /// Peak learning rate.
        #[arg(long, default_value_t = 1e-3)]
        lr: f64,
        /// Final learning rate of the cosine decay.
        #[arg(long, default_value_t = 5e-5)]
        min_lr: f64,
        /// Linear warmup steps.
        #[arg(long, default_value_t = 50)]
        warmup: u64,
        /// AdamW weight decay (matrices only).
        #[arg(long, default_value_t = 0.01)]
        weight_decay: f64,
        /// Global gradient-norm clip.
        #[arg(long, default_value_t = 1.0)]
        grad_clip: f64,
        /// Seed of the init and of the sample order.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Steps between checkpoints (and validation losses).
        #[arg(long, default_value_t = 100)]
        checkpoint_every: u64,
        /// Hold out every n-th route for validation (0: none).
        #[arg(long, default_value_t = 10)]
        val_every_route: u32,
        /// At most this many validation samples.
        #[arg(long, default_value_t = 64)]
        val_max: usize,
        /// Use every training sample whose action is a stop (LAND) this many times per epoch.
        #[arg(long, default_value_t = 1)]
        land_repeat: usize,
        /// Show each training sample without its direction hint with this
        /// probability (modality dropout; seeded, resumable). The label stays the
        /// expert's, so the model must find the target in the image.
        #[arg(long, default_value_t = 0.0)]
        hint_dropout: f64,
        /// Turn each training sample that has a recorded target offset into an
        /// auxiliary target-location question with this probability (co-training:
        /// no hint, "<object> Where is it?", answered with distance, height and
        /// bearing bins; seeded, resumable).
        #[arg(long, default_value_t = 0.0)]
        aux_target: f64,
        /// Keep the vision encoder at its initial weights (the seeded init or
        /// --init's); only the projector and the decoder train.
        #[arg(long)]
        freeze_vision: bool,
        /// Weight of a training-only linear stop probe on the decoder's hidden
        /// state at the answer position (binary cross-entropy against "the
        /// action is a stop"); the probe is not exported. 0: off.
        #[arg(long, default_value_t = 0.0)]
        stop_probe: f64,
        /// Weight of a training-only scene task on the image embeddings: a
        /// linear head per patch predicts how near its surfaces are and how much
        /// of it is the target, from demos recorded with `demos --scene-cells`
        /// (samples without them are left out of it); the head is not exported. 0: off.
        #[arg(long, default_value_t = 0.0)]
        scene_aux: f64,
        /// Strength in [0, 1] of the photometric augmentation of training
        /// mosaics: channel order, gain per channel, contrast, brightness, grey,
        /// drawn per sample and step from the seed (the geometry, the scene cells
        /// and the label are kept). Validation is shown as recorded. 0: off.
        #[arg(long, default_value_t = 0.0)]
        colour_jitter: f64,
        /// Log-range of the jitter's gain per channel at strength 1 (a tint).
        #[arg(long, default_value_t = aerodpo_trainer::augment::DEFAULT_TINT)]
        jitter_tint: f64,
        /// Ablation: keep the colour word of a description whose image the
        /// jitter shuffled or turned grey (by default it is taken out, so the
        /// prompt stays true).
        #[arg(long)]
        jitter_keep_colour_words: bool,
        /// Experiment: put the instruction before the image in the training
        /// prompt. The runtime builds image-first prompts (the model contract),
        /// so the exported model is for offline scoring only.
        #[arg(long)]
        text_first: bool,
        /// After --land-repeat, repeat each direction hint's moves until no hint
        /// predicts a stop more than the whole mix does (stops happen at the
        /// target with any hint; side and rear moves are rare).
        #[arg(long)]
        balance_hints: bool,
        /// --land-repeat for relabelled stops (learner, near-target and perturbed
        /// states); default: the same as --land-repeat.
        #[arg(long)]
        relabelled_land_repeat: Option<usize>,
        /// Leave out relabelled samples (learner, near-target and perturbed
        /// states) closer than this to the target, m (0: keep all): a learner's
        /// flight then corrects the moves without moving the stop.
        #[arg(long, default_value_t = 0.0)]
        relabelled_min_target: f32,
        /// Use every training move that climbs at least 1 m this many times per
        /// epoch: a cloned policy's crashes are climbs it answered with a level cruise.
        #[arg(long, default_value_t = 1)]
        climb_repeat: usize,
        /// Keep only the stops recorded with one of these direction hints
        /// (comma-separated: straight-ahead, forward-right, right, right-rear,
        /// forward-left, left, left-rear, here; default: all). At the target the
        /// hint points anywhere, and a hint rare among the moves then predicts a stop.
        #[arg(long, value_delimiter = ',')]
        stop_hints: Option<Vec<aerodpo_core::DirectionHint>>,
        /// Storage of the exported GGUF matrices: f32 or f16.
        #[arg(long, default_value = "f16")]
        dtype: ExportDType,
        /// Print the final report as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Offline agreement of an exported model with the labels of a demonstration
    /// directory (every sample through the runtime's LlamaPolicy): exact actions and
    /// the stop decision's precision and recall.
    Score {
        /// Model directory (model.gguf + mmproj.gguf).
        #[arg(long)]
        model: PathBuf,
        /// Demonstration directory (from `demos`).
        #[arg(long)]
        data: PathBuf,
        /// At most this many samples (in shard order).
        #[arg(long, default_value_t = usize::MAX)]
        max: usize,
        /// llama.cpp threads.
        #[arg(long, default_value_t = 1)]
        threads: u32,
        /// Print JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Closed-loop evaluation of an exported model (model.gguf + mmproj.gguf) in the
    /// world through the runtime's LlamaPolicy; prints TravelUAV metrics in the JSON
    /// shape of `aerodpo-sim fly`.
    /// Diagnostics: what a pilot does when it crashes or stops far from the
    /// target, and which hints a demonstration set's stops come with.
    Analyze {
        #[command(subcommand)]
        what: AnalyzeCmd,
    },
    Eval {
        /// Model directory (model.gguf, mmproj.gguf, optional config.toml).
        #[arg(long, required_unless_present = "baseline")]
        model: Option<PathBuf>,
        /// Fly a non-learning baseline instead of a model: greedy-direction, expert or reactive.
        #[arg(long, conflicts_with = "model")]
        baseline: Option<String>,
        /// Split: seen, unseen-object, unseen-map (or train).
        #[arg(long)]
        split: String,
        /// Number of routes (from --start); capped at the split's size.
        #[arg(long)]
        episodes: u32,
        /// First route (e.g. held-out train routes for model selection).
        #[arg(long, default_value_t = 0)]
        start: u32,
        /// Side of one camera view in px (default: the model's config.toml, else 96).
        #[arg(long)]
        view_size: Option<u32>,
        /// llama.cpp threads.
        #[arg(long, default_value_t = 1)]
        threads: u32,
        /// Write a top-down trajectory PNG per episode into this directory.
        #[arg(long)]
        plot: Option<PathBuf>,
        /// Diagnostic: replace the pilot's stop with a privileged one — land once
        /// closer to the target than this many metres (default 19.5, as
        /// greedy-direction does), never elsewhere (a stop asked for farther away
        /// becomes a hover). Splits the failures into the stop and the flight.
        #[arg(long, num_args = 0..=1, default_missing_value = "19.5", value_name = "RADIUS_M")]
        oracle_stop: Option<f32>,
        /// Print the report as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
}

fn progress(n: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(n);
    bar.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{what} {{bar:40}} {{pos}}/{{len}} [{{elapsed_precise}}<{{eta_precise}}]"
        ))
        .expect("valid template"),
    );
    bar
}

fn plot_episode(ep: &aerodpo_sim::Episode, res: &aerodpo_sim::EpisodeResult, dir: &Path) -> Result<()> {
    aerodpo_sim::plot::plot_episode(ep.world(), ep.route(), ep.trajectory(), res, dir)?;
    Ok(())
}

/// FNV-1a over a model directory's two GGUF files: pins a learner recording to the
/// exact learner it was made with.
fn model_digest(dir: &Path) -> Result<u64> {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for f in [gguf::MODEL_FILE, gguf::MMPROJ_FILE] {
        let p = dir.join(f);
        let bytes = std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?;
        for b in bytes {
            h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
        }
    }
    Ok(h)
}

fn file_size(p: &Path) -> u64 {
    std::fs::metadata(p).map(|m| m.len()).unwrap_or(0)
}

/// Exports `varmap` into `out` (model.gguf, mmproj.gguf, config.toml) and prints its summary.
fn export_with_summary(
    cfg: &ModelConfig,
    varmap: &candle_nn::VarMap,
    out: &Path,
    dtype: ExportDType,
    json: bool,
) -> Result<()> {
    let (m, p) = gguf::export(cfg, &gguf::weights_of(varmap), out, dtype)?;
    write_config(out, cfg)?;
    summary(cfg, varmap, &m, &p, json);
    Ok(())
}

fn write_config(out: &Path, cfg: &ModelConfig) -> Result<()> {
    let p = out.join(CONFIG_FILE);
    let tmp = out.join(format!(".{CONFIG_FILE}.tmp"));
    std::fs::write(&tmp, cfg.to_toml_string()).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, &p).with_context(|| format!("writing {}", p.display()))
}

fn summary(cfg: &ModelConfig, varmap: &candle_nn::VarMap, model: &Path, mmproj: &Path, json: bool) {
    let (text, vision) = init::parameter_counts(varmap);
    let (ms, ps) = (file_size(model), file_size(mmproj));
    if json {
        println!(
            "{}",
            serde_json::json!({
                "name": cfg.name, "text_params": text, "vision_params": vision, "total_params": text + vision,
                "model_gguf": model, "model_bytes": ms, "mmproj_gguf": mmproj, "mmproj_bytes": ps,
                "image_tokens": cfg.image_tokens(), "vocab": aerodpo_trainer::vocab::vocab_size(),
            })
        );
    } else {
        println!("{}: {} parameters (text {text}, vision {vision})", cfg.name, text + vision);
        println!("  {} ({ms} bytes)\n  {} ({ps} bytes)", model.display(), mmproj.display());
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    let dev = Device::Cpu;
    match cli.cmd {
        Cmd::Analyze { what } => return analyze(what),
        Cmd::Init { config, seed, out, dtype, checkpoint, json } => {
            let cfg = ModelConfig::from_file(&config)?;
            let vm = init::init(&cfg, seed, &dev).context("initialising the model")?;
            if checkpoint {
                checkpoint::save(&out, &cfg, &vm.varmap)?;
            }
            export_with_summary(&cfg, &vm.varmap, &out, dtype, json)?;
        }
        Cmd::Export { checkpoint, out, dtype, json } => {
            let (cfg, vm) = checkpoint::load(&checkpoint, &dev)?;
            export_with_summary(&cfg, &vm.varmap, &out, dtype, json)?;
        }
        Cmd::Average { checkpoints, weights, out, dtype, json } => {
            let (cfg, vm, normalised) = checkpoint::average(&checkpoints, weights.as_deref(), &dev)?;
            checkpoint::save(&out, &cfg, &vm.varmap)?;
            let record = serde_json::json!({"checkpoints": checkpoints, "weights": normalised});
            let rpath = out.join("average.json");
            aerodpo_trainer::fsutil::write_atomic(&rpath, (serde_json::to_string_pretty(&record)? + "\n").as_bytes())
                .with_context(|| format!("writing {}", rpath.display()))?;
            export_with_summary(&cfg, &vm.varmap, &out.join("model"), dtype, json)?;
        }
        Cmd::Bench { model_dir, threads, steps, flash_attn, json } => {
            let cfg = ModelConfig::from_file(&model_dir.join(CONFIG_FILE))?;
            let runner =
                llama::Gguf::load(&model_dir.join(gguf::MODEL_FILE), &model_dir.join(gguf::MMPROJ_FILE), threads)?;
            let opts = llama::Numerics { flash_attn, ..Default::default() };
            let mut session = runner.session_with(cfg.text.context_length as u32, opts)?;
            let observations = obs::observations(7, steps + 1, cfg.mosaic.view_size);
            session.prompt_logits(&observations[0])?;
            let mut times = Vec::with_capacity(steps);
            for o in &observations[1..] {
                let t = std::time::Instant::now();
                session.prompt_logits(o)?;
                times.push(t.elapsed().as_secs_f64() * 1e3);
            }
            times.sort_by(|a, b| a.total_cmp(b));
            let median = times.get(times.len() / 2).copied().unwrap_or(f64::NAN);
            let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
            if json {
                println!(
                    "{}",
                    serde_json::json!({"model_dir": model_dir, "threads": threads, "steps": steps,
                        "image_step_ms_median": median, "image_step_ms_mean": mean,
                        "image_step_ms_min": times.first(), "image_tokens": cfg.image_tokens(),
                        "flash_attn": format!("{flash_attn:?}").to_lowercase()})
                );
            } else {
                println!("image + prompt step through llama.cpp: median {median:.3} ms, mean {mean:.3} ms ({steps} steps, {threads} threads)");
            }
        }
        Cmd::Parity { checkpoint, config, seed, model_dir, observations, obs_seed, threads, kv, flash_attn, json } => {
            let (cfg, vm) = match (checkpoint, config) {
                (Some(c), _) => checkpoint::load(&c, &dev)?,
                (None, Some(c)) => {
                    let cfg = ModelConfig::from_file(&c)?;
                    let vm = init::init(&cfg, seed, &dev)?;
                    (cfg, vm)
                }
                (None, None) => anyhow::bail!("give --checkpoint or --config"),
            };
            let tmp;
            let dir = match model_dir {
                Some(d) => d,
                None => {
                    tmp = std::env::temp_dir().join(format!("aerodpo-parity-{}", std::process::id()));
                    gguf::export(&cfg, &gguf::weights_of(&vm.varmap), &tmp, ExportDType::F32)?;
                    tmp.clone()
                }
            };
            let tok = llama::Tokenizer::from_gguf(&dir.join(gguf::MODEL_FILE))?;
            let runner = llama::Gguf::load(&dir.join(gguf::MODEL_FILE), &dir.join(gguf::MMPROJ_FILE), threads)?;
            let mut session =
                runner.session_with(cfg.text.context_length as u32, llama::Numerics { kv, flash_attn })?;
            let obs = obs::observations(obs_seed, observations, cfg.mosaic.view_size);
            let bar = indicatif::ProgressBar::new(observations as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "parity {bar:40} {pos}/{len} [{elapsed_precise}<{eta_precise}]",
                )
                .expect("valid template"),
            );
            let report = aerodpo_trainer::parity::run(
                &vm.model,
                &tok,
                &mut session,
                &obs,
                aerodpo_trainer::MAX_ACTION_TOKENS,
                &dev,
                |i| bar.set_position(i as u64),
            )?;
            bar.finish_and_clear();
            if dir.starts_with(std::env::temp_dir()) {
                let _ = std::fs::remove_dir_all(&dir);
            }
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!(
                    "parity over {} observations: worst relative logit error {:.2e} (mean {:.2e}, tolerance {:.0e}), \
                     identical actions {}/{}, {} distinct",
                    report.observations,
                    report.worst_relative_error,
                    report.mean_relative_error,
                    report.tolerance,
                    report.identical_actions,
                    report.observations,
                    report.distinct_actions
                );
            }
            if !report.passes() {
                return Ok(ExitCode::FAILURE);
            }
        }
        Cmd::StepBench { config, batch_size, steps, unfused, json } => {
            aerodpo_trainer::model::ops::set_fused(!unfused);
            let cfg = ModelConfig::from_file(&config)?;
            let vm = init::init(&cfg, 0, &dev)?;
            let tok = llama::Tokenizer::for_config(&cfg)?;
            let o = obs::observations(1, batch_size, cfg.mosaic.view_size);
            let actions: Vec<String> =
                (0..batch_size).map(|i| format!("{:02} 49 {:02}", (i * 10) % 100, 98 - (i * 10) % 99)).collect();
            let batch = aerodpo_trainer::train::ActionBatch::new(&vm.model, &tok, &o, &actions, &dev)?;
            let opts = SftOptions::default();
            let mut opt = sft::AdamW::new(&vm.varmap)?;
            let mut times = Vec::with_capacity(steps);
            for i in 0..steps + 2 {
                let t = std::time::Instant::now();
                let loss = aerodpo_trainer::train::action_loss(&vm.model, &batch)?;
                let grads = loss.backward()?;
                opt.step(&grads, &opts, 1e-4, i as u64 + 1)?;
                if i >= 2 {
                    times.push(t.elapsed().as_secs_f64());
                }
            }
            times.sort_by(|a, b| a.total_cmp(b));
            let median = times.get(times.len() / 2).copied().unwrap_or(f64::NAN);
            let (text, vision) = init::parameter_counts(&vm.varmap);
            let out = serde_json::json!({
                "impl": "candle", "fused": !unfused, "config": config, "params": text + vision, "batch_size": batch_size,
                "steps": steps, "step_s_median": median, "step_s_min": times.first(),
                "samples_per_s": batch_size as f64 / median,
                "prefix_len": batch.prefix.dim(1)?, "suffix_len": batch.suffix.dim(1)?,
                "image_tokens": cfg.image_tokens(), "action_rows": batch.targets.dim(0)?,
                "threads": candle_core::utils::get_num_threads(),
            });
            if json {
                println!("{out}");
            } else {
                println!(
                    "candle train step, batch {batch_size}: median {median:.3} s ({:.1} samples/s)",
                    batch_size as f64 / median
                );
            }
        }
        Cmd::Demos {
            split,
            routes,
            start,
            out,
            shard_routes,
            view_size,
            perturb_prob,
            perturb_xy,
            perturb_z,
            perturb_yaw,
            seed,
            flight,
            learner,
            learner_threads,
            near_target,
            near_target_max,
            land_radius,
            teacher,
            start_headings,
            teacher_land_radius,
            lookahead,
            lookahead_width,
            overhead_landing,
            approach_range,
            cruise_altitude,
            scene_cells,
            json,
        } => {
            let split: Split = split.parse()?;
            let mut pilot = match (&learner, flight) {
                (Some(dir), demos::Flight::Learner) => {
                    Some(aerodpo_trainer::eval::load_pilot(dir, view_size, learner_threads)?)
                }
                (None, demos::Flight::Learner) => anyhow::bail!("--flight learner needs --learner DIR"),
                (Some(_), _) => anyhow::bail!("--learner is only used with --flight learner"),
                (None, _) => None,
            };
            let learner_id = match &learner {
                Some(dir) => Some(format!("{} {:016x}", dir.display(), model_digest(dir)?)),
                None => None,
            };
            let opts = DemoOptions {
                split,
                start,
                routes,
                shard_routes,
                view_size,
                perturb_prob,
                perturb_xy_m: perturb_xy,
                perturb_z_m: perturb_z,
                perturb_yaw_rad: perturb_yaw,
                seed,
                flight,
                learner: learner_id,
                near_target,
                near_target_max_m: near_target_max,
                land_radius_m: land_radius,
                teacher,
                start_headings,
                teacher_land_radius_m: teacher_land_radius,
                lookahead_m: lookahead,
                lookahead_width_m: lookahead_width,
                overhead_landing_m: overhead_landing,
                approach_range_m: approach_range,
                cruise_altitude_m: cruise_altitude,
                scene_cells,
            };
            let bar = progress(routes as u64, "demos");
            let l = pilot.as_mut().map(|p| p as &mut dyn Pilot);
            let s = demos::record_with(&out, &opts, l, |d| bar.set_position(d as u64))?;
            bar.finish_and_clear();
            if json {
                println!("{}", serde_json::to_string(&s)?);
            } else {
                println!(
                    "{} shards ({} written now), {} samples ({} relabelled states, {} stops) in {}",
                    s.shards,
                    s.written,
                    s.samples,
                    s.perturbed,
                    s.stops,
                    out.display()
                );
            }
        }
        Cmd::Sft {
            data,
            config,
            out,
            resume,
            init,
            steps,
            batch_size,
            lr,
            min_lr,
            warmup,
            weight_decay,
            grad_clip,
            seed,
            checkpoint_every,
            val_every_route,
            val_max,
            land_repeat,
            hint_dropout,
            aux_target,
            freeze_vision,
            stop_probe,
            scene_aux,
            colour_jitter,
            jitter_tint,
            jitter_keep_colour_words,
            text_first,
            balance_hints,
            relabelled_land_repeat,
            relabelled_min_target,
            stop_hints,
            climb_repeat,
            dtype,
            json,
        } => {
            if text_first {
                eprintln!(
                    "warning: --text-first trains on instruction-first prompts; the exported model does not follow \
                     the runtime's image-first prompt"
                );
            }
            let cfg = ModelConfig::from_file(&config)?;
            let mut samples = Vec::new();
            for d in &data {
                samples.extend(demos::read_dir(d)?);
            }
            let n_samples = samples.len();
            let n_perturbed = samples.iter().filter(|s| s.perturbed).count();
            let opts = SftOptions {
                steps,
                batch_size,
                lr,
                min_lr,
                warmup_steps: warmup,
                weight_decay,
                grad_clip,
                seed,
                checkpoint_every,
                val_every_route,
                val_max,
                land_repeat: land_repeat.max(1),
                hint_dropout,
                aux_target,
                freeze_vision,
                stop_probe,
                scene_aux,
                colour_jitter,
                jitter_tint,
                jitter_keep_colour_words,
                text_first,
                balance_hints,
                relabelled_land_repeat,
                relabelled_min_target_m: relabelled_min_target,
                stop_hints,
                climb_repeat: climb_repeat.max(1),
                ..Default::default()
            };
            let bar = progress(steps, "sft");
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "sft {bar:30} {pos}/{len} loss {msg} [{elapsed_precise}<{eta_precise}]",
                )
                .expect("valid template"),
            );
            let mut ema: Option<f32> = None;
            let (report, vm) = sft::run(&cfg, samples, &out, &opts, init.as_deref(), resume, &dev, |s| {
                let e = ema.map_or(s.loss, |e| 0.95 * e + 0.05 * s.loss);
                ema = Some(e);
                bar.set_position(s.step);
                bar.set_message(format!(
                    "{e:.4} lr {:.2e} |g| {:.2} {:.1} samples/s",
                    s.lr,
                    s.grad_norm,
                    batch_size as f64 / s.seconds.max(1e-9)
                ));
                // Without a terminal the bar is hidden: log a line now and then for nohup logs.
                if bar.is_hidden() && (s.step % 50 == 0 || s.step == s.steps) {
                    eprintln!(
                        "sft step {}/{} loss {e:.4} lr {:.2e} |g| {:.2} {:.2} s/step",
                        s.step, s.steps, s.lr, s.grad_norm, s.seconds
                    );
                }
                true
            })?;
            bar.finish_and_clear();
            sft::plot_losses(&out.join("loss.png"), &report.state.losses, &report.state.val_losses)?;
            let mdir = out.join("model");
            let (m, p) = gguf::export(&cfg, &gguf::weights_of(&vm.varmap), &mdir, dtype)?;
            write_config(&mdir, &cfg)?;
            let (text, vision) = init::parameter_counts(&vm.varmap);
            let metrics = serde_json::json!({
                "config": config, "model": cfg.name, "params": text + vision,
                "data": data, "samples": n_samples, "perturbed_samples": n_perturbed,
                "train_samples": report.state.train_samples, "val_samples": report.val_samples,
                "options": report.state.options, "steps": report.state.step,
                "resumed_from": report.resumed_from,
                "final_train_loss": report.final_train_loss, "final_val_loss": report.final_val_loss,
                "val_losses": report.state.val_losses,
                "train_seconds_total": report.state.train_seconds,
                "step_seconds": report.step_seconds, "samples_per_second": report.samples_per_second,
                "model_gguf": m, "mmproj_gguf": p,
                "model_bytes": file_size(&m), "mmproj_bytes": file_size(&p),
                "threads": candle_core::utils::get_num_threads(),
            });
            let mpath = out.join("metrics.json");
            std::fs::write(&mpath, serde_json::to_string_pretty(&metrics)?)
                .with_context(|| format!("writing {}", mpath.display()))?;
            if json {
                println!("{metrics}");
            } else {
                println!(
                    "{} steps, train loss {:.4}, val loss {:?}, {:.3} s/step ({:.1} samples/s); model in {}",
                    report.state.step,
                    report.final_train_loss,
                    report.final_val_loss,
                    report.step_seconds,
                    report.samples_per_second,
                    mdir.display()
                );
            }
        }
        Cmd::Score { model, data, max, threads, json } => {
            let samples = demos::read_dir(&data)?;
            let n = samples.len().min(max);
            let view = samples.first().map_or(96, |s| s.decode_rgb().map_or(96, |(_, w, _)| w as u32));
            let mut pilot = aerodpo_trainer::eval::load_pilot(&model, view, threads)?;
            let mut agg = aerodpo_trainer::eval::Agreement::default();
            let bar = progress(n as u64, "score");
            for s in &samples[..n] {
                let label: aerodpo_core::Decision = s.action.parse().context("label")?;
                let got = aerodpo_trainer::eval::decide_sample(&mut pilot, s)?;
                agg.add(&label, &got);
                tracing::debug!(route = s.route, step = s.step, label = %label, policy = %got, "score");
                bar.inc(1);
            }
            bar.finish_and_clear();
            let ratio = |a: usize, b: usize| if b == 0 { f64::NAN } else { a as f64 / b as f64 };
            let out = serde_json::json!({
                "model": model, "data": data, "agreement": agg,
                "exact_rate": ratio(agg.exact, agg.samples),
                "stop_precision": ratio(agg.both_stop, agg.policy_stops),
                "stop_recall": ratio(agg.both_stop, agg.label_stops),
            });
            if json {
                println!("{out}");
            } else {
                println!("{out:#}");
            }
        }
        Cmd::Eval { model, baseline, split, episodes, start, view_size, threads, plot, oracle_stop, json } => {
            let split: Split = split.parse()?;
            if episodes == 0 {
                anyhow::bail!("--episodes must be at least 1");
            }
            if start >= split.len() {
                anyhow::bail!("--start {start} is beyond split {split} ({} routes)", split.len());
            }
            if let Some(d) = &plot {
                std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
            }
            let mut chosen =
                aerodpo_trainer::eval::AnyPilot::choose(model.as_deref(), baseline.as_deref(), view_size, threads)?;
            let pilot = chosen.pilot();
            let mut oracle = None;
            let pilot: &mut dyn Pilot = match oracle_stop {
                Some(r) => oracle
                    .insert(aerodpo_sim::OracleStop::new(pilot, r).map_err(|e| anyhow::anyhow!("--oracle-stop: {e}"))?),
                None => pilot,
            };
            let n = episodes.min(split.len() - start);
            let cat = aerodpo_sim::Catalog::new();
            let bar = progress(n as u64, "eval");
            let mut plot_err: Option<anyhow::Error> = None;
            let mut results = Vec::with_capacity(n as usize);
            for i in start..start + n {
                let route = cat.route(split, i)?;
                let mut ep = aerodpo_sim::Episode::new(cat.world(route.map), route);
                let r = aerodpo_sim::fly_episode(&mut ep, pilot)?;
                bar.inc(1);
                if let Some(d) = &plot {
                    if let Err(e) = plot_episode(&ep, &r, d) {
                        plot_err.get_or_insert(e);
                    }
                }
                results.push(r);
            }
            let report = aerodpo_sim::EvalReport::from_results(split, &results);
            let name = pilot.name().to_string();
            let oracle_line = oracle.as_ref().map(|o| {
                format!(
                    "\n  oracle stop: {} stops taken within {} m, {} stops asked for farther away replaced by a hover",
                    o.taken,
                    oracle_stop.unwrap_or_default(),
                    o.suppressed
                )
            });
            drop(oracle);
            let decode_summary = chosen.model().map(|p| format!(" ({})", p.stats().summary())).unwrap_or_default();
            bar.finish_and_clear();
            if let Some(e) = plot_err {
                return Err(e.context("writing trajectory plots"));
            }
            if json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!(
                    "{} on {} routes {start}..{} ({} episodes): {}{decode_summary}",
                    name,
                    split,
                    start + n,
                    report.episodes,
                    report.summary_line(),
                );
                println!("  easy: {:?}\n  hard: {:?}\n  ncf: {:?}", report.easy, report.hard, report.ncf_breakdown);
                if let Some(l) = oracle_line {
                    println!("{}", &l[1..]);
                }
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// `aerodpo-train <command> --recipe FILE [--stage S | --from S] [--dry-run] [flags…]`:
/// the recipe's stages in order, each parsed as its own command line, the
/// given flags overriding the keys of the stages of `<command>`.
fn run_recipe(r: aerodpo_trainer::recipe::RecipeArgs) -> Result<ExitCode> {
    use clap::{CommandFactory, FromArgMatches};
    let recipe = aerodpo_trainer::recipe::Recipe::load(&r.recipe, &Cli::command())?;
    let stages = recipe.select(r.stage.as_deref(), r.from.as_deref())?;
    if let Some(n) = recipe.threads {
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            // Before any thread pool exists: the recipe's training threads.
            std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        }
    }
    let mut parsed = Vec::new();
    for s in stages {
        let mut argv = vec!["aerodpo-train".to_string(), s.command.clone()];
        argv.extend(s.args.iter().cloned());
        if s.command == r.command {
            argv.extend(r.overrides.iter().cloned());
        }
        let cmd = Cli::command().mut_subcommand(&s.command, |c| c.args_override_self(true));
        let m = cmd
            .try_get_matches_from(&argv)
            .map_err(|e| anyhow::anyhow!("recipe {} stage {}: {}", r.recipe.display(), s.name, e.render()))?;
        parsed.push((s, argv, Cli::from_arg_matches(&m)?));
    }
    for (s, argv, cli) in parsed {
        eprintln!("aerodpo-train: recipe {} stage {}: {}", recipe.name, s.name, argv[1..].join(" "));
        if r.dry_run {
            continue;
        }
        let code = run(cli).with_context(|| format!("recipe {} stage {}", r.recipe.display(), s.name))?;
        if code != ExitCode::SUCCESS {
            return Ok(code);
        }
    }
    Ok(ExitCode::SUCCESS)
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let recipe = match aerodpo_trainer::recipe::RecipeArgs::take(&args) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("aerodpo-train: {e:#}");
            return ExitCode::FAILURE;
        }
    };
    if let Some(r) = recipe {
        tracing_subscriber::fmt()
            .with_writer(std::io::stderr)
            .with_env_filter(
                tracing_subscriber::EnvFilter::try_from_default_env()
                    .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
            )
            .init();
        return match run_recipe(r) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("aerodpo-train: {e:#}");
                ExitCode::FAILURE
            }
        };
    }
    let cli = Cli::parse();
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();
    match run(cli) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("aerodpo-train: {e:#}");
            ExitCode::FAILURE
        }
    }
}
