//! A small, read-only GGUF header reader.
//!
//! llama.cpp answers a bad file with a null pointer and a log line; reading the
//! header here first lets the runtime say *which* file is wrong and *how*
//! (truncated, wrong kind, adapter for another base, projector for another text
//! model) before llama.cpp sees it. Only the header is read: metadata values and
//! tensor descriptors, never tensor data.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, Read};
use std::path::{Path, PathBuf};

/// The GGUF magic, `GGUF` in little-endian byte order.
const MAGIC: [u8; 4] = *b"GGUF";
/// Limits that keep a hostile header from asking for absurd allocations.
const MAX_STRING: u64 = 1 << 26;
const MAX_ITEMS: u64 = 1 << 24;
const MAX_DIMS: u32 = 8;

/// One metadata value (arrays of strings and numbers are kept; nested arrays are summarised by length).
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// Any unsigned integer type.
    U64(u64),
    /// Any signed integer type.
    I64(i64),
    /// f32 or f64.
    F64(f64),
    /// A boolean.
    Bool(bool),
    /// A UTF-8 string (lossy).
    Str(String),
    /// An array; string and number elements are kept, others counted.
    Array(Vec<Value>),
}

impl Value {
    /// The value as an unsigned integer, when it is a non-negative integer.
    pub fn as_u64(&self) -> Option<u64> {
        match *self {
            Value::U64(v) => Some(v),
            Value::I64(v) if v >= 0 => Some(v as u64),
            _ => None,
        }
    }
    /// The value as a float, when it is numeric.
    pub fn as_f64(&self) -> Option<f64> {
        match *self {
            Value::U64(v) => Some(v as f64),
            Value::I64(v) => Some(v as f64),
            Value::F64(v) => Some(v),
            _ => None,
        }
    }
    /// The value as a string.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
}

/// One tensor descriptor.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorInfo {
    /// Tensor name, e.g. `blk.0.attn_q.weight`.
    pub name: String,
    /// Dimensions in ggml order (`ne[0]` is the row length).
    pub dims: Vec<u64>,
    /// ggml type id.
    pub ggml_type: u32,
    /// Offset of the data from the start of the data section.
    pub offset: u64,
}

/// The header of one GGUF file.
#[derive(Debug, Clone)]
pub struct GgufHeader {
    /// The file read.
    pub path: PathBuf,
    /// Format version (2 or 3).
    pub version: u32,
    /// Metadata by key.
    pub metadata: BTreeMap<String, Value>,
    /// Tensor descriptors in file order.
    pub tensors: Vec<TensorInfo>,
    /// File length, bytes.
    pub file_len: u64,
    /// Bytes the header says the file needs (data section end of the last tensor).
    pub needed_len: u64,
    /// Byte offset where the metadata section ends (tensor descriptors follow).
    pub kv_end: u64,
    /// Byte offset of the data section.
    pub data_start: u64,
    /// Data alignment.
    pub alignment: u64,
}

/// Why a GGUF header could not be read.
#[derive(Debug, thiserror::Error)]
pub enum GgufError {
    /// The file could not be opened or read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file does not start with `GGUF`.
    #[error("{path} is not a GGUF file (it starts with {magic:02x?}, not \"GGUF\")")]
    NotGguf {
        /// The file.
        path: PathBuf,
        /// The first bytes found.
        magic: [u8; 4],
    },
    /// A GGUF version this reader does not know.
    #[error("{path} is GGUF version {version}; versions 2 and 3 are supported")]
    Version {
        /// The file.
        path: PathBuf,
        /// The version found.
        version: u32,
    },
    /// The header ends early or claims more data than the file holds.
    #[error("{path} is truncated: {what}")]
    Truncated {
        /// The file.
        path: PathBuf,
        /// What was missing.
        what: String,
    },
    /// A header field is out of any sane range.
    #[error("{path} has a malformed header: {what}")]
    Malformed {
        /// The file.
        path: PathBuf,
        /// What was wrong.
        what: String,
    },
}

struct Rd<R: Read> {
    r: R,
    path: PathBuf,
    pos: u64,
}

