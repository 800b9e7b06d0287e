//! The model configuration (`configs/*.toml`): sizes of the text decoder, the
//! vision encoder and the mosaic, parsed and validated at the edge.

use aerodpo_core::ImageFit;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Text decoder sizes (llama.cpp arch `qwen3`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TextConfig {
    /// Hidden size (`qwen3.embedding_length`).
    pub hidden_size: usize,
    /// Decoder blocks (`qwen3.block_count`).
    pub num_layers: usize,
    /// Query heads (`qwen3.attention.head_count`).
    pub num_heads: usize,
    /// Key/value heads (`qwen3.attention.head_count_kv`), divides `num_heads`.
    pub num_kv_heads: usize,
    /// Per-head size (`qwen3.attention.key_length`).
    pub head_dim: usize,
    /// SwiGLU inner size (`qwen3.feed_forward_length`).
    pub intermediate_size: usize,
    /// RMSNorm epsilon.
    pub rms_norm_eps: f32,
    /// RoPE base frequency.
    pub rope_theta: f32,
    /// Context length written to the GGUF.
    pub context_length: usize,
}

/// Vision encoder sizes (llama.cpp `clip`, projector type `mlp`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VisionConfig {
    /// Side of the square the mosaic is padded to (`clip.vision.image_size`).
    pub image_size: usize,
    /// Patch side (`clip.vision.patch_size`), divides `image_size`.
    pub patch_size: usize,
    /// Encoder width (`clip.vision.embedding_length`).
    pub hidden_size: usize,
    /// Encoder blocks (`clip.vision.block_count`); all of them run.
    pub num_layers: usize,
    /// Attention heads.
    pub num_heads: usize,
    /// MLP inner size; must differ from `hidden_size` (llama.cpp swaps up/down otherwise).
    pub intermediate_size: usize,
    /// Inner size of the `mm.0` → GELU → `mm.2` projector.
    pub projector_hidden: usize,
    /// LayerNorm epsilon.
    pub layer_norm_eps: f32,
    /// Per-channel mean used in `(x/255 − mean)/std`.
    pub image_mean: [f32; 3],
    /// Per-channel std used in `(x/255 − mean)/std`.
    pub image_std: [f32; 3],
}

/// The size of one camera view in the mosaic (front over down, 1:2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MosaicConfig {
    /// Side of one square view, px; the mosaic is `view_size` × `2·view_size`.
    pub view_size: usize,
    /// How the mosaic fills the square vision input: `"pad"` (llama.cpp's grey
    /// bands; the default) or `"stretch"` (each column repeated, so every image
    /// token sees the mosaic). Written to mmproj.gguf as `aerodpo.image_fit`.
    #[serde(default, skip_serializing_if = "is_pad")]
    pub fit: ImageFit,
}

fn is_pad(f: &ImageFit) -> bool {
    *f == ImageFit::Pad
}

/// A whole model configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Model name written to `general.name`.
    pub name: String,
    /// Text decoder.
    pub text: TextConfig,
    /// Vision encoder and projector.
    pub vision: VisionConfig,
    /// Mosaic geometry.
    pub mosaic: MosaicConfig,
}

