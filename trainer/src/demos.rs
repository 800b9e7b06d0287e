//! Expert demonstrations: (mosaic, prompt, action text) samples recorded from the
//! privileged [`Expert`] flying the world's routes, written as Parquet shards in
//! the Hugging Face `datasets` image convention (column `image` is a struct
//! `{bytes: PNG, path: null}`).
//!
//! **Recovery states.** Behaviour cloning only ever sees the expert's own states,
//! so a learned policy that drifts off them has never seen how to come back. At
//! each expert step, with probability [`DemoOptions::perturb_prob`], the recorder
//! also snapshots the episode, displaces the vehicle by a seeded random offset and
//! yaw ([`Episode::perturb`]), renders that state and labels it with the action a
//! copy of the expert (which replans from anywhere) would take there, then
//! restores the snapshot and carries on with the expert's own action. The labelled
//! perturbed states are marked `perturbed = true`. This is expert relabelling of
//! off-distribution states (a single round of DAgger with a synthetic learner),
//! chosen because it needs no learned policy and costs one render + one plan.
//!
//! **Near-target states** ([`DemoOptions::near_target`]). A route has one stop
//! among ~60 moves, so the stop decision is nearly unsupervised. Per route the
//! recorder can also place the vehicle at seeded random poses around the target
//! (horizontal distance `0..near_target_max_m`, 3–12 m above it, any heading),
//! labelled ` LAND` within [`DemoOptions::land_radius_m`] (3-D) and with the
//! expert's move otherwise: thousands of stops with negatives just outside.
//!
//! **Start headings** ([`DemoOptions::start_headings`]). A route that starts
//! with the target behind looks, to a memoryless policy, like one that has just
//! passed over it: the hint turns to the rear in both, and the expert lands
//! after an overshoot. Per route the recorder can also turn the vehicle at its
//! start position to seeded random headings and label each with the expert's
//! move there (a turn towards the hint): moves, with every hint, in the states
//! where a policy that lands by the rear hint alone would stop at its first step.
//!
//! **Learner flights (DAgger)** ([`Flight::Learner`]). A learned policy flies the
//! route; every state it visits is recorded with the expert's label (same stop
//! rule). When the learner's action would end the episode by a collision, a stop
//! or leaving the map while the expert would do otherwise, that step is undone and
//! the expert's action is flown instead, so the flight goes on and covers the whole
//! route (learner states after its mistakes, not only up to the first one).
//!
//! **Resumable and deterministic.** Routes are cut into fixed shards of
//! [`DemoOptions::shard_routes`] routes; shard `k` holds routes
//! `start + k·R .. start + (k+1)·R` and is a pure function of the seed and those
//! routes (each route draws from its own ChaCha stream). A shard is written to a
//! temporary file and renamed, so after a kill every shard on disk is whole; a
//! rerun skips the shards already present (after checking they read back) and
//! writes the rest — nothing lost, nothing duplicated, and the bytes are the same
//! as an uninterrupted run.

use aerodpo_core::{Decision, DirectionHint, Ned, UserTurn};
use aerodpo_sim::pilot::EXPERT_LAND_RADIUS_M;
use aerodpo_sim::{Catalog, EndReason, Episode, Expert, Pilot, ReactiveExpert, Split, Status, LAND};
use arrow_array::{
    Array, ArrayRef, BinaryArray, BooleanArray, Float32Array, ListArray, RecordBatch, StringArray, StructArray,
    UInt32Array, UInt8Array,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// File name of shard `k`.
pub fn shard_name(k: u32) -> String {
    format!("demos-{k:05}.parquet")
}

/// The manifest written beside the shards once every shard exists.
pub const MANIFEST_FILE: &str = "manifest.json";

/// One recorded sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// The mosaic (front over down) as PNG bytes.
    pub png: Vec<u8>,
    /// Direction hint shown in the prompt.
    pub hint: DirectionHint,
    /// Object description shown in the prompt.
    pub description: String,
    /// The expert's action text (`FF DD YY` or `FF DD YY LAND`).
    pub action: String,
    /// Split of the route.
    pub split: String,
    /// Route index.
    pub route: u32,
    /// Step of the episode at which the state was recorded.
    pub step: u32,
    /// Whether the state is a perturbed (recovery) state.
    pub perturbed: bool,
    /// Where the target is seen from the vehicle, body frame: metres forward,
    /// right and down (privileged; for auxiliary training tasks). `None` in
    /// shards recorded before these columns existed.
    pub target_frd_m: Option<[f32; 3]>,
    /// What the mosaic shows, cell by cell (privileged; for auxiliary training
    /// tasks): recorded with [`DemoOptions::scene_cells`], `None` otherwise.
    pub scene: Option<SceneCells>,
}

