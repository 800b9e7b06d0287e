//! Checkpoints: a directory holding `model.safetensors` (every tensor under its
//! GGUF name) and `config.toml` (the [`ModelConfig`] it was built with).
//!
//! Loading checks the file against the config: a missing, extra or differently
//! shaped tensor, or a truncated file, is an error naming the file and the tensor.

use crate::config::{ConfigError, ModelConfig};
use crate::init::{build, VarModel};
use candle_core::Device;
use std::path::{Path, PathBuf};

/// The weights file inside a checkpoint directory.
pub const WEIGHTS_FILE: &str = "model.safetensors";
/// The config file inside a checkpoint (and export) directory.
pub const CONFIG_FILE: &str = "config.toml";

/// Why a checkpoint could not be saved.
#[derive(Debug, thiserror::Error)]
pub enum SaveError {
    /// Writing a file failed.
    #[error("cannot write checkpoint file {path}: {message}")]
    Write {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
}

/// Why a checkpoint could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The path is neither a checkpoint directory nor a weights file.
    #[error(
        "checkpoint {0} does not exist (give a checkpoint directory, its model.safetensors, or an exported model directory)"
    )]
    Absent(PathBuf),
    /// The config beside the weights is missing or invalid.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The weights file cannot be read or is not valid safetensors (e.g. truncated).
    #[error("checkpoint {path} is unreadable or truncated: {message}")]
    Unreadable {
        /// The weights file.
        path: PathBuf,
        /// The reader's message.
        message: String,
    },
    /// A tensor the config needs is absent.
    #[error("checkpoint {path} lacks tensor {name} (shape {expected:?}) that its config requires")]
    Missing {
        /// The weights file.
        path: PathBuf,
        /// The tensor.
        name: String,
        /// Its shape under the config.
        expected: Vec<usize>,
    },
    /// A tensor has another shape than the config implies.
    #[error("checkpoint {path}: tensor {name} has shape {found:?}, the config requires {expected:?}")]
    ShapeMismatch {
        /// The weights file.
        path: PathBuf,
        /// The tensor.
        name: String,
        /// Shape under the config.
        expected: Vec<usize>,
        /// Shape in the file.
        found: Vec<usize>,
    },
    /// The file holds a tensor the model does not have.
    #[error("checkpoint {path} holds tensor {name}, which a model of its config does not have")]
    Unexpected {
        /// The weights file.
        path: PathBuf,
        /// The tensor.
        name: String,
    },
    /// The model could not be built.
    #[error("cannot build the model for checkpoint {path}: {message}")]
    Build {
        /// The checkpoint.
        path: PathBuf,
        /// candle's message.
        message: String,
    },
}

/// Resolves a checkpoint argument: the directory, or its `model.safetensors`.
pub fn resolve(path: &Path) -> (PathBuf, PathBuf) {
    if path.is_dir() {
        (path.join(WEIGHTS_FILE), path.join(CONFIG_FILE))
    } else {
        let dir = path.parent().unwrap_or(Path::new("."));
        (path.to_path_buf(), dir.join(CONFIG_FILE))
    }
}

/// Saves weights and config into `dir` (created if needed), each atomically.
pub fn save(dir: &Path, cfg: &ModelConfig, varmap: &candle_nn::VarMap) -> Result<(), SaveError> {
    let err = |path: &Path, message: String| SaveError::Write { path: path.to_path_buf(), message };
    std::fs::create_dir_all(dir).map_err(|e| err(dir, e.to_string()))?;
    let weights = crate::gguf::weights_of(varmap);
    let wpath = dir.join(WEIGHTS_FILE);
    let bytes = safetensors::serialize(weights.iter().map(|(k, v)| (k.as_str(), v)), None)
        .map_err(|e| err(&wpath, e.to_string()))?;
    crate::fsutil::write_atomic(&wpath, &bytes).map_err(|e| err(&wpath, e.to_string()))?;
    let cpath = dir.join(CONFIG_FILE);
    crate::fsutil::write_atomic(&cpath, cfg.to_toml_string().as_bytes()).map_err(|e| err(&cpath, e.to_string()))
}

/// True when `path` is an exported model directory (`model.gguf`, `mmproj.gguf`
/// and `config.toml`) without checkpoint weights of its own.
pub fn is_export_dir(path: &Path) -> bool {
    path.is_dir()
        && !path.join(WEIGHTS_FILE).exists()
        && path.join(crate::gguf::MODEL_FILE).is_file()
        && path.join(crate::gguf::MMPROJ_FILE).is_file()
}