/// Why a configuration could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The TOML is malformed or has unknown/missing fields.
    #[error("config {path} is not a valid model config: {message}")]
    Parse {
        /// The file (or `<string>`).
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// The values are inconsistent.
    #[error("config {path}: {message}")]
    Invalid {
        /// The file (or `<string>`).
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

impl ModelConfig {
    /// Reads and validates a TOML config file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.into(), source })?;
        Self::from_toml_str(&text, path)
    }

    /// Parses and validates TOML text; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &Path) -> Result<Self, ConfigError> {
        let cfg: ModelConfig =
            toml::from_str(text).map_err(|e| ConfigError::Parse { path: origin.into(), message: e.to_string() })?;
        cfg.validate().map_err(|message| ConfigError::Invalid { path: origin.into(), message })?;
        Ok(cfg)
    }

    /// The config as TOML text (what is written beside checkpoints and GGUFs).
    pub fn to_toml_string(&self) -> String {
        toml::to_string(self).expect("a ModelConfig always serializes")
    }

    /// Checks the sizes against each other and against llama.cpp's constraints.
    pub fn validate(&self) -> Result<(), String> {
        let t = &self.text;
        let v = &self.vision;
        let pos = |name: &str, x: usize| if x == 0 { Err(format!("{name} must be > 0")) } else { Ok(()) };
        for (n, x) in [
            ("text.hidden_size", t.hidden_size),
            ("text.num_layers", t.num_layers),
            ("text.num_heads", t.num_heads),
            ("text.num_kv_heads", t.num_kv_heads),
            ("text.head_dim", t.head_dim),
            ("text.intermediate_size", t.intermediate_size),
            ("text.context_length", t.context_length),
            ("vision.image_size", v.image_size),
            ("vision.patch_size", v.patch_size),
            ("vision.hidden_size", v.hidden_size),
            ("vision.num_layers", v.num_layers),
            ("vision.num_heads", v.num_heads),
            ("vision.intermediate_size", v.intermediate_size),
            ("vision.projector_hidden", v.projector_hidden),
            ("mosaic.view_size", self.mosaic.view_size),
        ] {
            pos(n, x)?;
        }
        if !t.num_heads.is_multiple_of(t.num_kv_heads) {
            return Err(format!(
                "text.num_heads ({}) must be a multiple of text.num_kv_heads ({})",
                t.num_heads, t.num_kv_heads
            ));
        }
        if !t.head_dim.is_multiple_of(2) {
            return Err(format!("text.head_dim ({}) must be even for RoPE", t.head_dim));
        }
        if !v.image_size.is_multiple_of(v.patch_size) {
            return Err(format!(
                "vision.image_size ({}) must be a multiple of vision.patch_size ({})",
                v.image_size, v.patch_size
            ));
        }
        if !v.hidden_size.is_multiple_of(v.num_heads) {
            return Err(format!(
                "vision.hidden_size ({}) must be a multiple of vision.num_heads ({})",
                v.hidden_size, v.num_heads
            ));
        }
        if v.intermediate_size == v.hidden_size {
            return Err(
                "vision.intermediate_size must differ from vision.hidden_size (llama.cpp would swap ffn up/down)"
                    .into(),
            );
        }
        if 2 * self.mosaic.view_size != v.image_size {
            return Err(format!(
                "the mosaic ({}×{}) must be exactly as tall as vision.image_size ({}): it is then padded \
                 (or, with mosaic.fit = \"stretch\", its columns repeated) to the square without resampling",
                self.mosaic.view_size,
                2 * self.mosaic.view_size,
                v.image_size
            ));
        }
        if !(t.rms_norm_eps > 0.0 && v.layer_norm_eps > 0.0 && t.rope_theta > 0.0) {
            return Err("eps values and rope_theta must be positive".into());
        }
        if v.image_std.iter().any(|s| s.is_nan() || *s <= 0.0) {
            return Err("vision.image_std must be positive".into());
        }
        if self.name.is_empty() || self.name.contains('\n') {
            return Err("name must be a non-empty single line".into());
        }
        if self.image_tokens() + 64 > t.context_length {
            return Err(format!(
                "text.context_length ({}) is too small for {} image tokens",
                t.context_length,
                self.image_tokens()
            ));
        }
        Ok(())
    }

    /// Patches per image side.
    pub fn grid(&self) -> usize {
        self.vision.image_size / self.vision.patch_size
    }

    /// Image embeddings one mosaic turns into.
    pub fn image_tokens(&self) -> usize {
        self.grid() * self.grid()
    }

    /// Mosaic width, px (one view).
    pub fn mosaic_width(&self) -> usize {
        self.mosaic.view_size
    }

    /// Mosaic height, px (two views stacked).
    pub fn mosaic_height(&self) -> usize {
        2 * self.mosaic.view_size
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn repo_config(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("configs").join(name)
    }

    #[test]
    fn shipped_configs_are_valid() {
        for name in ["tiny.toml", "fixture.toml"] {
            let cfg = ModelConfig::from_file(&repo_config(name)).unwrap();
            let back = ModelConfig::from_toml_str(&cfg.to_toml_string(), Path::new("<roundtrip>")).unwrap();
            assert_eq!(cfg, back);
        }
    }

    #[test]
    fn the_image_fit_is_read_and_a_padded_config_is_written_as_before() {
        let text = std::fs::read_to_string(repo_config("small.toml")).unwrap();
        let padded = ModelConfig::from_toml_str(&text, Path::new("small.toml")).unwrap();
        assert_eq!(padded.mosaic.fit, ImageFit::Pad);
        assert!(!padded.to_toml_string().contains("fit"), "a padded config gains no key");
        let st = ModelConfig::from_file(&repo_config("small-st.toml")).unwrap();
        assert_eq!(st.mosaic.fit, ImageFit::Stretch);
        assert_eq!((st.vision.clone(), st.text.clone()), (padded.vision.clone(), padded.text.clone()));
        let back = ModelConfig::from_toml_str(&st.to_toml_string(), Path::new("<roundtrip>")).unwrap();
        assert_eq!(back, st);
        let bad = text.replace("view_size = 96", "view_size = 96\nfit = \"crop\"");
        let e = ModelConfig::from_toml_str(&bad, Path::new("z.toml")).unwrap_err().to_string();
        assert!(e.contains("z.toml") && e.contains("crop"), "{e}");
    }

    #[test]
    fn bad_configs_name_the_problem() {
        let text = std::fs::read_to_string(repo_config("fixture.toml")).unwrap();
        let bad = text.replace("view_size = 96", "view_size = 80");
        let e = ModelConfig::from_toml_str(&bad, Path::new("x.toml")).unwrap_err().to_string();
        assert!(e.contains("x.toml") && e.contains("image_size"), "{e}");
        let e = ModelConfig::from_toml_str("name = 3", Path::new("y.toml")).unwrap_err().to_string();
        assert!(e.contains("y.toml"), "{e}");
        let e = ModelConfig::from_file(Path::new("/nonexistent/c.toml")).unwrap_err().to_string();
        assert!(e.contains("/nonexistent/c.toml"), "{e}");
    }
}