/// Side of a [`SceneCells`] cell, px.
pub const SCENE_CELL_PX: u32 = 8;

/// Planar depth is clamped to at least this before it is inverted, m.
pub const SCENE_MIN_DEPTH_M: f32 = 0.5;

/// Privileged per-cell labels of a mosaic: the mosaic cut into
/// [`SCENE_CELL_PX`]-px square cells, row-major (`view / 8` wide, `2·view / 8`
/// tall, the front view's cells first). They say what a camera cannot: how far
/// each part of the image is and where the described object is.
#[derive(Debug, Clone, PartialEq)]
pub struct SceneCells {
    /// Mean inverse planar depth of the cell's pixels, 1/m (depth clamped to at
    /// least [`SCENE_MIN_DEPTH_M`]; sky counts as [`aerodpo_sim::FAR_M`]).
    pub inv_depth: Vec<f32>,
    /// Share of the cell's pixels that show the route's target, 0..1.
    pub target: Vec<f32>,
}

impl SceneCells {
    /// Pools per-pixel planar depth (m) and route-object labels (1: the target)
    /// of a `view × 2·view` mosaic into cells; `view` must be a multiple of
    /// [`SCENE_CELL_PX`].
    pub fn pool(view: u32, depth: &[f32], objects: &[u16]) -> Result<Self, String> {
        let (c, w, h) = (SCENE_CELL_PX as usize, view as usize, 2 * view as usize);
        if view == 0 || !view.is_multiple_of(SCENE_CELL_PX) {
            return Err(format!("scene cells need a view size that is a multiple of {SCENE_CELL_PX} px, got {view}"));
        }
        if depth.len() != w * h || objects.len() != w * h {
            return Err(format!("{} depth and {} label values for a {w} x {h} mosaic", depth.len(), objects.len()));
        }
        let (cw, ch) = (w / c, h / c);
        let mut inv_depth = vec![0f32; cw * ch];
        let mut target = vec![0f32; cw * ch];
        for y in 0..h {
            for x in 0..w {
                let k = (y / c) * cw + x / c;
                inv_depth[k] += 1.0 / depth[y * w + x].max(SCENE_MIN_DEPTH_M);
                target[k] += f32::from(u8::from(objects[y * w + x] == 1));
            }
        }
        let n = (c * c) as f32;
        inv_depth.iter_mut().chain(target.iter_mut()).for_each(|v| *v /= n);
        Ok(SceneCells { inv_depth, target })
    }

    /// Cells across and down for a `view`-px view size.
    pub fn grid(view: u32) -> (usize, usize) {
        ((view / SCENE_CELL_PX) as usize, (2 * view / SCENE_CELL_PX) as usize)
    }
}

impl Sample {
    /// The user-turn text of the prompt (without the chat template).
    pub fn prompt(&self) -> String {
        UserTurn::new(self.hint, &self.description).map(|t| t.text()).unwrap_or_default()
    }

    /// Whether the label is a landing (` LAND`).
    pub fn is_landing(&self) -> bool {
        self.action.ends_with(aerodpo_core::action::LAND_SUFFIX)
    }