/// Loads an exported model directory (`model.gguf` + `mmproj.gguf` +
/// `config.toml`) as a checkpoint: every tensor is read back to F32 (an F16
/// export gives its F16 values). Training-only heads are not part of an export
/// and start afresh. Missing, extra or differently shaped tensors are errors
/// naming the file and the tensor.
pub fn load_export(dir: &Path, dev: &Device) -> Result<(ModelConfig, VarModel), LoadError> {
    use candle_core::quantized::gguf_file;
    let cfg = ModelConfig::from_file(&dir.join(CONFIG_FILE))?;
    let vm = build(&cfg, dev).map_err(|e| LoadError::Build { path: dir.into(), message: e.to_string() })?;
    let data = vm.varmap.data().lock().expect("varmap lock");
    let mut seen = std::collections::BTreeSet::new();
    for file in [crate::gguf::MODEL_FILE, crate::gguf::MMPROJ_FILE] {
        let path = dir.join(file);
        let unreadable = |message: String| LoadError::Unreadable { path: path.clone(), message };
        let mut f = std::fs::File::open(&path).map_err(|e| unreadable(e.to_string()))?;
        let content = gguf_file::Content::read(&mut f).map_err(|e| unreadable(e.to_string()))?;
        let mut names: Vec<&String> = content.tensor_infos.keys().collect();
        names.sort();
        for name in names {
            let Some(var) = data.get(name) else {
                return Err(LoadError::Unexpected { path: path.clone(), name: name.clone() });
            };
            let q = content.tensor(&mut f, name, dev).map_err(|e| unreadable(format!("tensor {name}: {e}")))?;
            let t = q.dequantize(dev).map_err(|e| unreadable(format!("tensor {name}: {e}")))?;
            if t.dims() != var.dims() {
                return Err(LoadError::ShapeMismatch {
                    path: path.clone(),
                    name: name.clone(),
                    expected: var.dims().to_vec(),
                    found: t.dims().to_vec(),
                });
            }
            var.set(&t).map_err(|e| unreadable(format!("tensor {name}: {e}")))?;
            seen.insert(name.clone());
        }
    }
    let mut wanted: Vec<&String> = data.keys().collect();
    wanted.sort();
    if let Some(name) = wanted.into_iter().find(|n| !seen.contains(*n)) {
        let file = if crate::gguf::is_mmproj_tensor(name) { crate::gguf::MMPROJ_FILE } else { crate::gguf::MODEL_FILE };
        return Err(LoadError::Missing {
            path: dir.join(file),
            name: name.clone(),
            expected: data[name].dims().to_vec(),
        });
    }
    drop(data);
    Ok((cfg, vm))
}

/// Loads a checkpoint (directory or its weights file) onto `dev`; an exported
/// model directory without checkpoint weights is read from its GGUF files
/// ([`load_export`]).
pub fn load(path: &Path, dev: &Device) -> Result<(ModelConfig, VarModel), LoadError> {
    if !path.exists() {
        return Err(LoadError::Absent(path.to_path_buf()));
    }
    if is_export_dir(path) {
        return load_export(path, dev);
    }
    let (wpath, cpath) = resolve(path);
    let cfg = ModelConfig::from_file(&cpath)?;
    let vm = build(&cfg, dev).map_err(|e| LoadError::Build { path: path.into(), message: e.to_string() })?;
    let unreadable = |message: String| LoadError::Unreadable { path: wpath.clone(), message };
    let bytes = std::fs::read(&wpath).map_err(|e| unreadable(e.to_string()))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| unreadable(e.to_string()))?;
    let data = vm.varmap.data().lock().expect("varmap lock");
    let mut names: Vec<String> = st.names().into_iter().map(|s| s.to_string()).collect();
    names.sort();
    for name in &names {
        if !data.contains_key(name) {
            return Err(LoadError::Unexpected { path: wpath.clone(), name: name.clone() });
        }
    }
    let mut wanted: Vec<&String> = data.keys().collect();
    wanted.sort();
    for name in wanted {
        let var = &data[name];
        let expected = var.dims().to_vec();
        let view = st.tensor(name).map_err(|_| LoadError::Missing {
            path: wpath.clone(),
            name: name.clone(),
            expected: expected.clone(),
        })?;
        if view.shape() != expected.as_slice() {
            return Err(LoadError::ShapeMismatch {
                path: wpath.clone(),
                name: name.clone(),
                expected,
                found: view.shape().to_vec(),
            });
        }
        if view.dtype() != safetensors::Dtype::F32 {
            return Err(unreadable(format!("tensor {name} is {:?}, F32 expected", view.dtype())));
        }
        let vals: Vec<f32> =
            view.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        let t = candle_core::Tensor::from_vec(vals, expected, dev).map_err(|e| unreadable(e.to_string()))?;
        var.set(&t).map_err(|e| unreadable(e.to_string()))?;
    }
    drop(data);
    Ok((cfg, vm))
}

