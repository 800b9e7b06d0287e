//! Quantizing a whole model directory (text model, mmproj, adapters) into one
//! sibling directory per type, and keeping the model card's list of quantized
//! forms up to date.
//!
//! `quantize_model_dir(SRC, [q8_0, q4_k_m], OUT)` writes `OUT/<name>-q8_0/` and
//! `OUT/<name>-q4_k_m/`, each a complete model directory the runtime loads:
//! `model.gguf` quantized; `mmproj.gguf` quantized too when asked, else copied
//! (the real deployment keeps a bf16 projector); LoRA adapters copied (llama.cpp
//! applies them over any base type); other files copied. Each directory is
//! assembled under a temporary name and renamed into place when complete.

use crate::{quantize_file, QuantType, QuantizeError, QuantizeReport};
use aerodpo_runtime::model_dir::{MMPROJ_FILE, MODEL_FILE};
use serde::Serialize;
use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

/// The model card file of a model directory.
pub const CARD_FILE: &str = "README.md";
const BEGIN: &str = "<!-- quantized-forms:begin -->";
const END: &str = "<!-- quantized-forms:end -->";

/// Why a directory could not be quantized.
#[derive(Debug, thiserror::Error)]
pub enum ModelDirError {
    /// The source is not a model directory.
    #[error("{0} is not a model directory: it has no {MODEL_FILE}")]
    NotAModelDir(PathBuf),
    /// The output would overwrite the source.
    #[error("output directory {0} is the source directory")]
    SameDir(PathBuf),
    /// A file operation failed.
    #[error("{what} {path}: {source}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// The path.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// One file failed to quantize.
    #[error(transparent)]
    Quantize(#[from] QuantizeError),
}

fn io<'a>(what: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> ModelDirError + 'a {
    move |source| ModelDirError::Io { what, path: path.to_path_buf(), source }
}

/// The account of one quantized directory.
#[derive(Debug, Clone, Serialize)]
pub struct ModelDirReport {
    /// The target type.
    pub ty: QuantType,
    /// The directory written.
    pub dir: PathBuf,
    /// The text model's report.
    pub model: QuantizeReport,
    /// The projector's report, when it was quantized.
    pub mmproj: Option<QuantizeReport>,
    /// Files copied unchanged.
    pub copied: Vec<String>,
}

/// Quantizes `src` into `out/<name>-<type>/` for each type.
pub fn quantize_model_dir(
    src: &Path,
    types: &[QuantType],
    out: &Path,
    quantize_mmproj: bool,
    threads: usize,
) -> Result<Vec<ModelDirReport>, ModelDirError> {
    if !src.join(MODEL_FILE).is_file() {
        return Err(ModelDirError::NotAModelDir(src.to_path_buf()));
    }
    fs::create_dir_all(out).map_err(io("cannot create", out))?;
    let name = src
        .canonicalize()
        .ok()
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| "model".into());
    let mut reports = Vec::new();
    for &ty in types {
        let dest = out.join(format!("{name}-{ty}"));
        if dest.canonicalize().ok() == src.canonicalize().ok() {
            return Err(ModelDirError::SameDir(dest));
        }
        let tmp = out.join(format!(".{name}-{ty}.partial-{}", std::process::id()));
        let _ = fs::remove_dir_all(&tmp);
        fs::create_dir_all(&tmp).map_err(io("cannot create", &tmp))?;
        let result = build_one(src, &tmp, ty, quantize_mmproj, threads);
        let (model, mmproj, copied) = match result {
            Ok(r) => r,
            Err(e) => {
                let _ = fs::remove_dir_all(&tmp);
                return Err(e);
            }
        };
        let mut report = ModelDirReport { ty, dir: dest.clone(), model, mmproj, copied };
        write_card(src, &tmp, &report)?;
        // Swap in the complete directory; an older form is removed only after.
        let old = out.join(format!(".{name}-{ty}.old-{}", std::process::id()));
        let had_old = dest.exists();
        if had_old {
            fs::rename(&dest, &old).map_err(io("cannot move aside", &dest))?;
        }
        fs::rename(&tmp, &dest).map_err(io("cannot rename into place", &dest))?;
        if had_old {
            let _ = fs::remove_dir_all(&old);
        }
        report.model.output = dest.join(MODEL_FILE);
        if let Some(m) = report.mmproj.as_mut() {
            m.output = dest.join(MMPROJ_FILE);
        }
        reports.push(report);
    }
    update_source_card(src, &reports)?;
    Ok(reports)
}

