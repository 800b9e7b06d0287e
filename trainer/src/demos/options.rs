//! What a recording is asked to do: the routes, the perturbations, who flies and who
//! labels; also the flags of `aerodpo-train demos`.

use aerodpo_sim::pilot::EXPERT_LAND_RADIUS_M;
use aerodpo_sim::Split;

/// Options of a recording, and the flags of `aerodpo-train demos` that set them (one
/// definition: the command flattens it).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, PartialEq, clap::Args)]
pub struct DemoOptions {
    /// Split the routes come from.
    #[arg(
        long,
        default_value = "train",
        help = "Split the routes come from: train, seen, unseen-object or unseen-map"
    )]
    pub split: Split,
    /// First route.
    #[arg(long, default_value_t = 0, help = "First route")]
    pub start: u32,
    /// Number of routes.
    #[arg(long, help = "Number of routes (from --start)")]
    pub routes: u32,
    /// Routes per shard.
    #[arg(long, default_value_t = 10, help = "Routes per shard (the unit of resumption)")]
    pub shard_routes: u32,
    /// Side of one camera view, px (the mosaic is `view × 2·view`).
    #[arg(
        long,
        default_value_t = 96,
        help = "Side of one camera view in px (the mosaic is view x 2*view); must match the model"
    )]
    pub view_size: u32,
    /// Probability of recording a perturbed recovery state at each step.
    #[arg(
        long,
        default_value_t = 0.3,
        help = "Probability, per expert step, of also recording an expert-labelled perturbed state"
    )]
    pub perturb_prob: f32,
    /// Largest horizontal displacement of a perturbation, m.
    #[arg(
        long = "perturb-xy",
        default_value_t = 4.0,
        help = "Largest horizontal displacement of a perturbed state, m"
    )]
    pub perturb_xy_m: f32,
    /// Largest vertical displacement, m.
    #[arg(
        long = "perturb-z",
        value_name = "M",
        default_value_t = 2.0,
        help = "Largest vertical displacement of a perturbed state, m"
    )]
    pub perturb_z_m: f32,
    /// Largest yaw perturbation, rad.
    #[arg(long = "perturb-yaw", value_name = "RAD", default_value_t = 0.8, help = "Largest yaw perturbation, rad")]
    pub perturb_yaw_rad: f32,
    /// Seed of the perturbations.
    #[arg(long, default_value_t = 0, help = "Seed of the perturbations (same seed and options, same bytes)")]
    pub seed: u64,
    /// Who flies each route (and whose states are recorded).
    #[serde(default)]
    #[arg(
        long,
        default_value = "expert",
        help = "Who flies each route: expert (its states, plus perturbed ones), learner (the model of --learner flies, every state it visits is labelled by the expert: a DAgger round) or none (near-target states only)"
    )]
    pub flight: Flight,
    /// Identity of the learner for [`Flight::Learner`] (its directory and a digest
    /// of its files), so a directory is never resumed with another learner.
    #[serde(default)]
    #[arg(skip)]
    pub learner: Option<String>,
    /// Near-target states recorded per route.
    #[serde(default)]
    #[arg(
        long,
        default_value_t = 0,
        help = "Near-target states per route: seeded poses around the target labelled LAND within --land-radius and with the expert's move otherwise"
    )]
    pub near_target: u32,
    /// Largest horizontal distance of a near-target state from the target, m.
    #[serde(default = "default_near_target_max")]
    #[arg(long = "near-target-max", value_name = "M", default_value_t = default_near_target_max(), help = "Largest horizontal distance of a near-target state from the target, m")]
    pub near_target_max_m: f32,
    /// Relabelled states (near-target, learner) this close to the target (3-D) are
    /// labelled ` LAND`, m. The expert's own flight keeps its own landing radius.
    #[serde(default = "default_land_radius")]
    #[arg(long = "land-radius", value_name = "M", default_value_t = default_land_radius(), help = "Relabelled states (near-target, learner) within this 3-D distance of the target are labelled LAND, m (the teacher's own flight lands at --teacher-land-radius)")]
    pub land_radius_m: f32,
    /// Who labels the states (and flies [`Flight::Expert`]).
    #[serde(default)]
    #[arg(
        long,
        default_value = "planner",
        help = "Who labels the states: planner (A* with global detours) or reactive (hint turns and a local field over the geometry ahead: what a policy can see)"
    )]
    pub teacher: Teacher,
    /// Extra states per route at the start position with seeded random headings,
    /// labelled by the teacher (see the module docs).
    #[serde(default)]
    #[arg(
        long,
        default_value_t = 0,
        help = "Extra states per route at the start position, turned to seeded random headings and labelled by the teacher: a start with the target behind looks like a state just past it, where the expert lands"
    )]
    pub start_headings: u32,
    /// The reactive teacher's own landing radius, m (3-D; see
    /// [`ReactiveExpert::with_land_radius`]).
    #[serde(default = "default_teacher_land_radius")]
    #[arg(long = "teacher-land-radius", value_name = "M", default_value_t = default_teacher_land_radius(), help = "The reactive teacher's own landing radius, m (3-D, below the 20 m success radius): wider, it stops with the target still ahead, before it reaches what the target stands on")]
    pub teacher_land_radius_m: f32,
    /// The reactive teacher's look-ahead, m (0: off; see [`ReactiveExpert::with_lookahead`]).
    #[serde(default)]
    #[arg(
        long = "lookahead",
        default_value_t = 0.0,
        help = "The reactive teacher's look-ahead, m (0: off): it also charges each move for an obstacle on the level line beyond it, so it climbs or steers while the obstacle is still ahead rather than once the next 5 m are blocked"
    )]
    pub lookahead_m: f32,
    /// Half-width of the reactive teacher's look-ahead corridor, m (0: the
    /// path's line alone; see [`ReactiveExpert::with_lookahead_width`]).
    #[serde(default)]
    #[arg(
        long = "lookahead-width",
        default_value_t = 0.0,
        help = "Half-width of the reactive teacher's look-ahead corridor, m (0: the path's line alone): it then avoids what stands beside its path too"
    )]
    pub lookahead_width_m: f32,
    /// The reactive teacher lands only this close to the target horizontally, m
    /// (0: off; see [`ReactiveExpert::with_overhead_landing`]).
    #[serde(default)]
    #[arg(
        long = "overhead-landing",
        default_value_t = 0.0,
        help = "The reactive teacher lands only within this horizontal distance of the target, over it (it also has pure vertical moves), m (0: off): its stop is then where the target fills the down view"
    )]
    pub overhead_landing_m: f32,
    /// The reactive teacher tracks the goal's altitude within this horizontal
    /// distance of it, m (see [`ReactiveExpert::with_approach_range`]).
    #[serde(default = "default_approach_range")]
    #[arg(long = "approach-range", value_name = "M", default_value_t = default_approach_range(), help = "The reactive teacher tracks the goal's altitude within this horizontal distance of the goal, m: 40 by default (its descents then depend on a distance no camera shows); more than the map's size: all the way")]
    pub approach_range_m: f32,
    /// The reactive teacher climbs to this altitude while beyond the approach
    /// range, m (0: off; see [`ReactiveExpert::with_cruise_altitude`]).
    #[serde(default)]
    #[arg(
        long = "cruise-altitude",
        default_value_t = 0.0,
        help = "The reactive teacher climbs to this altitude while it is beyond the approach range, m (0: off): above the clutter a student's late or missed avoidance costs less"
    )]
    pub cruise_altitude_m: f32,
    /// Record [`SceneCells`] with every sample (privileged depth and target
    /// labels for auxiliary training tasks).
    #[serde(default)]
    #[arg(
        long,
        help = "Also record, with every sample, privileged labels of what its mosaic shows in 8-px cells: mean inverse depth and the target's share of the cell (for `sft --scene-aux`; the view size must be a multiple of 8)"
    )]
    pub scene_cells: bool,
}

