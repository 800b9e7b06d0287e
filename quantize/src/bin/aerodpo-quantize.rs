//! `aerodpo-quantize`: GGUF quantization through llama.cpp, judged by what the policy does.

use aerodpo_quantize::modeldir::quantize_model_dir;
use aerodpo_quantize::report::{quality_report, ReportConfig};
use aerodpo_quantize::{parse_types, quantize_file, QuantType};
use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

/// Quantize AeroDPO GGUF models (text decoder and mmproj) with llama.cpp's own
/// quantizer, reporting every tensor that fell back to another type and why.
///
/// Quantize one file:    aerodpo-quantize IN.gguf OUT.gguf --type q8_0
/// Quantize a model dir: aerodpo-quantize model DIR --types q8_0,q4_k_m --out DIR
#[derive(Parser, Debug)]
#[command(version, args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Cmd>,
    #[command(flatten)]
    file: FileArgs,
}

#[derive(Args, Debug)]
struct FileArgs {
    /// Input GGUF (a text model or an mmproj). It is only read.
    #[arg(required = true)]
    input: Option<PathBuf>,
    /// Output GGUF; written to a temporary file beside it and renamed when complete.
    #[arg(required = true)]
    output: Option<PathBuf>,
    /// Target type: f16, q8_0 (INT8), q4_0, q4_k_m, q5_k_m.
    #[arg(long = "type", short = 't', required = true)]
    ty: Option<QuantType>,
    /// Quantization threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Quantize a model directory (model.gguf, mmproj.gguf, adapters) into
    /// OUT/<name>-<type>/ per type, and list the forms in the source's README.md.
    Model {
        /// The model directory.
        dir: PathBuf,
        /// Comma-separated types, e.g. q8_0,q4_k_m.
        #[arg(long, default_value = "q8_0,q4_k_m")]
        types: String,
        /// Where the quantized directories go.
        #[arg(long)]
        out: PathBuf,
        /// Quantize mmproj.gguf too (default: copy it unchanged, as the real deployment keeps bf16).
        #[arg(long)]
        quantize_mmproj: bool,
        /// Quantization threads (0 = all cores).
        #[arg(long, default_value_t = 0)]
        threads: usize,
        /// Print the reports as JSON on stdout.
        #[arg(long)]
        json: bool,
    },
    /// Judge quantized forms by what the policy does: on N observations recorded
    /// from the world (the expert's flights, fixed for a given split), each form's
    /// action agreement with the unquantized model, mean |Δbin| per axis, file size
    /// and decision latency; with --episodes, closed-loop SR/CR per form.
    Report {
        /// The unquantized model directory (model.gguf + mmproj.gguf).
        #[arg(long)]
        model: PathBuf,
        /// Comma-separated types to judge, e.g. f16,q8_0,q4_k_m.
        #[arg(long, default_value = "f16,q8_0,q4_k_m")]
        types: String,
        /// Observations to compare on.
        #[arg(long, default_value_t = 200)]
        observations: usize,
        /// Split the observations are recorded on.
        #[arg(long, default_value = "seen")]
        observation_split: aerodpo_sim::Split,
        /// View size of the model's mosaic (96 for the tiny model, 384 for the real one).
        #[arg(long, default_value_t = 96)]
        view_size: u32,
        /// Closed-loop episodes per form (0 = none).
        #[arg(long, default_value_t = 0)]
        episodes: u32,
        /// Split of the closed-loop episodes.
        #[arg(long, default_value = "seen")]
        split: aerodpo_sim::Split,
        /// Decoder threads (default: physical cores).
        #[arg(long)]
        threads: Option<u32>,
        /// Print the report as JSON on stdout (else a Markdown table).
        #[arg(long)]
        json: bool,
    },
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Some(Cmd::Model { dir, types, out, quantize_mmproj, threads, json }) => {
            let types = parse_types(&types)?;
            let reports = quantize_model_dir(&dir, &types, &out, quantize_mmproj, threads)
                .with_context(|| format!("quantizing model directory {}", dir.display()))?;
            if json {
                println!("{}", serde_json::to_string_pretty(&reports)?);
            } else {
                for r in &reports {
                    println!("{}: {}", r.dir.display(), r.model.summary());
                    if let Some(m) = &r.mmproj {
                        println!("  mmproj: {}", m.summary());
                    }
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        Some(Cmd::Report {
            model,
            types,
            observations,
            observation_split,
            view_size,
            episodes,
            split,
            threads,
            json,
        }) => {
            if observations == 0 {
                bail!("--observations must be at least 1");
            }
            if view_size == 0 || view_size > 1024 {
                bail!("--view-size {view_size} is outside 1..=1024");
            }
            let cfg = ReportConfig {
                model,
                types: parse_types(&types)?,
                observations,
                observation_split,
                view_size,
                episodes,
                split,
                threads,
            };
            let r = quality_report(&cfg)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                print!("{}", r.table());
            }
            Ok(ExitCode::SUCCESS)
        }
        None => {
            let f = cli.file;
            let (Some(input), Some(output), Some(ty)) = (f.input, f.output, f.ty) else {
                bail!("usage: aerodpo-quantize IN.gguf OUT.gguf --type TYPE (see --help)");
            };
            let r = quantize_file(&input, &output, ty, f.threads)?;
            if f.json {
                println!("{}", serde_json::to_string_pretty(&r)?);
            } else {
                println!("{}", r.summary());
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn main() -> ExitCode {
    match run(Cli::parse()) {
        Ok(c) => c,
        Err(e) => {
            eprintln!("aerodpo-quantize: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
