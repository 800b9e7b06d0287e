//! `aerodpo-train export`: export a checkpoint (directory with model.safetensors +
//! config.toml) to model.gguf + mmproj.gguf + config.toml in --out.

use super::common::*;

#[derive(clap::Args)]
pub struct Args {
    /// Checkpoint directory, or its model.safetensors.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
    /// Storage of the GGUF matrices: f32 or f16.
    #[arg(long, default_value = "f32")]
    pub dtype: ExportDType,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> Result<ExitCode> {
    let Args { checkpoint, out, dtype, json } = a;
    let dev = Device::Cpu;
    let (cfg, vm) = checkpoint::load(&checkpoint, &dev)?;
    export_with_summary(&cfg, &vm.varmap, &out, dtype, json)?;
    Ok(ExitCode::SUCCESS)
}