impl<R: Read> Rd<R> {
    fn bytes<const N: usize>(&mut self, what: &str) -> Result<[u8; N], GgufError> {
        let mut b = [0u8; N];
        self.r.read_exact(&mut b).map_err(|e| self.eof(e, what))?;
        self.pos += N as u64;
        Ok(b)
    }
    fn eof(&self, e: std::io::Error, what: &str) -> GgufError {
        if e.kind() == std::io::ErrorKind::UnexpectedEof {
            GgufError::Truncated { path: self.path.clone(), what: format!("the header ends inside {what}") }
        } else {
            GgufError::Io { path: self.path.clone(), source: e }
        }
    }
    fn u32(&mut self, what: &str) -> Result<u32, GgufError> {
        Ok(u32::from_le_bytes(self.bytes(what)?))
    }
    fn u64(&mut self, what: &str) -> Result<u64, GgufError> {
        Ok(u64::from_le_bytes(self.bytes(what)?))
    }
    fn malformed(&self, what: String) -> GgufError {
        GgufError::Malformed { path: self.path.clone(), what }
    }
    fn string(&mut self, what: &str) -> Result<String, GgufError> {
        let n = self.u64(what)?;
        if n > MAX_STRING {
            return Err(self.malformed(format!("{what} claims a {n}-byte string")));
        }
        let mut v = vec![0u8; n as usize];
        self.r.read_exact(&mut v).map_err(|e| self.eof(e, what))?;
        self.pos += n;
        Ok(String::from_utf8_lossy(&v).into_owned())
    }
    fn value(&mut self, ty: u32, key: &str, depth: u32) -> Result<Value, GgufError> {
        Ok(match ty {
            0 => Value::U64(u8::from_le_bytes(self.bytes(key)?) as u64),
            1 => Value::I64(i8::from_le_bytes(self.bytes(key)?) as i64),
            2 => Value::U64(u16::from_le_bytes(self.bytes(key)?) as u64),
            3 => Value::I64(i16::from_le_bytes(self.bytes(key)?) as i64),
            4 => Value::U64(self.u32(key)? as u64),
            5 => Value::I64(i32::from_le_bytes(self.bytes(key)?) as i64),
            6 => Value::F64(f32::from_le_bytes(self.bytes(key)?) as f64),
            7 => Value::Bool(self.bytes::<1>(key)?[0] != 0),
            8 => Value::Str(self.string(key)?),
            9 => {
                if depth > 2 {
                    return Err(self.malformed(format!("metadata {key:?} nests arrays too deeply")));
                }
                let ety = self.u32(key)?;
                let n = self.u64(key)?;
                if n > MAX_ITEMS {
                    return Err(self.malformed(format!("metadata {key:?} claims {n} array items")));
                }
                let mut v = Vec::with_capacity(n.min(4096) as usize);
                for _ in 0..n {
                    v.push(self.value(ety, key, depth + 1)?);
                }
                Value::Array(v)
            }
            10 => Value::U64(self.u64(key)?),
            11 => Value::I64(i64::from_le_bytes(self.bytes(key)?)),
            12 => Value::F64(f64::from_le_bytes(self.bytes(key)?)),
            t => return Err(self.malformed(format!("metadata {key:?} has unknown value type {t}"))),
        })
    }
}

/// Bytes per block and elements per block of the ggml types a GGUF may hold.
pub fn type_block(t: u32) -> Option<(u64, u64)> {
    Some(match t {
        0 => (4, 1),      // F32
        1 => (2, 1),      // F16
        2 => (18, 32),    // Q4_0
        3 => (20, 32),    // Q4_1
        6 => (22, 32),    // Q5_0
        7 => (24, 32),    // Q5_1
        8 => (34, 32),    // Q8_0
        9 => (36, 32),    // Q8_1
        10 => (84, 256),  // Q2_K
        11 => (110, 256), // Q3_K
        12 => (144, 256), // Q4_K
        13 => (176, 256), // Q5_K
        14 => (210, 256), // Q6_K
        15 => (292, 256), // Q8_K
        24 => (1, 1),     // I8
        25 => (2, 1),     // I16
        26 => (4, 1),     // I32
        27 => (8, 1),     // I64
        28 => (8, 1),     // F64
        30 => (2, 1),     // BF16
        _ => return None,
    })
}

impl GgufHeader {
    /// Reads the header of `path` and checks that the file is long enough for every tensor.
    pub fn read(path: &Path) -> Result<Self, GgufError> {
        let io = |e| GgufError::Io { path: path.to_path_buf(), source: e };
        let f = File::open(path).map_err(io)?;
        let file_len = f.metadata().map_err(io)?.len();
        Self::from_reader(BufReader::new(f), file_len, path)
    }

