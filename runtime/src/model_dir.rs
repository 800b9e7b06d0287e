//! The model directory convention, shared by the tiny model and the real
//! Qwen3-VL-2B deployment:
//!
//! ```text
//! DIR/
//!   model.gguf        text decoder (F32/F16/Q8_0/Q4_K_M …), with its chat template
//!   mmproj.gguf       vision projector (`general.architecture = "clip"`)
//!   adapter*.gguf     optional LoRA adapter(s) for model.gguf, applied at load
//!   model.toml        optional card: `name`, and `[adapter_scales]` per file name
//! ```
//!
//! Every adapter is applied at scale 1.0 unless `model.toml` or the caller says
//! otherwise (`[adapter_scales] "adapter.gguf" = 0.5`). Other files (a trainer's
//! `config.toml`, a `README.md`) are ignored.
//!
//! [`ModelFiles::check`] reads the GGUF headers (never the weights) and rejects a
//! truncated file, a file of the wrong kind, a projector whose output width is not
//! the text model's embedding width and an adapter made for another base — each
//! with the file named — before llama.cpp is asked to load anything.

use crate::gguf::{GgufError, GgufHeader, Value};
use aerodpo_core::{ImageFit, FIT_KEY};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// File name of the text decoder.
pub const MODEL_FILE: &str = "model.gguf";
/// File name of the vision projector.
pub const MMPROJ_FILE: &str = "mmproj.gguf";
/// Prefix of LoRA adapter files.
pub const ADAPTER_PREFIX: &str = "adapter";
/// File name of the optional card.
pub const CARD_FILE: &str = "model.toml";

/// The optional `model.toml` card.
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelCard {
    /// A display name.
    #[serde(default)]
    pub name: Option<String>,
    /// Scale per adapter file name (default 1.0).
    #[serde(default)]
    pub adapter_scales: BTreeMap<String, f32>,
    /// The mosaic size the model was trained on, `[width, height]`; other sizes are rejected.
    #[serde(default)]
    pub mosaic: Option<[u32; 2]>,
}

/// One LoRA adapter and the scale it is applied with.
#[derive(Debug, Clone, PartialEq)]
pub struct AdapterFile {
    /// Path of the adapter GGUF.
    pub path: PathBuf,
    /// Scale (1.0 = as trained).
    pub scale: f32,
}

/// The files of one model directory.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelFiles {
    /// The directory.
    pub dir: PathBuf,
    /// `model.gguf`.
    pub model: PathBuf,
    /// `mmproj.gguf`.
    pub mmproj: PathBuf,
    /// `adapter*.gguf`, sorted by name.
    pub adapters: Vec<AdapterFile>,
    /// `model.toml`, when present.
    pub card: Option<ModelCard>,
}

/// What the header check found.
#[derive(Debug, Clone, PartialEq)]
pub struct ModelSummary {
    /// Text architecture (`general.architecture` of model.gguf).
    pub architecture: String,
    /// Text embedding width.
    pub n_embd: u64,
    /// Projector type (`clip.projector_type`).
    pub projector: String,
    /// Whether model.gguf carries `tokenizer.chat_template`.
    pub has_chat_template: bool,
    /// How the mosaic is fitted into the projector's square input
    /// (`aerodpo.image_fit` of mmproj.gguf; absent: padded by llama.cpp).
    pub image_fit: ImageFit,
    /// The projector's square input side, px (`clip.vision.image_size`; 0 when absent).
    pub image_size: u32,
}

