//! # aerodpo-quantize
//!
//! GGUF quantization through llama.cpp's own `llama_model_quantize`, for text
//! models and mmproj (vision projector) files, with a per-tensor account of
//! what happened — in particular every tensor that *fell back* to another type
//! than the one asked for, and why.
//!
//! Outputs are written to a temporary file beside the destination and renamed
//! into place, so a half-written model is never left behind; the input is
//! only read.

#![warn(missing_docs)]

pub mod modeldir;
pub mod report;

use aerodpo_runtime::gguf::{GgufError, GgufHeader};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

/// A quantization target.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum QuantType {
    /// Half precision.
    F16,
    /// 8-bit blocks of 32 ("INT8").
    Q8_0,
    /// 4-bit blocks of 32.
    Q4_0,
    /// 4-bit K-quant, medium mix.
    Q4KM,
    /// 5-bit K-quant, medium mix.
    Q5KM,
}

impl QuantType {
    /// Every type, in the order of their names' listing.
    pub const ALL: [QuantType; 5] =
        [QuantType::F16, QuantType::Q8_0, QuantType::Q4_0, QuantType::Q4KM, QuantType::Q5KM];

    /// The name used on the command line and in file names.
    pub const fn name(self) -> &'static str {
        match self {
            QuantType::F16 => "f16",
            QuantType::Q8_0 => "q8_0",
            QuantType::Q4_0 => "q4_0",
            QuantType::Q4KM => "q4_k_m",
            QuantType::Q5KM => "q5_k_m",
        }
    }

    /// llama.cpp's `llama_ftype` for this target.
    pub const fn ftype(self) -> u32 {
        match self {
            QuantType::F16 => llama_cpp_sys_2::LLAMA_FTYPE_MOSTLY_F16,
            QuantType::Q8_0 => llama_cpp_sys_2::LLAMA_FTYPE_MOSTLY_Q8_0,
            QuantType::Q4_0 => llama_cpp_sys_2::LLAMA_FTYPE_MOSTLY_Q4_0,
            QuantType::Q4KM => llama_cpp_sys_2::LLAMA_FTYPE_MOSTLY_Q4_K_M,
            QuantType::Q5KM => llama_cpp_sys_2::LLAMA_FTYPE_MOSTLY_Q5_K_M,
        }
    }
}

impl fmt::Display for QuantType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown type name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown quantization type {0:?}; known types: f16, q8_0, q4_0, q4_k_m, q5_k_m")]
pub struct UnknownType(pub String);

impl FromStr for QuantType {
    type Err = UnknownType;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let l = s.trim().to_ascii_lowercase();
        QuantType::ALL.into_iter().find(|t| t.name() == l).ok_or_else(|| UnknownType(s.to_string()))
    }
}

/// Parses a comma-separated list of types (`q8_0,q4_k_m`), without duplicates.
pub fn parse_types(list: &str) -> Result<Vec<QuantType>, UnknownType> {
    let mut out = Vec::new();
    for part in list.split(',').filter(|p| !p.trim().is_empty()) {
        let t: QuantType = part.parse()?;
        if !out.contains(&t) {
            out.push(t);
        }
    }
    if out.is_empty() {
        return Err(UnknownType(list.to_string()));
    }
    Ok(out)
}

/// The name of a ggml tensor type id, as llama.cpp spells it.
pub fn ggml_type_name(id: u32) -> String {
    aerodpo_runtime::infer::ggml_type_name(id)
}