    /// The same checks on a file's bytes held in memory (`path` names them in errors).
    pub fn parse(bytes: &[u8], path: &Path) -> Result<Self, GgufError> {
        Self::from_reader(bytes, bytes.len() as u64, path)
    }

    fn from_reader<R: Read>(r: R, file_len: u64, path: &Path) -> Result<Self, GgufError> {
        let mut rd = Rd { r, path: path.to_path_buf(), pos: 0 };
        let magic: [u8; 4] = match rd.bytes("the magic") {
            Ok(m) => m,
            Err(GgufError::Truncated { .. }) => {
                return Err(GgufError::Truncated { path: path.to_path_buf(), what: format!("only {file_len} bytes") })
            }
            Err(e) => return Err(e),
        };
        if magic != MAGIC {
            return Err(GgufError::NotGguf { path: path.to_path_buf(), magic });
        }
        let version = rd.u32("the version")?;
        if !(2..=3).contains(&version) {
            return Err(GgufError::Version { path: path.to_path_buf(), version });
        }
        let n_tensors = rd.u64("the tensor count")?;
        let n_kv = rd.u64("the metadata count")?;
        if n_tensors > MAX_ITEMS || n_kv > MAX_ITEMS {
            return Err(rd.malformed(format!("{n_tensors} tensors / {n_kv} metadata entries")));
        }
        let mut metadata = BTreeMap::new();
        for _ in 0..n_kv {
            let key = rd.string("a metadata key")?;
            let ty = rd.u32(&key)?;
            let v = rd.value(ty, &key, 0)?;
            metadata.insert(key, v);
        }
        let kv_end = rd.pos;
        let mut tensors = Vec::with_capacity(n_tensors.min(1 << 16) as usize);
        for _ in 0..n_tensors {
            let name = rd.string("a tensor name")?;
            let nd = rd.u32(&name)?;
            if nd == 0 || nd > MAX_DIMS {
                return Err(rd.malformed(format!("tensor {name:?} has {nd} dimensions")));
            }
            let mut dims = Vec::with_capacity(nd as usize);
            for _ in 0..nd {
                dims.push(rd.u64(&name)?);
            }
            let ggml_type = rd.u32(&name)?;
            let offset = rd.u64(&name)?;
            tensors.push(TensorInfo { name, dims, ggml_type, offset });
        }
        let align = metadata.get("general.alignment").and_then(Value::as_u64).unwrap_or(32).max(1);
        let data_start = rd.pos.div_ceil(align) * align;
        let mut needed_len = data_start;
        for t in &tensors {
            let (bs, be) = type_block(t.ggml_type).ok_or_else(|| GgufError::Malformed {
                path: path.to_path_buf(),
                what: format!("tensor {:?} has unknown ggml type {}", t.name, t.ggml_type),
            })?;
            let elems = t.dims.iter().try_fold(1u64, |a, &d| a.checked_mul(d));
            let bytes = elems.map(|e| e.div_ceil(be) * bs);
            let end = bytes.and_then(|b| data_start.checked_add(t.offset)?.checked_add(b)).ok_or_else(|| {
                GgufError::Malformed { path: path.to_path_buf(), what: format!("tensor {:?} size overflows", t.name) }
            })?;
            needed_len = needed_len.max(end);
        }
        if needed_len > file_len {
            return Err(GgufError::Truncated {
                path: path.to_path_buf(),
                what: format!("its tensors need {needed_len} bytes but the file has {file_len}"),
            });
        }
        Ok(GgufHeader {
            path: path.to_path_buf(),
            version,
            metadata,
            tensors,
            file_len,
            needed_len,
            kv_end,
            data_start,
            alignment: align,
        })
    }

    /// A metadata value.
    pub fn get(&self, key: &str) -> Option<&Value> {
        self.metadata.get(key)
    }
    /// A string metadata value.
    pub fn get_str(&self, key: &str) -> Option<&str> {
        self.get(key).and_then(Value::as_str)
    }
    /// An integer metadata value.
    pub fn get_u64(&self, key: &str) -> Option<u64> {
        self.get(key).and_then(Value::as_u64)
    }
    /// `general.architecture`.
    pub fn architecture(&self) -> Option<&str> {
        self.get_str("general.architecture")
    }
    /// A tensor by name.
    pub fn tensor(&self, name: &str) -> Option<&TensorInfo> {
        self.tensors.iter().find(|t| t.name == name)
    }
}
