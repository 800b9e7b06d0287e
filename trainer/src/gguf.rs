//! GGUF export: `model.gguf` (arch `qwen3`, with the tokenizer) and `mmproj.gguf`
//! (`clip`, projector `mlp`) that stock llama.cpp + `mtmd` load.
//!
//! Files are written whole to a temporary sibling and renamed into place, so a
//! failed export never leaves a half-written model where a good one was.

use crate::config::ModelConfig;
use candle_core::quantized::gguf_file::Value;
use candle_core::quantized::{GgmlDType, QTensor};
use candle_core::Tensor;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The text model file name inside an export directory.
pub const MODEL_FILE: &str = "model.gguf";
/// The vision projector file name inside an export directory.
pub const MMPROJ_FILE: &str = "mmproj.gguf";

/// Storage type of the exported matrices (vectors always stay F32).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ExportDType {
    /// Everything F32 (bit-exact with candle's weights).
    #[default]
    F32,
    /// Matrices F16, norms and biases F32.
    F16,
}

impl std::str::FromStr for ExportDType {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.to_ascii_lowercase().as_str() {
            "f32" => Ok(Self::F32),
            "f16" => Ok(Self::F16),
            _ => Err(format!("unknown export dtype {s:?} (expected f32 or f16)")),
        }
    }
}

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// Creating the output directory or writing/renaming a file failed.
    #[error("cannot write {path}: {source}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A tensor could not be converted or serialized.
    #[error("cannot encode tensor {name} for {path}: {message}")]
    Encode {
        /// The file being written.
        path: PathBuf,
        /// The tensor.
        name: String,
        /// candle's message.
        message: String,
    },
}

/// True for tensors that belong in `mmproj.gguf`.
pub fn is_mmproj_tensor(name: &str) -> bool {
    name.starts_with("v.") || name.starts_with("mm.")
}

fn u32v(x: usize) -> Value {
    Value::U32(x as u32)
}

/// The `general.*` and `qwen3.*` metadata plus the tokenizer of the text GGUF.
pub fn text_metadata(cfg: &ModelConfig, dtype: ExportDType) -> Vec<(String, Value)> {
    let t = &cfg.text;
    let mut m: Vec<(String, Value)> = vec![
        ("general.architecture".into(), Value::String("qwen3".into())),
        ("general.name".into(), Value::String(cfg.name.clone())),
        ("general.file_type".into(), Value::U32(if dtype == ExportDType::F16 { 1 } else { 0 })),
        ("qwen3.context_length".into(), u32v(t.context_length)),
        ("qwen3.embedding_length".into(), u32v(t.hidden_size)),
        ("qwen3.block_count".into(), u32v(t.num_layers)),
        ("qwen3.feed_forward_length".into(), u32v(t.intermediate_size)),
        ("qwen3.attention.head_count".into(), u32v(t.num_heads)),
        ("qwen3.attention.head_count_kv".into(), u32v(t.num_kv_heads)),
        ("qwen3.attention.key_length".into(), u32v(t.head_dim)),
        ("qwen3.attention.value_length".into(), u32v(t.head_dim)),
        ("qwen3.attention.layer_norm_rms_epsilon".into(), Value::F32(t.rms_norm_eps)),
        ("qwen3.rope.freq_base".into(), Value::F32(t.rope_theta)),
        ("qwen3.rope.dimension_count".into(), u32v(t.head_dim)),
    ];
    m.extend(crate::vocab::gguf_metadata());
    m
}

/// The `clip.*` metadata of the mmproj GGUF.
pub fn mmproj_metadata(cfg: &ModelConfig, dtype: ExportDType) -> Vec<(String, Value)> {
    let v = &cfg.vision;
    let arr3 = |a: [f32; 3]| Value::Array(a.iter().map(|x| Value::F32(*x)).collect());
    let mut m = vec![
        ("general.architecture".into(), Value::String("clip".into())),
        ("general.name".into(), Value::String(format!("{}-mmproj", cfg.name))),
        ("general.file_type".into(), Value::U32(if dtype == ExportDType::F16 { 1 } else { 0 })),
        ("clip.projector_type".into(), Value::String("mlp".into())),
        ("clip.has_vision_encoder".into(), Value::Bool(true)),
        ("clip.has_text_encoder".into(), Value::Bool(false)),
        ("clip.use_gelu".into(), Value::Bool(true)),
        ("clip.vision.image_size".into(), u32v(v.image_size)),
        ("clip.vision.patch_size".into(), u32v(v.patch_size)),
        ("clip.vision.embedding_length".into(), u32v(v.hidden_size)),
        ("clip.vision.feed_forward_length".into(), u32v(v.intermediate_size)),
        ("clip.vision.block_count".into(), u32v(v.num_layers)),
        ("clip.vision.projection_dim".into(), u32v(cfg.text.hidden_size)),
        ("clip.vision.attention.head_count".into(), u32v(v.num_heads)),
        ("clip.vision.attention.layer_norm_epsilon".into(), Value::F32(v.layer_norm_eps)),
        ("clip.vision.image_mean".into(), arr3(v.image_mean)),
        ("clip.vision.image_std".into(), arr3(v.image_std)),
        // Run every block (llama.cpp's default stops one block early).
        ("clip.vision.feature_layer".into(), Value::Array(vec![Value::I32(v.num_layers as i32)])),
    ];
    // Only a stretched mosaic is declared, so padded models keep their bytes.
    if cfg.mosaic.fit != aerodpo_core::ImageFit::Pad {
        m.push((aerodpo_core::FIT_KEY.into(), Value::String(cfg.mosaic.fit.name().into())));
    }
    m
}