    /// The recorded 3-D distance to the target, m (`None` for older shards).
    pub fn target_distance_m(&self) -> Option<f32> {
        self.target_frd_m.map(|[f, r, d]| (f * f + r * r + d * d).sqrt())
    }

    /// Decodes the mosaic to RGB8 `(rgb, width, height)`.
    pub fn decode_rgb(&self) -> Result<(Vec<u8>, usize, usize), DataError> {
        let img = image::load_from_memory_with_format(&self.png, image::ImageFormat::Png)
            .map_err(|e| DataError::Corrupt { path: PathBuf::new(), message: format!("image: {e}") })?
            .to_rgb8();
        let (w, h) = img.dimensions();
        Ok((img.into_raw(), w as usize, h as usize))
    }
}

/// Options of a recording.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct DemoOptions {
    /// Split the routes come from.
    pub split: Split,
    /// First route.
    pub start: u32,
    /// Number of routes.
    pub routes: u32,
    /// Routes per shard.
    pub shard_routes: u32,
    /// Side of one camera view, px (the mosaic is `view × 2·view`).
    pub view_size: u32,
    /// Probability of recording a perturbed recovery state at each step.
    pub perturb_prob: f32,
    /// Largest horizontal displacement of a perturbation, m.
    pub perturb_xy_m: f32,
    /// Largest vertical displacement, m.
    pub perturb_z_m: f32,
    /// Largest yaw perturbation, rad.
    pub perturb_yaw_rad: f32,
    /// Seed of the perturbations.
    pub seed: u64,
    /// Who flies each route (and whose states are recorded).
    #[serde(default)]
    pub flight: Flight,
    /// Identity of the learner for [`Flight::Learner`] (its directory and a digest
    /// of its files), so a directory is never resumed with another learner.
    #[serde(default)]
    pub learner: Option<String>,
    /// Near-target states recorded per route.
    #[serde(default)]
    pub near_target: u32,
    /// Largest horizontal distance of a near-target state from the target, m.
    #[serde(default = "default_near_target_max")]
    pub near_target_max_m: f32,
    /// Relabelled states (near-target, learner) this close to the target (3-D) are
    /// labelled ` LAND`, m. The expert's own flight keeps its own landing radius.
    #[serde(default = "default_land_radius")]
    pub land_radius_m: f32,
    /// Who labels the states (and flies [`Flight::Expert`]).
    #[serde(default)]
    pub teacher: Teacher,
    /// Extra states per route at the start position with seeded random headings,
    /// labelled by the teacher (see the module docs).
    #[serde(default)]
    pub start_headings: u32,
    /// The reactive teacher's own landing radius, m (3-D; see
    /// [`ReactiveExpert::with_land_radius`]).
    #[serde(default = "default_teacher_land_radius")]
    pub teacher_land_radius_m: f32,
    /// The reactive teacher's look-ahead, m (0: off; see [`ReactiveExpert::with_lookahead`]).
    #[serde(default)]
    pub lookahead_m: f32,
    /// Half-width of the reactive teacher's look-ahead corridor, m (0: the
    /// path's line alone; see [`ReactiveExpert::with_lookahead_width`]).
    #[serde(default)]
    pub lookahead_width_m: f32,
    /// The reactive teacher lands only this close to the target horizontally, m
    /// (0: off; see [`ReactiveExpert::with_overhead_landing`]).
    #[serde(default)]
    pub overhead_landing_m: f32,
    /// The reactive teacher tracks the goal's altitude within this horizontal
    /// distance of it, m (see [`ReactiveExpert::with_approach_range`]).
    #[serde(default = "default_approach_range")]
    pub approach_range_m: f32,
    /// The reactive teacher climbs to this altitude while beyond the approach
    /// range, m (0: off; see [`ReactiveExpert::with_cruise_altitude`]).
    #[serde(default)]
    pub cruise_altitude_m: f32,
    /// Record [`SceneCells`] with every sample (privileged depth and target
    /// labels for auxiliary training tasks).
    #[serde(default)]
    pub scene_cells: bool,
}

