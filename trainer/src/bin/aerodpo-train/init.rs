//! `aerodpo-train init`: write a random-init model: model.gguf + mmproj.gguf + config.toml
//! in --out (and, with --checkpoint, model.safetensors to train from).

use super::common::*;

#[derive(clap::Args)]
pub struct Args {
    /// Model config (TOML), e.g. configs/tiny.toml.
    #[arg(long)]
    pub config: PathBuf,
    /// Seed of the initialisation (same seed, same bytes).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output directory (created if missing; files are replaced atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// Storage of the GGUF matrices: f32 or f16 (norms and biases stay f32).
    #[arg(long, default_value = "f32")]
    pub dtype: ExportDType,
    /// Also write the checkpoint (model.safetensors) into --out.
    #[arg(long)]
    pub checkpoint: bool,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> Result<ExitCode> {
    let Args { config, seed, out, dtype, checkpoint, json } = a;
    let dev = Device::Cpu;
    let cfg = ModelConfig::from_file(&config)?;
    let vm = init::init(&cfg, seed, &dev).context("initialising the model")?;
    if checkpoint {
        checkpoint::save(&out, &cfg, &vm.varmap)?;
    }
    export_with_summary(&cfg, &vm.varmap, &out, dtype, json)?;
    Ok(ExitCode::SUCCESS)
}
