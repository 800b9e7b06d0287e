//! Whole-layer training ops, each one node of candle's graph with a hand-written
//! backward over contiguous buffers.
//!
//! Why: candle's backward accumulates every gradient of every node as
//! `zeros_like` + `add` (two allocations and two passes over the data), so a
//! layer written as a chain of small ops (reshape, transpose, contiguous copy,
//! broadcast, mask add, scale, …) pays for each link. These ops replace the
//! chains of a dense layer, a norm with its weights, RoPE, SwiGLU and
//! attention by one node each and call the GEMM directly with strides, so no
//! layout copy is ever made. Values and gradients equal the plain compositions
//! in [`super::ops`] (`tests.rs`).
//!
//! The pieces: [`kernel`] (the strided GEMM, buffer access and the vectorisable
//! elementwise maths every op uses), then one file per op: [`dense`], [`norm`],
//! [`rope`], [`swiglu`], [`attention`].

pub mod attention;
pub mod dense;
pub mod kernel;
pub mod norm;
pub mod rope;
pub mod swiglu;
#[cfg(test)]
mod tests;

pub use attention::attention;
pub use dense::dense;
pub use kernel::{exp, sigmoid, tanh};
pub use norm::{layer_norm, rms_norm};
pub use rope::rope;
pub use swiglu::swiglu;