fn default_teacher_land_radius() -> f32 {
    EXPERT_LAND_RADIUS_M
}

fn default_approach_range() -> f32 {
    aerodpo_sim::REACTIVE_APPROACH_RANGE_M
}

/// The privileged pilot whose decisions are the labels.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Teacher {
    /// [`Expert`]: A* over the inflated occupancy grid, global detours.
    #[default]
    Planner,
    /// [`ReactiveExpert`]: hint turns and a local field, what is ahead decides.
    Reactive,
}

impl std::str::FromStr for Teacher {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "planner" => Ok(Teacher::Planner),
            "reactive" => Ok(Teacher::Reactive),
            _ => Err(format!("unknown teacher {s:?}: expected planner or reactive")),
        }
    }
}

/// The reactive teacher of `opts` (its look-ahead and its width, overhead landing radius,
/// approach range and cruise altitude).
fn reactive_teacher(opts: &DemoOptions) -> Result<ReactiveExpert, String> {
    let e = ReactiveExpert::with_lookahead(opts.lookahead_m).map_err(|e| format!("--lookahead: {e}"))?;
    let e = e.with_lookahead_width(opts.lookahead_width_m).map_err(|e| format!("--lookahead-width: {e}"))?;
    let e = e.with_land_radius(opts.teacher_land_radius_m).map_err(|e| format!("--teacher-land-radius: {e}"))?;
    let e = e.with_overhead_landing(opts.overhead_landing_m).map_err(|e| format!("--overhead-landing: {e}"))?;
    let e = e.with_approach_range(opts.approach_range_m).map_err(|e| format!("--approach-range: {e}"))?;
    e.with_cruise_altitude(opts.cruise_altitude_m).map_err(|e| format!("--cruise-altitude: {e}"))
}

/// A [`Teacher`] as a pilot (cloned for the relabelled states).
#[derive(Debug, Clone)]
enum Labeller {
    Planner(Expert),
    Reactive(ReactiveExpert),
}

impl Labeller {
    /// The teacher of `opts`; a bad look-ahead or overhead landing radius is refused.
    fn new(opts: &DemoOptions) -> Result<Self, DataError> {
        Ok(match opts.teacher {
            Teacher::Planner => Labeller::Planner(Expert::new()),
            Teacher::Reactive => Labeller::Reactive(reactive_teacher(opts).map_err(DataError::Options)?),
        })
    }

    fn pilot(&mut self) -> &mut dyn Pilot {
        match self {
            Labeller::Planner(e) => e,
            Labeller::Reactive(r) => r,
        }
    }
}

fn default_near_target_max() -> f32 {
    35.0
}

fn default_land_radius() -> f32 {
    EXPERT_LAND_RADIUS_M
}

/// Who flies the routes of a recording.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Flight {
    /// The expert flies; its own states are recorded (plus perturbed ones).
    #[default]
    Expert,
    /// A learned policy flies; its states are recorded with the expert's labels.
    Learner,
    /// Nobody flies: only near-target and start-heading states are recorded.
    None,
}

impl std::str::FromStr for Flight {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "expert" => Ok(Flight::Expert),
            "learner" => Ok(Flight::Learner),
            "none" => Ok(Flight::None),
            _ => Err(format!("unknown flight {s:?}: expected expert, learner or none")),
        }
    }
}