/// Why a quantization failed.
#[derive(Debug, thiserror::Error)]
pub enum QuantizeError {
    /// The input is not a readable, complete GGUF.
    #[error("input model: {0}")]
    Input(#[source] GgufError),
    /// The input is a LoRA adapter or another kind llama.cpp does not quantize.
    #[error("{path} is a GGUF of type {kind:?}; only models and mmproj files can be quantized")]
    NotAModel {
        /// The file.
        path: PathBuf,
        /// Its `general.type`.
        kind: String,
    },
    /// Output and input are the same file.
    #[error("output {0} is the input file; choose another output path (the input is never modified)")]
    SameFile(PathBuf),
    /// The output directory is missing or not writable.
    #[error("cannot write {path}: {source}")]
    Output {
        /// The path.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// llama.cpp refused.
    #[error("llama.cpp failed to quantize {input} to {ty}: {log}")]
    Llama {
        /// The input.
        input: PathBuf,
        /// The target type.
        ty: QuantType,
        /// The last lines llama.cpp logged.
        log: String,
    },
    /// The written file does not read back.
    #[error("the quantized file does not read back: {0}")]
    Readback(#[source] GgufError),
}

/// What happened to one tensor.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TensorReport {
    /// Tensor name.
    pub name: String,
    /// Dimensions (ggml order).
    pub dims: Vec<u64>,
    /// Type in the input.
    pub from: String,
    /// Type in the output.
    pub to: String,
}

/// A tensor that could not take the requested type.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Fallback {
    /// Tensor name.
    pub name: String,
    /// The type llama.cpp wanted for it.
    pub wanted: String,
    /// The type it got.
    pub got: String,
    /// Why, in llama.cpp's words (e.g. "ncols 64 not divisible by 256").
    pub reason: String,
}

/// The account of one quantization.
#[derive(Debug, Clone, Serialize)]
pub struct QuantizeReport {
    /// Input file.
    pub input: PathBuf,
    /// Output file.
    pub output: PathBuf,
    /// Target type.
    pub ty: QuantType,
    /// `general.architecture` of the input (`clip` for an mmproj).
    pub architecture: String,
    /// Input size, bytes.
    pub input_bytes: u64,
    /// Output size, bytes.
    pub output_bytes: u64,
    /// Every tensor, in file order.
    pub tensors: Vec<TensorReport>,
    /// Tensors that fell back to another type than llama.cpp wanted, with the reason.
    pub fallbacks: Vec<Fallback>,
    /// Count of tensors per output type.
    pub type_counts: BTreeMap<String, usize>,
}

impl QuantizeReport {
    /// A short human summary (one line per fallback).
    pub fn summary(&self) -> String {
        let mut s = format!(
            "{} → {} ({}, {}): {} → {} bytes ({:.2}×), tensors by type: {}",
            self.input.display(),
            self.output.display(),
            self.architecture,
            self.ty,
            self.input_bytes,
            self.output_bytes,
            self.input_bytes as f64 / self.output_bytes.max(1) as f64,
            self.type_counts.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
        );
        if self.fallbacks.is_empty() {
            s.push_str("\n  no tensor fell back");
        }
        for f in &self.fallbacks {
            s.push_str(&format!("\n  fallback: {} wanted {} got {} — {}", f.name, f.wanted, f.got, f.reason));
        }
        s
    }
}

/// Parses llama.cpp's fallback warnings:
/// `warning: NAME - ncols N not divisible by B (required for type T) -> falling back to U`.
fn parse_fallbacks(log: &str) -> Vec<Fallback> {
    let mut out = Vec::new();
    for line in log.lines() {
        let Some(rest) = line.trim_start().strip_prefix("warning:") else { continue };
        let Some(fb) = rest.find("-> falling back to") else { continue };
        let (head, tail) = rest.split_at(fb);
        let got = tail.trim_start_matches("-> falling back to").trim().to_string();
        let Some((name, why)) = head.split_once(" - ") else { continue };
        let wanted = why
            .split("required for type")
            .nth(1)
            .map(|w| w.trim().trim_end_matches([')', ' ']).trim().to_string())
            .unwrap_or_default();
        let reason = why.split('(').next().unwrap_or(why).split_whitespace().collect::<Vec<_>>().join(" ");
        let reason =
            if why.contains("unusual shape") { format!("{reason}; unusual shape, F16 required") } else { reason };
        out.push(Fallback { name: name.trim().to_string(), wanted, got, reason });
    }
    out
}

fn temp_path_for(output: &Path) -> PathBuf {
    let name = output.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "model.gguf".into());
    output.with_file_name(format!(".{name}.partial-{}", std::process::id()))
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(x), Ok(y)) => x == y,
        _ => false,
    }
}