type Built = (QuantizeReport, Option<QuantizeReport>, Vec<String>);

fn build_one(
    src: &Path,
    tmp: &Path,
    ty: QuantType,
    quantize_mmproj: bool,
    threads: usize,
) -> Result<Built, ModelDirError> {
    let model = quantize_file(&src.join(MODEL_FILE), &tmp.join(MODEL_FILE), ty, threads)?;
    let mut mmproj = None;
    let mut copied = Vec::new();
    let mut entries: Vec<_> =
        fs::read_dir(src).map_err(io("cannot list", src))?.filter_map(Result::ok).map(|e| e.path()).collect();
    entries.sort();
    for p in entries {
        let Some(fname) = p.file_name().map(|n| n.to_string_lossy().into_owned()) else { continue };
        if !p.is_file() || fname == MODEL_FILE || fname == CARD_FILE || fname.starts_with('.') {
            continue;
        }
        if fname == MMPROJ_FILE && quantize_mmproj {
            mmproj = Some(quantize_file(&p, &tmp.join(MMPROJ_FILE), ty, threads)?);
            continue;
        }
        let dst = tmp.join(&fname);
        fs::copy(&p, &dst).map_err(io("cannot copy", &p))?;
        copied.push(fname);
    }
    Ok((model, mmproj, copied))
}

fn form_row(r: &ModelDirReport) -> String {
    let mm = match &r.mmproj {
        Some(m) => format!("{} B ({})", m.output_bytes, m.ty),
        None => "copied".into(),
    };
    format!(
        "| `{}` | {} | {} B | {} | {} |",
        r.dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
        r.ty,
        r.model.output_bytes,
        mm,
        if r.model.fallbacks.is_empty() { "none".to_string() } else { r.model.fallbacks.len().to_string() }
    )
}

/// Markers of the part of a quantized card that `aerodpo-quantize model`
/// carries over from the card it replaces (what `report` measured).
const EVAL_BEGIN: &str = "<!-- evaluation:begin -->";
const EVAL_END: &str = "<!-- evaluation:end -->";