impl Default for DemoOptions {
    fn default() -> Self {
        DemoOptions {
            split: Split::Train,
            start: 0,
            routes: 100,
            shard_routes: 10,
            view_size: 96,
            perturb_prob: 0.3,
            perturb_xy_m: 4.0,
            perturb_z_m: 2.0,
            perturb_yaw_rad: 0.8,
            seed: 0,
            flight: Flight::Expert,
            learner: None,
            near_target: 0,
            near_target_max_m: default_near_target_max(),
            land_radius_m: default_land_radius(),
            teacher: Teacher::Planner,
            start_headings: 0,
            teacher_land_radius_m: default_teacher_land_radius(),
            lookahead_m: 0.0,
            lookahead_width_m: 0.0,
            overhead_landing_m: 0.0,
            approach_range_m: default_approach_range(),
            cruise_altitude_m: 0.0,
            scene_cells: false,
        }
    }
}

/// Why recording or reading demonstrations failed.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The options are unusable.
    #[error("invalid demonstration options: {0}")]
    Options(String),
    /// A route could not be built or flown.
    #[error("route {route} of {split}: {message}")]
    Route {
        /// Split.
        split: Split,
        /// Route.
        route: u32,
        /// What failed.
        message: String,
    },
    /// A file could not be read or written.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What failed.
        message: String,
    },
    /// A shard is not a valid demonstration shard (truncated, wrong columns, bad values).
    #[error("demonstration shard {path} is corrupt: {message}")]
    Corrupt {
        /// The shard.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The directory has no shards or no samples.
    #[error("no demonstrations in {0}: expected demos-*.parquet shards with at least one sample")]
    Empty(PathBuf),
    /// The existing shards were recorded with other options.
    #[error("{path} was recorded with other options ({message}); use another --out or the same options")]
    OptionsMismatch {
        /// The manifest.
        path: PathBuf,
        /// What differs.
        message: String,
    },
}

fn io(path: &Path, e: impl std::fmt::Display) -> DataError {
    DataError::Io { path: path.to_path_buf(), message: e.to_string() }
}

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