/// Why a model directory cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ModelDirError {
    /// The directory is missing or unreadable.
    #[error("model directory {dir}: {source}")]
    Dir {
        /// The directory.
        dir: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A required file is absent.
    #[error("model directory {dir} has no {file} (expected model.gguf, mmproj.gguf, optional adapter*.gguf)")]
    Missing {
        /// The directory.
        dir: PathBuf,
        /// The file name.
        file: &'static str,
    },
    /// `model.toml` is not valid.
    #[error("{path}: {message}")]
    Card {
        /// The card.
        path: PathBuf,
        /// The TOML error.
        message: String,
    },
    /// A scale that is not finite.
    #[error("adapter scale {scale} for {name} is not a finite number")]
    BadScale {
        /// The adapter file name.
        name: String,
        /// The value.
        scale: f32,
    },
    /// A scale was given for an adapter the directory does not hold.
    #[error("a scale is given for adapter {name}, but {dir} holds no such adapter*.gguf")]
    UnknownAdapter {
        /// The name given.
        name: String,
        /// The directory.
        dir: PathBuf,
    },
    /// A GGUF header is unreadable or truncated.
    #[error(transparent)]
    Gguf(#[from] GgufError),
    /// A file is a GGUF of the wrong kind.
    #[error("{path} is not a {expected}: {found}")]
    WrongKind {
        /// The file.
        path: PathBuf,
        /// What was expected.
        expected: &'static str,
        /// What it is.
        found: String,
    },
    /// The projector's output width differs from the text model's embedding width.
    #[error("{mmproj} projects to {mmproj_embd} dimensions but {model} embeds in {n_embd}: the projector belongs to another text model")]
    MmprojMismatch {
        /// The projector.
        mmproj: PathBuf,
        /// Its output width.
        mmproj_embd: u64,
        /// The text model.
        model: PathBuf,
        /// Its embedding width.
        n_embd: u64,
    },
    /// An adapter was made for a different base model.
    #[error("adapter {adapter} does not fit {model}: {why}")]
    AdapterMismatch {
        /// The adapter.
        adapter: PathBuf,
        /// The base model.
        model: PathBuf,
        /// What differs.
        why: String,
    },
}

impl ModelFiles {
    /// Finds the files of `dir` by the convention; `scales` override the card's scales.
    pub fn discover(dir: &Path, scales: &BTreeMap<String, f32>) -> Result<Self, ModelDirError> {
        let rd = std::fs::read_dir(dir).map_err(|e| ModelDirError::Dir { dir: dir.to_path_buf(), source: e })?;
        let mut adapters = Vec::new();
        for e in rd {
            let e = e.map_err(|e| ModelDirError::Dir { dir: dir.to_path_buf(), source: e })?;
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with(ADAPTER_PREFIX) && name.ends_with(".gguf") && e.path().is_file() {
                adapters.push(name);
            }
        }
        adapters.sort();
        let model = dir.join(MODEL_FILE);
        if !model.is_file() {
            return Err(ModelDirError::Missing { dir: dir.to_path_buf(), file: MODEL_FILE });
        }
        let mmproj = dir.join(MMPROJ_FILE);
        if !mmproj.is_file() {
            return Err(ModelDirError::Missing { dir: dir.to_path_buf(), file: MMPROJ_FILE });
        }
        let card_path = dir.join(CARD_FILE);
        let card = if card_path.is_file() {
            let text = std::fs::read_to_string(&card_path)
                .map_err(|e| ModelDirError::Card { path: card_path.clone(), message: e.to_string() })?;
            Some(
                toml::from_str::<ModelCard>(&text)
                    .map_err(|e| ModelDirError::Card { path: card_path.clone(), message: e.to_string() })?,
            )
        } else {
            None
        };
        let mut all_scales = card.as_ref().map(|c| c.adapter_scales.clone()).unwrap_or_default();
        all_scales.extend(scales.iter().map(|(k, v)| (k.clone(), *v)));
        for (name, &scale) in &all_scales {
            if !adapters.contains(name) {
                return Err(ModelDirError::UnknownAdapter { name: name.clone(), dir: dir.to_path_buf() });
            }
            if !scale.is_finite() {
                return Err(ModelDirError::BadScale { name: name.clone(), scale });
            }
        }
        let adapters = adapters
            .into_iter()
            .map(|n| AdapterFile { scale: all_scales.get(&n).copied().unwrap_or(1.0), path: dir.join(n) })
            .collect();
        Ok(ModelFiles { dir: dir.to_path_buf(), model, mmproj, adapters, card })
    }

    /// Reads every header and checks that the files fit together.
    pub fn check(&self) -> Result<ModelSummary, ModelDirError> {
        let m = GgufHeader::read(&self.model)?;
        let arch = m.architecture().unwrap_or("").to_string();
        if arch.is_empty() || arch == "clip" || m.get_str("general.type") == Some("adapter") {
            return Err(ModelDirError::WrongKind {
                path: self.model.clone(),
                expected: "text decoder GGUF",
                found: format!(
                    "general.architecture = {arch:?}, general.type = {:?}",
                    m.get_str("general.type").unwrap_or("")
                ),
            });
        }
        let n_embd = m.get_u64(&format!("{arch}.embedding_length")).ok_or_else(|| ModelDirError::WrongKind {
            path: self.model.clone(),
            expected: "text decoder GGUF",
            found: format!("it has no {arch}.embedding_length"),
        })?;
        let p = GgufHeader::read(&self.mmproj)?;
        if p.architecture() != Some("clip") || p.get("clip.has_vision_encoder") != Some(&Value::Bool(true)) {
            return Err(ModelDirError::WrongKind {
                path: self.mmproj.clone(),
                expected: "vision projector (clip) GGUF",
                found: format!("general.architecture = {:?}", p.architecture().unwrap_or("")),
            });
        }
        let projector = p.get_str("clip.projector_type").unwrap_or("mlp").to_string();
        // The LLaVA-style MLP projector's width is its last layer's row count; other
        // projector types (Qwen-VL mergers with deepstack …) are checked by mtmd itself.
        if projector == "mlp" {
            if let Some(t) = p.tensor("mm.2.weight") {
                let out = t.dims.get(1).copied().unwrap_or(0);
                if out != n_embd {
                    return Err(ModelDirError::MmprojMismatch {
                        mmproj: self.mmproj.clone(),
                        mmproj_embd: out,
                        model: self.model.clone(),
                        n_embd,
                    });
                }
            }
        }
        let (image_fit, image_size) = projector_fit(&p)?;
        for a in &self.adapters {
            check_adapter(&m, &arch, &a.path)?;
        }
        Ok(ModelSummary {
            architecture: arch,
            n_embd,
            projector,
            has_chat_template: m.get_str("tokenizer.chat_template").is_some(),
            image_fit,
            image_size,
        })
    }
}

/// How the projector whose header is `p` takes a mosaic: its `aerodpo.image_fit`
/// (absent: padded by llama.cpp) and its square side (`clip.vision.image_size`, 0
/// when absent). An unknown fit, or a stretch without a size, is refused by name.
pub fn projector_fit(p: &GgufHeader) -> Result<(ImageFit, u32), ModelDirError> {
    let wrong =
        |expected: &'static str, found: String| ModelDirError::WrongKind { path: p.path.clone(), expected, found };
    let image_fit = match p.get(FIT_KEY) {
        None => ImageFit::Pad,
        Some(Value::Str(name)) => name
            .parse::<ImageFit>()
            .map_err(|e| wrong("vision projector with a known image fit", format!("{FIT_KEY}: {e}")))?,
        Some(other) => {
            return Err(wrong(
                "vision projector with a known image fit",
                format!("{FIT_KEY} is {other:?}, not a string"),
            ))
        }
    };
    let size = p.get_u64("clip.vision.image_size").unwrap_or(0);
    match u32::try_from(size) {
        Ok(s) if s > 0 || image_fit == ImageFit::Pad => Ok((image_fit, s)),
        _ => Err(wrong(
            "vision projector with a usable clip.vision.image_size",
            format!("clip.vision.image_size = {size} with {FIT_KEY} = {image_fit}"),
        )),
    }
}

fn check_adapter(base: &GgufHeader, arch: &str, path: &Path) -> Result<(), ModelDirError> {
    let a = GgufHeader::read(path)?;
    let mismatch =
        |why: String| ModelDirError::AdapterMismatch { adapter: path.to_path_buf(), model: base.path.clone(), why };
    if a.get_str("general.type") != Some("adapter") || a.get_str("adapter.type") != Some("lora") {
        return Err(ModelDirError::WrongKind {
            path: path.to_path_buf(),
            expected: "LoRA adapter GGUF (general.type = \"adapter\", adapter.type = \"lora\")",
            found: format!(
                "general.type = {:?}, adapter.type = {:?}",
                a.get_str("general.type").unwrap_or(""),
                a.get_str("adapter.type").unwrap_or("")
            ),
        });
    }
    let a_arch = a.architecture().unwrap_or("");
    if a_arch != arch {
        return Err(mismatch(format!("it is for architecture {a_arch:?}, the base is {arch:?}")));
    }
    let mut pairs = 0usize;
    for t in &a.tensors {
        let (target, is_a) = if let Some(n) = t.name.strip_suffix(".lora_a") {
            (n, true)
        } else if let Some(n) = t.name.strip_suffix(".lora_b") {
            (n, false)
        } else {
            return Err(mismatch(format!("tensor {:?} is neither lora_a nor lora_b", t.name)));
        };
        let Some(b) = base.tensor(target) else {
            return Err(mismatch(format!("it adapts {target:?}, which the base does not have")));
        };
        // The token embeddings are a lookup that llama.cpp adapts with a flipped
        // pair and asserts on in the graph (a process abort, not an error); the
        // runtime also feeds text as rows of the unadapted table. Refused here.
        if target.ends_with("token_embd.weight") {
            return Err(mismatch(format!(
                "it adapts the token embeddings ({target}), which this runtime does not apply; \
                 merge that part into the base model"
            )));
        }
        // lora_a: [n_in, r], lora_b: [r, n_out]; the base weight is [n_in, n_out].
        let (want, got, side) =
            if is_a { (b.dims.first(), t.dims.first(), "input") } else { (b.dims.get(1), t.dims.get(1), "output") };
        if want != got {
            return Err(mismatch(format!(
                "{} has {side} width {:?} but {target} has {:?}",
                t.name,
                got.copied().unwrap_or(0),
                want.copied().unwrap_or(0)
            )));
        }
        pairs += usize::from(is_a);
    }
    if pairs == 0 {
        return Err(mismatch("it holds no lora_a/lora_b tensor pairs".into()));
    }
    Ok(())
}
