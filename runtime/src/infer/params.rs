//! The numerics settings of a [`Session`](super::Session): flash attention and
//! the KV cache's element types (llama.cpp's `--flash-attn`, `--cache-type-k/-v`).

use serde::{Deserialize, Serialize};

/// Flash attention in the decoder (llama.cpp's `--flash-attn`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum FlashAttention {
    /// llama.cpp decides per backend (on where the backend has the kernel).
    #[default]
    Auto,
    /// Always (fails at load where the backend has no kernel).
    On,
    /// Never (a quantized V cache then cannot be used).
    Off,
}

impl FlashAttention {
    /// llama.cpp's flash-attention type (−1 auto, 0 off, 1 on).
    pub fn llama(self) -> i32 {
        match self {
            FlashAttention::Auto => -1,
            FlashAttention::Off => 0,
            FlashAttention::On => 1,
        }
    }
}

/// Element type of the decoder's KV cache (llama.cpp's `--cache-type-k/-v`).
/// Quantized caches shrink the cache (the deployment's 2B decoder: ~2× for
/// `q8_0`); the tiny model's cache is small either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum CacheType {
    /// 32-bit float.
    F32,
    /// 16-bit float (llama.cpp's default).
    #[default]
    F16,
    /// bfloat16.
    Bf16,
    /// 8-bit blocks.
    #[value(name = "q8_0")]
    Q8_0,
    /// 5-bit blocks with offset.
    #[value(name = "q5_1")]
    Q5_1,
    /// 5-bit blocks.
    #[value(name = "q5_0")]
    Q5_0,
    /// 4-bit blocks with offset.
    #[value(name = "q4_1")]
    Q4_1,
    /// 4-bit blocks.
    #[value(name = "q4_0")]
    Q4_0,
    /// 4-bit non-linear blocks.
    #[value(name = "iq4_nl")]
    Iq4Nl,
}

impl CacheType {
    /// Whether the type is a block-quantized one (a V cache of such a type needs flash attention).
    pub fn is_quantized(self) -> bool {
        !matches!(self, CacheType::F32 | CacheType::F16 | CacheType::Bf16)
    }

    /// The name llama.cpp's tools use (`q8_0`, …).
    pub fn name(self) -> &'static str {
        match self {
            CacheType::F32 => "f32",
            CacheType::F16 => "f16",
            CacheType::Bf16 => "bf16",
            CacheType::Q8_0 => "q8_0",
            CacheType::Q5_1 => "q5_1",
            CacheType::Q5_0 => "q5_0",
            CacheType::Q4_1 => "q4_1",
            CacheType::Q4_0 => "q4_0",
            CacheType::Iq4Nl => "iq4_nl",
        }
    }

    /// The ggml element type.
    pub(crate) fn ggml(self) -> super::ffi::GgmlType {
        use llama_cpp_sys_2 as sys;
        match self {
            CacheType::F32 => sys::GGML_TYPE_F32,
            CacheType::F16 => sys::GGML_TYPE_F16,
            CacheType::Bf16 => sys::GGML_TYPE_BF16,
            CacheType::Q8_0 => sys::GGML_TYPE_Q8_0,
            CacheType::Q5_1 => sys::GGML_TYPE_Q5_1,
            CacheType::Q5_0 => sys::GGML_TYPE_Q5_0,
            CacheType::Q4_1 => sys::GGML_TYPE_Q4_1,
            CacheType::Q4_0 => sys::GGML_TYPE_Q4_0,
            CacheType::Iq4Nl => sys::GGML_TYPE_IQ4_NL,
        }
    }
}