/// The index of `h` in [`DirectionHint::ALL`] (the `hint` column).
pub fn hint_index(h: DirectionHint) -> u8 {
    DirectionHint::ALL.iter().position(|&x| x == h).unwrap_or(0) as u8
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

/// The target as seen from the episode's vehicle: body-frame forward, right
/// and down offsets, m.
pub fn target_frd(ep: &Episode) -> [f32; 3] {
    let p = ep.pose();
    let d = ep.route().target - p.position;
    let (forward, right) = p.ned_to_body(d.north, d.east);
    [forward, right, d.down]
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

fn png_of(rgb: &[u8], w: u32, h: u32) -> Result<Vec<u8>, String> {
    let mut buf = Vec::new();
    image::codecs::png::PngEncoder::new(&mut buf)
        .write_image(rgb, w, h, image::ExtendedColorType::Rgb8)
        .map_err(|e| e.to_string())?;
    Ok(buf)
}

use image::ImageEncoder;

/// The expert's label of a relabelled state: ` LAND` within `land_radius_m`, else
/// what `expert` does there.
fn label(expert: &mut Labeller, ep: &Episode, opts: &DemoOptions) -> anyhow::Result<Decision> {
    if ep.distance_to_target() <= opts.land_radius_m {
        return Ok(LAND);
    }
    expert.pilot().decide(ep)
}

/// Records the samples of one route flown by the expert (see [`record_route_with`]).
pub fn record_route(catalog: &Catalog, opts: &DemoOptions, index: u32) -> Result<Vec<Sample>, DataError> {
    record_route_with(catalog, opts, index, None)
}

/// Records the samples of one route: near-target states, then the flight of
/// [`DemoOptions::flight`] (`learner` must be given for [`Flight::Learner`]).
pub fn record_route_with<'p>(
    catalog: &Catalog,
    opts: &DemoOptions,
    index: u32,
    learner: Option<&mut (dyn Pilot + 'p)>,
) -> Result<Vec<Sample>, DataError> {
    let err = |m: String| DataError::Route { split: opts.split, route: index, message: m };
    let route = catalog.route(opts.split, index).map_err(|e| err(e.to_string()))?;
    let mut ep = Episode::new(catalog.world(route.map), route);
    let mut expert = Labeller::new(opts)?;
    expert.pilot().reset(&ep);
    // One stream per route: shards are independent of each other and of order.
    let route_seed = opts.seed ^ (index as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let mut rng = ChaCha8Rng::seed_from_u64(route_seed);
    // Near-target poses draw from their own stream: adding them leaves the
    // flight's perturbations (and so its samples) unchanged.
    let mut near_rng = ChaCha8Rng::seed_from_u64(route_seed ^ 0x6E65_6172_7461_7267);
    let v = opts.view_size;
    let mut rgb = vec![0u8; (v * 2 * v * 3) as usize];
    let (mut depth, mut objects) = (vec![0f32; (v * 2 * v) as usize], vec![0u16; (v * 2 * v) as usize]);
    let mut out = Vec::new();
    let mut push = |ep: &Episode, d: &Decision, perturbed: bool, rgb: &mut [u8]| -> Result<(), DataError> {
        let scene = if opts.scene_cells {
            ep.render_labelled(v, rgb, Some(&mut depth), &mut objects).map_err(|e| err(e.to_string()))?;
            Some(SceneCells::pool(v, &depth, &objects).map_err(err)?)
        } else {
            ep.render(v, rgb, None).map_err(|e| err(e.to_string()))?;
            None
        };
        out.push(Sample {
            png: png_of(rgb, v, 2 * v).map_err(err)?,
            hint: ep.hint(),
            description: ep.description().to_string(),
            action: d.to_string(),
            split: opts.split.name().to_string(),
            route: index,
            step: ep.steps(),
            perturbed,
            target_frd_m: Some(target_frd(ep)),
            scene,
        });
        Ok(())
    };
    // Relabelled states beside the flight (near-target, start headings): the
    // vehicle moved from its start by (offset, yaw) and labelled by a fresh
    // teacher, which plans from that pose; then put back. A refused pose
    // records nothing.
    let start = ep.snapshot();
    let mut relabel_moved = |ep: &mut Episode, offset: Ned, yaw: f32, what: &str| -> Result<(), DataError> {
        if ep.perturb(offset, yaw).is_ok() {
            let mut e2 = Labeller::new(opts)?;
            let d = label(&mut e2, ep, opts).map_err(|e| err(format!("expert {what}: {e:#}")))?;
            push(ep, &d, true, &mut rgb)?;
        }
        ep.restore(&start).map_err(|e| err(e.to_string()))
    };
    let target = ep.route().target;
    for _ in 0..opts.near_target {
        let r = near_rng.gen_range(0.0..=opts.near_target_max_m);
        let bearing = near_rng.gen_range(-std::f32::consts::PI..std::f32::consts::PI);
        let above = near_rng.gen_range(3.0..=12.0);
        // Half the poses look roughly at the target (as when arriving), half anywhere.
        let look = if near_rng.gen_bool(0.5) {
            near_rng.gen_range(-0.6..=0.6)
        } else {
            near_rng.gen_range(-std::f32::consts::PI..std::f32::consts::PI)
        };
        let at = Ned {
            north: target.north - r * bearing.cos(),
            east: target.east - r * bearing.sin(),
            down: target.down - above,
        };
        let pose = ep.pose();
        let yaw = aerodpo_core::wrap_angle(bearing + look - pose.yaw_rad);
        relabel_moved(&mut ep, at - pose.position, yaw, "near the target")?;
    }
    // Their own stream too: the flight's samples stay the same.
    let mut start_rng = ChaCha8Rng::seed_from_u64(route_seed ^ 0x7374_6172_7468_6467);
    for _ in 0..opts.start_headings {
        let yaw = start_rng.gen_range(-std::f32::consts::PI..std::f32::consts::PI);
        relabel_moved(&mut ep, Ned::ZERO, yaw, "at the start")?;
    }
    let mut learner = match (opts.flight, learner) {
        (Flight::None, _) => return Ok(out),
        (Flight::Learner, None) => return Err(err("a learner flight needs a learner policy".into())),
        (Flight::Learner, Some(l)) => {
            l.reset(&ep);
            Some(l)
        }
        (Flight::Expert, _) => None,
    };
    while !ep.is_done() {
        let d = if learner.is_none() {
            expert.pilot().decide(&ep).map_err(|e| err(format!("expert: {e:#}")))?
        } else {
            label(&mut expert, &ep, opts).map_err(|e| err(format!("expert on a learner state: {e:#}")))?
        };
        push(&ep, &d, learner.is_some(), &mut rgb)?;
        if !d.land && rng.gen::<f32>() < opts.perturb_prob {
            let off = Ned {
                north: rng.gen_range(-1.0..=1.0) * opts.perturb_xy_m,
                east: rng.gen_range(-1.0..=1.0) * opts.perturb_xy_m,
                down: rng.gen_range(-1.0..=1.0) * opts.perturb_z_m,
            };
            let yaw = rng.gen_range(-1.0..=1.0) * opts.perturb_yaw_rad;
            let snap = ep.snapshot();
            if ep.perturb(off, yaw).is_ok() {
                let mut e2 = expert.clone();
                let d2 = e2.pilot().decide(&ep).map_err(|e| err(format!("expert on a perturbed state: {e:#}")))?;
                push(&ep, &d2, true, &mut rgb)?;
            }
            ep.restore(&snap).map_err(|e| err(e.to_string()))?;
        }
        match learner.as_deref_mut() {
            None => {
                ep.step(&d);
            }
            Some(l) => {
                let dl = l.decide(&ep).map_err(|e| err(format!("learner {}: {e:#}", l.name())))?;
                let snap = ep.snapshot();
                let o = ep.step(&dl);
                let fatal = matches!(
                    o.status,
                    Status::Ended(EndReason::Collision | EndReason::StoppedFar | EndReason::OutOfBounds)
                );
                if fatal && dl != d {
                    ep.restore(&snap).map_err(|e| err(e.to_string()))?;
                    ep.step(&d);
                }
            }
        }
    }
    Ok(out)
}

/// What [`record`] did.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RecordSummary {
    /// Shards in the directory.
    pub shards: u32,
    /// Shards written by this call (the rest existed).
    pub written: u32,
    /// Samples in all shards.
    pub samples: usize,
    /// Of which relabelled states (perturbed, near-target or learner states).
    pub perturbed: usize,
    /// Samples labelled with a stop (` LAND`).
    pub stops: usize,
}

/// Records `opts` into `out`, skipping shards that already exist and read back.
/// `progress(routes_done)` is called after each route.
pub fn record(out: &Path, opts: &DemoOptions, progress: impl FnMut(u32)) -> Result<RecordSummary, DataError> {
    record_with(out, opts, None, progress)
}

/// Like [`record`], with the learner policy of a [`Flight::Learner`] recording.
pub fn record_with<'p>(
    out: &Path,
    opts: &DemoOptions,
    mut learner: Option<&mut (dyn Pilot + 'p)>,
    mut progress: impl FnMut(u32),
) -> Result<RecordSummary, DataError> {
    if opts.flight == Flight::Learner && learner.is_none() {
        return Err(DataError::Options("a learner flight needs a learner policy (--learner DIR)".into()));
    }
    if opts.flight == Flight::None && opts.near_target == 0 && opts.start_headings == 0 {
        return Err(DataError::Options(
            "--flight none records only near-target and start-heading states: give --near-target N or \
             --start-headings N"
                .into(),
        ));
    }
    let finite_non_negative = |x: f32| x.is_finite() && x >= 0.0;
    if !finite_non_negative(opts.land_radius_m) || !finite_non_negative(opts.near_target_max_m) {
        return Err(DataError::Options("--land-radius and --near-target-max must be finite and ≥ 0".into()));
    }
    let reactive = reactive_teacher(opts).map_err(DataError::Options)?;
    if !reactive.is_plain() && opts.teacher != Teacher::Reactive {
        return Err(DataError::Options(
            "--teacher-land-radius, --lookahead, --lookahead-width, --overhead-landing, --approach-range and --cruise-altitude are the reactive teacher's: give them with --teacher reactive"
                .into(),
        ));
    }
    if opts.routes == 0 || opts.shard_routes == 0 {
        return Err(DataError::Options("--routes and --shard-routes must be at least 1".into()));
    }
    if opts.start.saturating_add(opts.routes) > opts.split.len() {
        return Err(DataError::Options(format!(
            "routes {}..{} exceed split {} ({} routes)",
            opts.start,
            opts.start + opts.routes,
            opts.split,
            opts.split.len()
        )));
    }
    if !(0.0..=1.0).contains(&opts.perturb_prob) || opts.view_size == 0 {
        return Err(DataError::Options("--perturb-prob must be in 0..1 and --view-size ≥ 1".into()));
    }
    if opts.scene_cells && !opts.view_size.is_multiple_of(SCENE_CELL_PX) {
        return Err(DataError::Options(format!(
            "--scene-cells needs a --view-size that is a multiple of {SCENE_CELL_PX} px, got {}",
            opts.view_size
        )));
    }
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    // The options file pins a directory to one recording: resuming with other
    // options would mix two datasets.
    let opath = out.join("options.json");
    let otext = serde_json::to_string_pretty(opts).map_err(|e| io(&opath, e))?;
    match std::fs::read_to_string(&opath) {
        Ok(prev) => {
            let prev: DemoOptions = serde_json::from_str(&prev)
                .map_err(|e| DataError::OptionsMismatch { path: opath.clone(), message: e.to_string() })?;
            if &prev != opts {
                return Err(DataError::OptionsMismatch { path: opath, message: format!("{prev:?}") });
            }
        }
        Err(_) => crate::fsutil::write_atomic(&opath, otext.as_bytes()).map_err(|e| io(&opath, e))?,
    }
    let catalog = Catalog::new();
    let n_shards = opts.routes.div_ceil(opts.shard_routes);
    let (mut written, mut samples, mut perturbed, mut stops, mut done) = (0, 0, 0, 0, 0);
    for k in 0..n_shards {
        let path = out.join(shard_name(k));
        let lo = opts.start + k * opts.shard_routes;
        let hi = (lo + opts.shard_routes).min(opts.start + opts.routes);
        let existing = if path.exists() {
            match read_shard(&path) {
                Ok(s) => Some(s),
                Err(e) => {
                    tracing::warn!("rewriting unreadable shard {}: {e}", path.display());
                    None
                }
            }
        } else {
            None
        };
        let shard = match existing {
            Some(s) => s,
            None => {
                let mut s = Vec::new();
                for i in lo..hi {
                    s.extend(record_route_with(&catalog, opts, i, learner.as_deref_mut())?);
                    progress(done + i - lo + 1);
                }
                write_shard(&path, &s)?;
                written += 1;
                s
            }
        };
        done += hi - lo;
        progress(done);
        samples += shard.len();
        perturbed += shard.iter().filter(|s| s.perturbed).count();
        stops += shard.iter().filter(|s| s.is_landing()).count();
    }
    let summary = RecordSummary { shards: n_shards, written, samples, perturbed, stops };
    let mpath = out.join(MANIFEST_FILE);
    let m = serde_json::json!({"options": opts, "shards": n_shards, "samples": samples, "perturbed": perturbed, "stops": stops});
    crate::fsutil::write_atomic(&mpath, m.to_string().as_bytes()).map_err(|e| io(&mpath, e))?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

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
