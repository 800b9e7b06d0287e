//! `aerodpo-train average`: average checkpoints of one architecture in weight space (a
//! model soup of fine-tunes of one ancestor): writes the averaged checkpoint
//! (model.safetensors and config.toml, usable by `export` and `sft --init`) and
//! average.json into --out, and its export into OUT/model.

use super::common::*;

#[derive(clap::Args)]
pub struct Args {
    /// Checkpoint directories (or their model.safetensors), two or more.
    #[arg(long = "checkpoint", required = true, num_args = 1..)]
    pub checkpoints: Vec<PathBuf>,
    /// Weight of each checkpoint, comma-separated, in the order given
    /// (normalised to sum 1; default: uniform).
    #[arg(long, value_delimiter = ',')]
    pub weights: Option<Vec<f64>>,
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Storage of the exported GGUF matrices: f32 or f16.
    #[arg(long, default_value = "f16")]
    pub dtype: ExportDType,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> Result<ExitCode> {
    let Args { checkpoints, weights, out, dtype, json } = a;
    let dev = Device::Cpu;
    let (cfg, vm, normalised) = checkpoint::average(&checkpoints, weights.as_deref(), &dev)?;
    checkpoint::save(&out, &cfg, &vm.varmap)?;
    let record = serde_json::json!({"checkpoints": checkpoints, "weights": normalised});
    let rpath = out.join("average.json");
    aerodpo_trainer::fsutil::write_atomic(&rpath, (serde_json::to_string_pretty(&record)? + "\n").as_bytes())
        .with_context(|| format!("writing {}", rpath.display()))?;
    export_with_summary(&cfg, &vm.varmap, &out.join("model"), dtype, json)?;
    Ok(ExitCode::SUCCESS)
}