/// Why checkpoints could not be averaged.
#[derive(Debug, thiserror::Error)]
pub enum AverageError {
    /// Fewer than two checkpoints were given.
    #[error("averaging needs at least two checkpoints, got {0}")]
    TooFew(usize),
    /// The weights do not match the checkpoints.
    #[error("{weights} averaging weights for {checkpoints} checkpoints: give one weight per checkpoint")]
    WeightCount {
        /// Number of weights given.
        weights: usize,
        /// Number of checkpoints given.
        checkpoints: usize,
    },
    /// A weight is negative or not finite, or all are zero.
    #[error("averaging weights must be finite, non-negative and not all zero, got {0:?}")]
    BadWeights(Vec<f64>),
    /// A checkpoint was built with another model config than the first.
    #[error(
        "checkpoint {path} has another model config than {first}: only checkpoints of one architecture can be averaged"
    )]
    ConfigMismatch {
        /// The checkpoint that differs.
        path: PathBuf,
        /// The first checkpoint.
        first: PathBuf,
    },
    /// A checkpoint could not be loaded.
    #[error(transparent)]
    Load(#[from] LoadError),
    /// The tensor arithmetic failed.
    #[error("averaging tensor {name}: {message}")]
    Tensor {
        /// The tensor.
        name: String,
        /// candle's message.
        message: String,
    },
}

/// The normalised averaging weights: uniform without `weights`, else `weights / sum`.
pub fn average_weights(checkpoints: usize, weights: Option<&[f64]>) -> Result<Vec<f64>, AverageError> {
    if checkpoints < 2 {
        return Err(AverageError::TooFew(checkpoints));
    }
    let w = match weights {
        None => vec![1.0; checkpoints],
        Some(w) if w.len() != checkpoints => return Err(AverageError::WeightCount { weights: w.len(), checkpoints }),
        Some(w) => w.to_vec(),
    };
    let sum: f64 = w.iter().sum();
    if w.iter().any(|x| !x.is_finite() || *x < 0.0) || sum <= 0.0 || !sum.is_finite() {
        return Err(AverageError::BadWeights(w));
    }
    Ok(w.iter().map(|x| x / sum).collect())
}

/// Weight-space average of checkpoints of one architecture (a "model soup"):
/// every tensor becomes `Σ wᵢ·tensorᵢ` with the normalised weights of
/// [`average_weights`]. Meaningful for fine-tunes of one common ancestor, whose
/// weights lie in one basin. Returns the config, the averaged model and the
/// normalised weights.
pub fn average(
    paths: &[PathBuf],
    weights: Option<&[f64]>,
    dev: &Device,
) -> Result<(ModelConfig, VarModel, Vec<f64>), AverageError> {
    let w = average_weights(paths.len(), weights)?;
    let (cfg, acc) = load(&paths[0], dev)?;
    let tensor_err = |name: &str| {
        let name = name.to_string();
        move |e: candle_core::Error| AverageError::Tensor { name, message: e.to_string() }
    };
    let acc_data = acc.varmap.data().lock().expect("varmap lock");
    for (name, var) in acc_data.iter() {
        var.set(&var.as_tensor().affine(w[0], 0.0).map_err(tensor_err(name))?).map_err(tensor_err(name))?;
    }
    for (path, &k) in paths[1..].iter().zip(&w[1..]) {
        let (other_cfg, other) = load(path, dev)?;
        if other_cfg != cfg {
            return Err(AverageError::ConfigMismatch { path: path.clone(), first: paths[0].clone() });
        }
        let other_data = other.varmap.data().lock().expect("varmap lock");
        for (name, var) in acc_data.iter() {
            let term = other_data[name].as_tensor().affine(k, 0.0).map_err(tensor_err(name))?;
            var.set(&(var.as_tensor() + term).map_err(tensor_err(name))?).map_err(tensor_err(name))?;
        }
    }
    drop(acc_data);
    Ok((cfg, acc, w))
}
