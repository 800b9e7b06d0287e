//! Shared helpers of the runtime's integration tests: the fixture's location and
//! a small GGUF writer used to derive *broken or mismatched* inputs (a LoRA
//! adapter for another base, a projector for another text width) from the
//! committed fixture.
#![allow(dead_code)]

use aerodpo_runtime::gguf::{type_block, GgufHeader, TensorInfo};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The committed random-init fixture.
pub fn fixture_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("fixtures").join("aerodpo-tiny-init")
}

/// Copies the fixture's model.gguf and mmproj.gguf into a fresh temp dir.
pub fn fixture_copy() -> tempfile::TempDir {
    let d = tempfile::tempdir().unwrap();
    for f in ["model.gguf", "mmproj.gguf"] {
        std::fs::copy(fixture_dir().join(f), d.path().join(f)).unwrap();
    }
    d
}

/// A metadata value to write.
pub enum Kv {
    /// GGUF string.
    Str(&'static str),
    /// GGUF f32.
    F32(f32),
}

/// One tensor to write (F32).
pub struct Tensor {
    pub name: String,
    pub dims: Vec<u64>,
    pub data: Vec<f32>,
}

fn put_str(out: &mut Vec<u8>, s: &str) {
    out.extend_from_slice(&(s.len() as u64).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

/// Writes a GGUF v3 file: `raw_kv` (already-encoded entries, `n_raw` of them)
/// followed by `kvs`, then F32 tensors.
pub fn write_gguf(path: &Path, n_raw: u64, raw_kv: &[u8], kvs: &[(&str, Kv)], tensors: &[Tensor]) {
    let align = 32u64;
    let mut out = Vec::new();
    out.extend_from_slice(b"GGUF");
    out.extend_from_slice(&3u32.to_le_bytes());
    out.extend_from_slice(&(tensors.len() as u64).to_le_bytes());
    out.extend_from_slice(&(n_raw + kvs.len() as u64).to_le_bytes());
    out.extend_from_slice(raw_kv);
    for (k, v) in kvs {
        put_str(&mut out, k);
        match v {
            Kv::Str(s) => {
                out.extend_from_slice(&8u32.to_le_bytes());
                put_str(&mut out, s);
            }
            Kv::F32(f) => {
                out.extend_from_slice(&6u32.to_le_bytes());
                out.extend_from_slice(&f.to_le_bytes());
            }
        }
    }
    let mut offset = 0u64;
    for t in tensors {
        assert_eq!(t.dims.iter().product::<u64>() as usize, t.data.len(), "{}", t.name);
        put_str(&mut out, &t.name);
        out.extend_from_slice(&(t.dims.len() as u32).to_le_bytes());
        for d in &t.dims {
            out.extend_from_slice(&d.to_le_bytes());
        }
        out.extend_from_slice(&0u32.to_le_bytes()); // F32
        out.extend_from_slice(&offset.to_le_bytes());
        offset += (t.data.len() as u64 * 4).div_ceil(align) * align;
    }
    while !(out.len() as u64).is_multiple_of(align) {
        out.push(0);
    }
    for t in tensors {
        let start = out.len();
        for v in &t.data {
            out.extend_from_slice(&v.to_le_bytes());
        }
        while !((out.len() - start) as u64).is_multiple_of(align) {
            out.push(0);
        }
    }
    let mut f = std::fs::File::create(path).unwrap();
    f.write_all(&out).unwrap();
}

/// Reads one F32 tensor of a GGUF file.
pub fn read_f32(h: &GgufHeader, t: &TensorInfo) -> Vec<f32> {
    assert_eq!(t.ggml_type, 0, "{} is not F32", t.name);
    let bytes = std::fs::read(&h.path).unwrap();
    let n: u64 = t.dims.iter().product();
    let (bs, _) = type_block(0).unwrap();
    let start = (h.data_start + t.offset) as usize;
    bytes[start..start + (n * bs) as usize]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// Rewrites `src` into `dst` keeping its metadata verbatim and passing each tensor through `edit`.
pub fn rewrite_gguf(src: &Path, dst: &Path, edit: impl FnMut(&TensorInfo, Vec<f32>) -> (Vec<u64>, Vec<f32>)) {
    rewrite_gguf_with(src, dst, &[], edit)
}

/// [`rewrite_gguf`], with `kvs` appended to the metadata.
pub fn rewrite_gguf_with(
    src: &Path,
    dst: &Path,
    kvs: &[(&str, Kv)],
    mut edit: impl FnMut(&TensorInfo, Vec<f32>) -> (Vec<u64>, Vec<f32>),
) {
    let h = GgufHeader::read(src).unwrap();
    let bytes = std::fs::read(src).unwrap();
    let raw = &bytes[24..h.kv_end as usize];
    let tensors: Vec<Tensor> = h
        .tensors
        .iter()
        .map(|t| {
            let (dims, data) = edit(t, read_f32(&h, t));
            Tensor { name: t.name.clone(), dims, data }
        })
        .collect();
    write_gguf(dst, h.metadata.len() as u64, raw, kvs, &tensors);
}

/// A LoRA adapter for `arch` adapting `targets` (name, n_in, n_out) with rank `r`;
/// `b` gives the lora_b values (0.0 = the usual zero init).
pub fn write_lora(path: &Path, arch: &'static str, targets: &[(String, u64, u64)], r: u64, b: impl Fn(usize) -> f32) {
    let mut tensors = Vec::new();
    for (name, n_in, n_out) in targets {
        tensors.push(Tensor {
            name: format!("{name}.lora_a"),
            dims: vec![*n_in, r],
            data: (0..(n_in * r) as usize).map(|i| ((i * 37 % 17) as f32 - 8.0) * 0.05).collect(),
        });
        tensors.push(Tensor {
            name: format!("{name}.lora_b"),
            dims: vec![r, *n_out],
            data: (0..(r * n_out) as usize).map(&b).collect(),
        });
    }
    write_gguf(
        path,
        0,
        &[],
        &[
            ("general.architecture", Kv::Str(arch)),
            ("general.type", Kv::Str("adapter")),
            ("adapter.type", Kv::Str("lora")),
            ("adapter.lora.alpha", Kv::F32(r as f32)),
        ],
        &tensors,
    );
}

/// The (name, n_in, n_out) of every 2-D weight of the fixture's blocks matching `suffix`.
pub fn block_weights(suffix: &str) -> Vec<(String, u64, u64)> {
    let h = GgufHeader::read(&fixture_dir().join("model.gguf")).unwrap();
    h.tensors
        .iter()
        .filter(|t| t.name.starts_with("blk.") && t.name.ends_with(suffix) && t.dims.len() == 2)
        .map(|t| (t.name.clone(), t.dims[0], t.dims[1]))
        .collect()
}