fn default_teacher_land_radius() -> f32 {
    EXPERT_LAND_RADIUS_M
}

fn default_approach_range() -> f32 {
    aerodpo_sim::REACTIVE_APPROACH_RANGE_M
}

fn default_near_target_max() -> f32 {
    35.0
}

fn default_land_radius() -> f32 {
    EXPERT_LAND_RADIUS_M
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

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        opts: DemoOptions,
    }

    #[test]
    fn the_flags_defaults_are_the_options_defaults_and_each_flag_sets_its_field() {
        let parsed = Cli::try_parse_from(["demos", "--routes", "100"]).unwrap().opts;
        assert_eq!(parsed, DemoOptions::default());
        let o = Cli::try_parse_from([
            "demos",
            "--routes",
            "3",
            "--split",
            "seen",
            "--perturb-xy",
            "1.5",
            "--teacher",
            "reactive",
            "--flight",
            "none",
            "--scene-cells",
        ])
        .unwrap()
        .opts;
        assert_eq!((o.routes, o.split, o.perturb_xy_m, o.teacher), (3, Split::Seen, 1.5, Teacher::Reactive));
        assert_eq!((o.flight, o.scene_cells, o.learner), (Flight::None, true, None));
        assert!(Cli::try_parse_from(["demos"]).is_err(), "--routes is required");
        let e = Cli::try_parse_from(["demos", "--routes", "1", "--split", "mars"]).err().expect("unknown split");
        assert!(e.to_string().contains("mars"), "{e}");
    }
}
