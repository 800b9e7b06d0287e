//! The Parquet layout of a shard (the Hugging Face `datasets` image convention), written
//! atomically and read back with every column checked.

use super::error::{io, DataError};
use super::sample::{hint_index, Sample, SceneCells, SCENE_MIN_DEPTH_M};
use aerodpo_core::{Decision, DirectionHint};
use arrow_array::{
    Array, ArrayRef, BinaryArray, BooleanArray, Float32Array, ListArray, RecordBatch, StringArray, StructArray,
    UInt32Array, UInt8Array,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// File name of shard `k`.
pub fn shard_name(k: u32) -> String {
    format!("demos-{k:05}.parquet")
}

/// The manifest written beside the shards once every shard exists.
pub const MANIFEST_FILE: &str = "manifest.json";

/// The Arrow schema of a shard.
pub fn schema() -> Schema {
    let image =
        Fields::from(vec![Field::new("bytes", DataType::Binary, true), Field::new("path", DataType::Utf8, true)]);
    Schema::new(vec![
        Field::new("image", DataType::Struct(image), false),
        Field::new("prompt", DataType::Utf8, false),
        Field::new("hint", DataType::UInt8, false),
        Field::new("description", DataType::Utf8, false),
        Field::new("action", DataType::Utf8, false),
        Field::new("split", DataType::Utf8, false),
        Field::new("route", DataType::UInt32, false),
        Field::new("step", DataType::UInt32, false),
        Field::new("perturbed", DataType::Boolean, false),
        Field::new("target_forward_m", DataType::Float32, true),
        Field::new("target_right_m", DataType::Float32, true),
        Field::new("target_down_m", DataType::Float32, true),
        Field::new("scene_inv_depth", scene_list(), true),
        Field::new("scene_target", scene_list(), true),
    ])
}

fn scene_list() -> DataType {
    DataType::List(Arc::new(Field::new("item", DataType::Float32, false)))
}

fn scene_column(samples: &[Sample], f: impl Fn(&SceneCells) -> &[f32]) -> ListArray {
    let rows = samples.iter().map(|s| s.scene.as_ref().map(|c| f(c).iter().map(|&v| Some(v)).collect::<Vec<_>>()));
    let a = ListArray::from_iter_primitive::<arrow_array::types::Float32Type, _, _>(rows);
    // `from_iter_primitive` makes nullable items; the schema's items are not.
    let (_, offsets, values, nulls) = a.into_parts();
    ListArray::new(Arc::new(Field::new("item", DataType::Float32, false)), offsets, values, nulls)
}

/// Writes samples as one Parquet shard, atomically.
pub fn write_shard(path: &Path, samples: &[Sample]) -> Result<(), DataError> {
    let schema = Arc::new(schema());
    let DataType::Struct(image_fields) = schema.field(0).data_type().clone() else {
        return Err(DataError::Options("image column is not a struct".into()));
    };
    let bytes = BinaryArray::from_iter_values(samples.iter().map(|s| s.png.as_slice()));
    let paths = StringArray::from(vec![None::<&str>; samples.len()]);
    let image = StructArray::new(image_fields, vec![Arc::new(bytes) as ArrayRef, Arc::new(paths) as ArrayRef], None);
    let cols: Vec<ArrayRef> = vec![
        Arc::new(image),
        Arc::new(StringArray::from_iter_values(samples.iter().map(|s| s.prompt()))),
        Arc::new(UInt8Array::from_iter_values(samples.iter().map(|s| hint_index(s.hint)))),
        Arc::new(StringArray::from_iter_values(samples.iter().map(|s| s.description.as_str()))),
        Arc::new(StringArray::from_iter_values(samples.iter().map(|s| s.action.as_str()))),
        Arc::new(StringArray::from_iter_values(samples.iter().map(|s| s.split.as_str()))),
        Arc::new(UInt32Array::from_iter_values(samples.iter().map(|s| s.route))),
        Arc::new(UInt32Array::from_iter_values(samples.iter().map(|s| s.step))),
        Arc::new(BooleanArray::from(samples.iter().map(|s| s.perturbed).collect::<Vec<_>>())),
        Arc::new(Float32Array::from(samples.iter().map(|s| s.target_frd_m.map(|t| t[0])).collect::<Vec<_>>())),
        Arc::new(Float32Array::from(samples.iter().map(|s| s.target_frd_m.map(|t| t[1])).collect::<Vec<_>>())),
        Arc::new(Float32Array::from(samples.iter().map(|s| s.target_frd_m.map(|t| t[2])).collect::<Vec<_>>())),
        Arc::new(scene_column(samples, |c| &c.inv_depth)),
        Arc::new(scene_column(samples, |c| &c.target)),
    ];
    let batch = RecordBatch::try_new(schema.clone(), cols).map_err(|e| io(path, e))?;
    let mut buf = Vec::new();
    {
        let mut w = ArrowWriter::try_new(&mut buf, schema, None).map_err(|e| io(path, e))?;
        w.write(&batch).map_err(|e| io(path, e))?;
        w.close().map_err(|e| io(path, e))?;
    }
    crate::fsutil::write_atomic(path, &buf).map_err(|e| io(path, e))
}

fn column<'a, T: 'static>(b: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a T, DataError> {
    b.column_by_name(name).and_then(|c| c.as_any().downcast_ref::<T>()).ok_or_else(|| DataError::Corrupt {
        path: path.to_path_buf(),
        message: format!("column {name:?} is missing or has the wrong type"),
    })
}

/// Reads one shard, checking every value (action texts parse, hints in range, PNG present).
pub fn read_shard(path: &Path) -> Result<Vec<Sample>, DataError> {
    let corrupt = |m: String| DataError::Corrupt { path: path.to_path_buf(), message: m };
    let f = std::fs::File::open(path).map_err(|e| io(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(f)
        .map_err(|e| corrupt(e.to_string()))?
        .build()
        .map_err(|e| corrupt(e.to_string()))?;
    let mut out = Vec::new();
    for b in reader {
        let b = b.map_err(|e| corrupt(e.to_string()))?;
        let image: &StructArray = column(&b, "image", path)?;
        let bytes = image
            .column_by_name("bytes")
            .and_then(|c| c.as_any().downcast_ref::<BinaryArray>())
            .ok_or_else(|| corrupt("image.bytes is missing or not binary".into()))?;
        let hint: &UInt8Array = column(&b, "hint", path)?;
        let desc: &StringArray = column(&b, "description", path)?;
        let action: &StringArray = column(&b, "action", path)?;
        let split: &StringArray = column(&b, "split", path)?;
        let route: &UInt32Array = column(&b, "route", path)?;
        let step: &UInt32Array = column(&b, "step", path)?;
        let pert: &BooleanArray = column(&b, "perturbed", path)?;
        // Optional (absent in older shards); when present, all three or none.
        let tgt: Vec<Option<&Float32Array>> = ["target_forward_m", "target_right_m", "target_down_m"]
            .iter()
            .map(|n| b.column_by_name(n).map(|_| column::<Float32Array>(&b, n, path)).transpose())
            .collect::<Result<_, _>>()?;
        if tgt.iter().any(Option::is_some) && tgt.iter().any(Option::is_none) {
            return Err(corrupt("only some of the target_*_m columns are present".into()));
        }
        let scene: Vec<Option<&ListArray>> = ["scene_inv_depth", "scene_target"]
            .iter()
            .map(|n| b.column_by_name(n).map(|_| column::<ListArray>(&b, n, path)).transpose())
            .collect::<Result<_, _>>()?;
        if scene[0].is_some() != scene[1].is_some() {
            return Err(corrupt("only one of the scene_* columns is present".into()));
        }
        for i in 0..b.num_rows() {
            if bytes.is_null(i) {
                return Err(corrupt(format!("row {i} has no image bytes")));
            }
            let h = *DirectionHint::ALL
                .get(hint.value(i) as usize)
                .ok_or_else(|| corrupt(format!("row {i}: hint {} out of range", hint.value(i))))?;
            let a = action.value(i);
            a.parse::<Decision>().map_err(|e| corrupt(format!("row {i}: action {a:?}: {e}")))?;
            out.push(Sample {
                png: bytes.value(i).to_vec(),
                hint: h,
                description: desc.value(i).to_string(),
                action: a.to_string(),
                split: split.value(i).to_string(),
                route: route.value(i),
                step: step.value(i),
                perturbed: pert.value(i),
                target_frd_m: target_of(&tgt, i).map_err(|m| corrupt(format!("row {i}: {m}")))?,
                scene: scene_of(&scene, i).map_err(|m| corrupt(format!("row {i}: {m}")))?,
            });
        }
    }
    Ok(out)
}

fn target_of(cols: &[Option<&Float32Array>], i: usize) -> Result<Option<[f32; 3]>, String> {
    let mut v = [0f32; 3];
    let mut nulls = 0;
    for (k, c) in cols.iter().enumerate() {
        match c {
            None => return Ok(None),
            Some(a) if a.is_null(i) => nulls += 1,
            Some(a) => v[k] = a.value(i),
        }
    }
    match nulls {
        0 if v.iter().all(|x| x.is_finite()) => Ok(Some(v)),
        0 => Err(format!("target offset {v:?} is not finite")),
        3 => Ok(None),
        _ => Err("target offset is partly null".into()),
    }
}

fn scene_of(cols: &[Option<&ListArray>], i: usize) -> Result<Option<SceneCells>, String> {
    let (Some(d), Some(t)) = (cols[0], cols[1]) else { return Ok(None) };
    match (d.is_null(i), t.is_null(i)) {
        (true, true) => return Ok(None),
        (false, false) => {}
        _ => return Err("scene cells are partly null".into()),
    }
    let values = |a: &ListArray, name: &str| -> Result<Vec<f32>, String> {
        let v = a.value(i);
        let v = v.as_any().downcast_ref::<Float32Array>().ok_or(format!("{name} items are not f32"))?;
        if v.null_count() > 0 {
            return Err(format!("{name} has null items"));
        }
        Ok(v.values().to_vec())
    };
    let (inv_depth, target) = (values(d, "scene_inv_depth")?, values(t, "scene_target")?);
    if inv_depth.len() != target.len() || inv_depth.is_empty() {
        return Err(format!("scene cells: {} depth and {} target values", inv_depth.len(), target.len()));
    }
    let bad = |v: &[f32], hi: f32| v.iter().any(|x| !(0.0..=hi).contains(x));
    if bad(&inv_depth, 1.0 / SCENE_MIN_DEPTH_M) || bad(&target, 1.0) {
        return Err("scene cell values out of range".into());
    }
    Ok(Some(SceneCells { inv_depth, target }))
}

/// The shard files of a directory, sorted by name.
pub fn shard_files(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    let rd = std::fs::read_dir(dir).map_err(|e| io(dir, e))?;
    let mut v: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name().and_then(|n| n.to_str()).is_some_and(|n| n.starts_with("demos-") && n.ends_with(".parquet"))
        })
        .collect();
    v.sort();
    Ok(v)
}

/// Reads every shard of `dir` (in name order). Errors on none or on any corrupt shard.
pub fn read_dir(dir: &Path) -> Result<Vec<Sample>, DataError> {
    let files = shard_files(dir)?;
    let mut all = Vec::new();
    for f in &files {
        all.extend(read_shard(f)?);
    }
    if all.is_empty() {
        return Err(DataError::Empty(dir.to_path_buf()));
    }
    Ok(all)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demos::sample::png_of;

    fn sample(i: u32, target: Option<[f32; 3]>) -> Sample {
        Sample {
            png: png_of(&[i as u8; 2 * 4 * 3], 2, 4).unwrap(),
            hint: DirectionHint::ALL[i as usize % 8],
            description: format!("object {i}"),
            action: "12 49 60".into(),
            split: "train".into(),
            route: i,
            step: i + 1,
            perturbed: i.is_multiple_of(2),
            target_frd_m: target,
            scene: None,
        }
    }

    #[test]
    fn target_offsets_round_trip_and_older_shards_read_without_them() {
        let t = tempfile::tempdir().unwrap();
        let p = t.path().join(shard_name(0));
        let v = vec![sample(0, Some([1.5, -2.0, 7.25])), sample(1, None)];
        write_shard(&p, &v).unwrap();
        assert_eq!(read_shard(&p).unwrap(), v);
        // A shard from before the offset columns: the same samples, no offsets.
        let full = read_parquet_batch(&p);
        let old_schema = Arc::new(Schema::new(schema().fields()[..9].to_vec()));
        let old = RecordBatch::try_new(old_schema, full.columns()[..9].to_vec()).unwrap();
        write_batch(&p, &old);
        let back = read_shard(&p).unwrap();
        assert!(back.iter().all(|s| s.target_frd_m.is_none()));
        assert_eq!(back[0].action, v[0].action);
        // Only some of the offset columns: a clear error naming the shard.
        let some = Arc::new(Schema::new(schema().fields()[..10].to_vec()));
        write_batch(&p, &RecordBatch::try_new(some, full.columns()[..10].to_vec()).unwrap());
        let e = read_shard(&p).unwrap_err();
        assert!(e.to_string().contains("target_") && e.to_string().contains("demos-00000"), "{e}");
    }

    fn read_parquet_batch(p: &Path) -> RecordBatch {
        let f = std::fs::File::open(p).unwrap();
        ParquetRecordBatchReaderBuilder::try_new(f).unwrap().build().unwrap().next().unwrap().unwrap()
    }

    fn write_batch(p: &Path, b: &RecordBatch) {
        let mut buf = Vec::new();
        let mut w = ArrowWriter::try_new(&mut buf, b.schema(), None).unwrap();
        w.write(b).unwrap();
        w.close().unwrap();
        std::fs::write(p, buf).unwrap();
    }
}