/// Writes one GGUF file (temp + rename).
pub fn write_gguf(path: &Path, metadata: &[(String, Value)], tensors: &[(String, QTensor)]) -> Result<(), ExportError> {
    let io = |source| ExportError::Io { path: path.to_path_buf(), source };
    let md: Vec<(&str, &Value)> = metadata.iter().map(|(k, v)| (k.as_str(), v)).collect();
    let ts: Vec<(&str, &QTensor)> = tensors.iter().map(|(k, v)| (k.as_str(), v)).collect();
    let mut buf = std::io::Cursor::new(Vec::new());
    candle_core::quantized::gguf_file::write(&mut buf, &md, &ts).map_err(|e| ExportError::Encode {
        path: path.to_path_buf(),
        name: "<file>".into(),
        message: e.to_string(),
    })?;
    crate::fsutil::write_atomic(path, buf.get_ref()).map_err(io)
}

fn encode(path: &Path, name: &str, t: &Tensor, dtype: ExportDType) -> Result<QTensor, ExportError> {
    let ggml = if dtype == ExportDType::F16 && t.rank() >= 2 { GgmlDType::F16 } else { GgmlDType::F32 };
    QTensor::quantize(t, ggml).map_err(|e| ExportError::Encode {
        path: path.to_path_buf(),
        name: name.to_string(),
        message: e.to_string(),
    })
}

/// Writes `model.gguf` and `mmproj.gguf` for the named weights into `dir`.
/// Returns the two paths.
pub fn export(
    cfg: &ModelConfig,
    weights: &BTreeMap<String, Tensor>,
    dir: &Path,
    dtype: ExportDType,
) -> Result<(PathBuf, PathBuf), ExportError> {
    std::fs::create_dir_all(dir).map_err(|source| ExportError::Io { path: dir.to_path_buf(), source })?;
    let model_path = dir.join(MODEL_FILE);
    let mmproj_path = dir.join(MMPROJ_FILE);
    let mut text = Vec::new();
    let mut vision = Vec::new();
    for (name, t) in weights {
        if is_mmproj_tensor(name) {
            vision.push((name.clone(), encode(&mmproj_path, name, t, dtype)?));
        } else {
            text.push((name.clone(), encode(&model_path, name, t, dtype)?));
        }
    }
    write_gguf(&model_path, &text_metadata(cfg, dtype), &text)?;
    write_gguf(&mmproj_path, &mmproj_metadata(cfg, dtype), &vision)?;
    write_model_card(cfg, dir)?;
    Ok((model_path, mmproj_path))
}

/// Declares in the directory's `model.toml` (the card the runtime reads) what
/// the model was trained on: its name and mosaic size, so that the runtime
/// refuses a frame of another size by name. Keys already there (adapter
/// scales) are kept.
pub fn write_model_card(cfg: &ModelConfig, dir: &Path) -> Result<(), ExportError> {
    let path = dir.join(aerodpo_runtime::model_dir::CARD_FILE);
    let io = |source| ExportError::Io { path: path.clone(), source };
    let mut card: toml::Table = match std::fs::read_to_string(&path) {
        Ok(text) => text.parse().map_err(|e: toml::de::Error| {
            io(std::io::Error::new(std::io::ErrorKind::InvalidData, e.message().to_string()))
        })?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => toml::Table::new(),
        Err(e) => return Err(io(e)),
    };
    let view = cfg.mosaic.view_size as i64;
    card.entry("name").or_insert_with(|| toml::Value::String(cfg.name.clone()));
    card.insert("mosaic".into(), toml::Value::Array(vec![toml::Value::Integer(view), toml::Value::Integer(2 * view)]));
    let text = toml::to_string(&card).map_err(|e| io(std::io::Error::other(e.to_string())))?;
    std::fs::write(&path, text).map_err(io)
}

/// A snapshot of a varmap's tensors, sorted by name.
pub fn weights_of(varmap: &candle_nn::VarMap) -> BTreeMap<String, Tensor> {
    let data = varmap.data().lock().expect("varmap lock");
    data.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect()
}