/// The quantized directory's card: short, in the Hugging Face layout,
/// generated from the report and linking back to the source's card for
/// everything else. An evaluation block of the card it replaces is kept.
fn write_card(src: &Path, tmp: &Path, r: &ModelDirReport) -> Result<(), ModelDirError> {
    let src_name = src
        .canonicalize()
        .ok()
        .and_then(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
        .unwrap_or_else(|| "model".into());
    let name = r.dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let ty = r.ty;
    let mut kinds: BTreeMap<&str, usize> = BTreeMap::new();
    for t in &r.model.tensors {
        *kinds.entry(t.to.as_str()).or_default() += 1;
    }
    let kinds: Vec<String> = kinds.iter().map(|(k, n)| format!("{n} {k}")).collect();
    let mm = match &r.mmproj {
        Some(m) => format!("quantized to {} ({} B)", m.ty, m.output_bytes),
        None => "copied unchanged".into(),
    };
    let mut s = format!(
        "---\nlicense: apache-2.0\nlibrary_name: gguf\npipeline_tag: robotics\nbase_model: {src_name}\n\
         base_model_relation: quantized\ntags: [gguf, robotics, vision-language-action, drone, aerodpo, simulation, {ty}]\n---\n\n\
         # {name} — the {ty} form of {src_name}\n\n\
         [`{src_name}`](../{src_name}/README.md) with its text decoder quantized to {ty} by llama.cpp's quantizer \
         (`aerodpo-quantize model`). What the model is, its intended use, how it was trained and its limitations: \
         [its card](../{src_name}/README.md).\n\n\
         - `model.gguf`: {bytes} B, tensors {kinds}.\n\
         - `mmproj.gguf`: {mm}; {copied} copied too.\n",
        bytes = r.model.output_bytes,
        kinds = kinds.join(", "),
        copied = {
            let others: Vec<String> = r.copied.iter().filter(|c| *c != MMPROJ_FILE).map(|c| format!("`{c}`")).collect();
            if others.is_empty() { "nothing else".to_string() } else { others.join(", ") }
        },
    );
    if r.model.fallbacks.is_empty() {
        s.push_str("- No tensor fell back to another type.\n");
    } else {
        for f in &r.model.fallbacks {
            s.push_str(&format!("- Fallback: `{}` wanted {}, got {} ({}).\n", f.name, f.wanted, f.got, f.reason));
        }
    }
    let parent = r.dir.parent().map(|p| p.display().to_string()).unwrap_or_else(|| ".".into());
    s.push_str(&format!(
        "\nDerived deterministically from the source (the same bytes on every run):\n\n```sh\naerodpo-quantize model {} --types {ty} --out {parent}\n```\n",
        src.display()
    ));
    let old = fs::read_to_string(r.dir.join(CARD_FILE)).unwrap_or_default();
    if let (Some(a), Some(b)) = (old.find(EVAL_BEGIN), old.find(EVAL_END)) {
        if b > a {
            s.push('\n');
            s.push_str(&old[a..b + EVAL_END.len()]);
            s.push('\n');
        }
    }
    let path = tmp.join(CARD_FILE);
    fs::write(&path, s).map_err(io("cannot write", &path))
}

fn strip_section(card: &str) -> String {
    match (card.find(BEGIN), card.find(END)) {
        (Some(a), Some(b)) if b > a => format!("{}{}", &card[..a], &card[b + END.len()..]).trim_end().to_string(),
        _ => card.trim_end().to_string(),
    }
}

/// Rewrites the "Quantized forms" section of the source card (between markers),
/// keeping rows for other types already listed.
fn update_source_card(src: &Path, reports: &[ModelDirReport]) -> Result<(), ModelDirError> {
    let path = src.join(CARD_FILE);
    let card = fs::read_to_string(&path).unwrap_or_default();
    let mut rows: Vec<String> = match (card.find(BEGIN), card.find(END)) {
        (Some(a), Some(b)) if b > a => {
            card[a..b].lines().filter(|l| l.starts_with("| `")).map(str::to_string).collect()
        }
        _ => Vec::new(),
    };
    for r in reports {
        let row = form_row(r);
        let key = row.split('|').nth(1).unwrap_or("").to_string();
        rows.retain(|old| old.split('|').nth(1).unwrap_or("") != key);
        rows.push(row);
    }
    rows.sort();
    let mut section = format!(
        "{BEGIN}\n## Quantized forms\n\n| directory | type | model.gguf | mmproj.gguf | fallbacks |\n|---|---|---|---|---|\n"
    );
    for r in rows {
        section.push_str(&r);
        section.push('\n');
    }
    section.push_str(END);
    let body = strip_section(&card);
    let new = if body.is_empty() { format!("{section}\n") } else { format!("{body}\n\n{section}\n") };
    let tmp = src.join(format!(".{CARD_FILE}.partial-{}", std::process::id()));
    fs::write(&tmp, new).map_err(io("cannot write", &tmp))?;
    fs::rename(&tmp, &path).map_err(io("cannot rename into place", &path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn section_is_replaced_not_duplicated() {
        let card = format!("# Model\n\ntext\n\n{BEGIN}\nold\n{END}\n");
        assert_eq!(strip_section(&card), "# Model\n\ntext");
        assert_eq!(strip_section("# Model\n"), "# Model");
    }
}