/// Quantizes `input` to `output` as `ty` with `threads` threads (0 = all cores).
///
/// The input must be a complete GGUF model or mmproj. The output is written to a
/// temporary file beside `output`, read back, and renamed into place.
pub fn quantize_file(
    input: &Path,
    output: &Path,
    ty: QuantType,
    threads: usize,
) -> Result<QuantizeReport, QuantizeError> {
    let inh = GgufHeader::read(input).map_err(QuantizeError::Input)?;
    if let Some(kind) = inh.get_str("general.type") {
        if kind != "model" && kind != "mmproj" {
            return Err(QuantizeError::NotAModel { path: input.to_path_buf(), kind: kind.to_string() });
        }
    }
    if same_file(input, output) || input == output {
        return Err(QuantizeError::SameFile(output.to_path_buf()));
    }
    let dir = match output.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    if !dir.is_dir() {
        return Err(QuantizeError::Output {
            path: output.to_path_buf(),
            source: std::io::Error::new(
                std::io::ErrorKind::NotFound,
                format!("directory {} does not exist", dir.display()),
            ),
        });
    }
    let tmp = temp_path_for(output);
    // Fail early, with the OS's words, when the directory is not writable.
    std::fs::File::create(&tmp).map_err(|e| QuantizeError::Output { path: tmp.clone(), source: e })?;

    // llama.cpp has one process-wide log hook; the inference layer collects
    // the call's log (where the fallbacks are reported) under a lock.
    let (rc, log) = match aerodpo_runtime::infer::quantize_file(input, &tmp, ty.ftype(), threads as u32) {
        Ok(r) => r,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(QuantizeError::Output {
                path: output.to_path_buf(),
                source: std::io::Error::new(std::io::ErrorKind::InvalidInput, e.to_string()),
            });
        }
    };
    if rc != 0 {
        let _ = std::fs::remove_file(&tmp);
        let tail: Vec<&str> = log.lines().filter(|l| !l.trim().is_empty()).collect();
        let tail = tail[tail.len().saturating_sub(4)..].join(" | ");
        return Err(QuantizeError::Llama { input: input.to_path_buf(), ty, log: tail });
    }
    let outh = match GgufHeader::read(&tmp) {
        Ok(h) => h,
        Err(e) => {
            let _ = std::fs::remove_file(&tmp);
            return Err(QuantizeError::Readback(e));
        }
    };
    if let Err(e) = std::fs::rename(&tmp, output) {
        let _ = std::fs::remove_file(&tmp);
        return Err(QuantizeError::Output { path: output.to_path_buf(), source: e });
    }
    let by_name: BTreeMap<&str, u32> = outh.tensors.iter().map(|t| (t.name.as_str(), t.ggml_type)).collect();
    let mut tensors = Vec::new();
    let mut type_counts = BTreeMap::new();
    for t in &inh.tensors {
        let to = by_name.get(t.name.as_str()).map(|&id| ggml_type_name(id)).unwrap_or_else(|| "(dropped)".into());
        *type_counts.entry(to.clone()).or_insert(0) += 1;
        tensors.push(TensorReport {
            name: t.name.clone(),
            dims: t.dims.clone(),
            from: ggml_type_name(t.ggml_type),
            to,
        });
    }
    Ok(QuantizeReport {
        input: input.to_path_buf(),
        output: output.to_path_buf(),
        ty,
        architecture: inh.architecture().unwrap_or("?").to_string(),
        input_bytes: inh.file_len,
        output_bytes: outh.file_len,
        tensors,
        fallbacks: parse_fallbacks(&log),
        type_counts,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn type_names_roundtrip() {
        for t in QuantType::ALL {
            assert_eq!(t.name().parse::<QuantType>().unwrap(), t);
        }
        assert_eq!("Q4_K_M".parse::<QuantType>().unwrap(), QuantType::Q4KM);
        let e = "q3_k".parse::<QuantType>().unwrap_err();
        assert!(e.to_string().contains("q3_k") && e.to_string().contains("q8_0"));
        assert_eq!(parse_types("q8_0,q4_k_m,q8_0").unwrap(), vec![QuantType::Q8_0, QuantType::Q4KM]);
        assert!(parse_types("").is_err());
        assert!(parse_types("q8_0,int3").is_err());
    }

    #[test]
    fn fallback_lines_are_parsed() {
        let log = "llama_model_quantize_impl: ...\n\
                   warning: blk.0.ffn_down.weight             - ncols    160 not divisible by 256 (required for type    q4_K) -> falling back to    q5_0\n\
                   [ 1/ 9] token_embd.weight - [64, 1349], type = f32, converting to q8_0 .. size\n";
        let f = parse_fallbacks(log);
        assert_eq!(f.len(), 1);
        assert_eq!(f[0].name, "blk.0.ffn_down.weight");
        assert_eq!(f[0].wanted, "q4_K");
        assert_eq!(f[0].got, "q5_0");
        assert_eq!(f[0].reason, "ncols 160 not divisible by 256");
    }

    #[test]
    fn ggml_names() {
        assert_eq!(ggml_type_name(0), "f32");
        assert_eq!(ggml_type_name(8), "q8_0");
        assert_eq!(ggml_type_name(9999), "type#9999");
    }
}
