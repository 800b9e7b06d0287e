//! Episodes: the vehicle flying one route, step by step, with termination rules,
//! metrics inputs, bit-exact snapshots and a ring of recent per-step snapshots.
//!
//! Why one file of ~700 lines: an [`Episode`] and its [`Snapshot`] are one invariant —
//! every field stepped is a field restored, bit for bit — and the step, the perturbation and the
//! restore read and write the same private state; kept together, the snapshot cannot miss a field
//! added to the step.

use crate::geometry::{to_ned, to_v3, Primitive, V3};
use crate::render::{self, RenderError};
use crate::routes::{Difficulty, Route, Split};
use crate::vehicle::{PrimitiveTracker, Setpoint, VehicleParams, VehicleState};
use crate::world::{Contact, ContactKind, World};
use aerodpo_core::{Decision, DirectionHint, MotionPrimitive, Ned, Pose, MAX_EPISODE_STEPS, SUCCESS_RADIUS_M};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;
use std::sync::Arc;

/// A step whose horizontal move is below this counts towards "stuck", m.
pub const STUCK_MOVE_M: f32 = 0.05;
/// More than this many consecutive stuck steps end the episode.
pub const STUCK_STEPS: u32 = 15;
/// Leaving the map square by more than this ends the episode, m.
pub const OUT_OF_BOUNDS_MARGIN_M: f32 = 30.0;
/// Flying above this altitude ends the episode, m.
pub const MAX_ALTITUDE_M: f32 = 120.0;
/// Snapshots kept in the ring of recent steps.
pub const RING_LEN: usize = 4;

/// Why an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EndReason {
    /// Stopped within [`SUCCESS_RADIUS_M`] of the target.
    Success,
    /// Stopped farther away (a wrong stop: an NCF).
    StoppedFar,
    /// The body touched the world.
    Collision,
    /// Horizontal moves below 5 cm for more than 15 consecutive steps.
    Stuck,
    /// 200 steps without stopping.
    Timeout,
    /// Left the map or climbed above the ceiling.
    OutOfBounds,
}

/// Whether the episode goes on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Status {
    /// Still flying.
    Running,
    /// Ended.
    Ended(EndReason),
}

/// What one step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepOutcome {
    /// Steps taken so far (this one included).
    pub step: u32,
    /// Pose after the step.
    pub pose: Pose,
    /// Status after the step.
    pub status: Status,
    /// The contact, when the step ended in a collision.
    pub contact: Option<Contact>,
    /// Distance to the target after the step, m.
    pub distance_to_target_m: f32,
    /// Horizontal distance moved during the step, m.
    pub horizontal_move_m: f32,
}

/// Why an episode operation was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StepError {
    /// The episode already ended.
    #[error("the episode has ended ({0:?}); restore a snapshot or start a new one")]
    Ended(EndReason),
    /// `substep`/`end_action` without `begin_action`, or `begin_action` twice.
    #[error("{0}")]
    Sequence(&'static str),
}

/// Why a perturbation was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PerturbError {
    /// The episode cannot be changed now.
    #[error(transparent)]
    Step(#[from] StepError),
    /// The offset or yaw was NaN or infinite.
    #[error("perturbation must be finite")]
    NotFinite,
    /// The body would overlap the world at the new position.
    #[error("the perturbed position is inside geometry (clearance {clearance_m:.2} m < body radius)")]
    Occupied {
        /// Distance from the new centre to the nearest geometry, m.
        clearance_m: f32,
    },
}

/// Why a snapshot could not be restored.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RestoreError {
    /// The snapshot belongs to another route.
    #[error("snapshot of route {snapshot_split}/{snapshot_route} cannot be restored into route {split}/{route}")]
    OtherRoute {
        /// Split of the snapshot.
        snapshot_split: Split,
        /// Route of the snapshot.
        snapshot_route: u32,
        /// Split of the episode.
        split: Split,
        /// Route of the episode.
        route: u32,
    },
}

#[derive(Debug, Clone, PartialEq)]
struct Active {
    tracker: PrimitiveTracker,
    start: V3,
    free_radius: f32,
    substeps: u32,
}

/// The whole mutable state of an episode — a plain value; restoring it makes the
/// future bit-identical. It serializes (serde) so mined states can be stored.
#[derive(Debug, PartialEq, Serialize, Deserialize)]
pub struct Snapshot {
    split: Split,
    route: u32,
    vehicle: VehicleState,
    step: u32,
    status: Status,
    path_length_m: f32,
    min_target_distance_m: f32,
    stuck_run: u32,
    trajectory: Vec<Pose>,
    rng: ChaCha8Rng,
    gust: [f32; 3],
    #[serde(with = "serde_active")]
    active: Option<Active>,
    contact: Option<Contact>,
    substeps: u64,
}

/// `Active` holds a `V3` (glam) which has no serde here: store it as an array.
mod serde_active {
    use super::Active;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    #[derive(Serialize, Deserialize)]
    struct Plain {
        tracker: crate::vehicle::PrimitiveTracker,
        start: [f32; 3],
        free_radius: f32,
        substeps: u32,
    }

    pub fn serialize<S: Serializer>(a: &Option<Active>, s: S) -> Result<S::Ok, S::Error> {
        a.as_ref()
            .map(|a| Plain {
                tracker: a.tracker,
                start: a.start.into(),
                free_radius: a.free_radius,
                substeps: a.substeps,
            })
            .serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<Active>, D::Error> {
        Ok(Option::<Plain>::deserialize(d)?.map(|p| Active {
            tracker: p.tracker,
            start: p.start.into(),
            free_radius: p.free_radius,
            substeps: p.substeps,
        }))
    }
}

impl Clone for Snapshot {
    fn clone(&self) -> Self {
        let mut trajectory = Vec::with_capacity(self.trajectory.capacity().max(self.trajectory.len()));
        trajectory.extend_from_slice(&self.trajectory);
        Snapshot {
            split: self.split,
            route: self.route,
            vehicle: self.vehicle,
            step: self.step,
            status: self.status,
            path_length_m: self.path_length_m,
            min_target_distance_m: self.min_target_distance_m,
            stuck_run: self.stuck_run,
            trajectory,
            rng: self.rng.clone(),
            gust: self.gust,
            active: self.active.clone(),
            contact: self.contact,
            substeps: self.substeps,
        }
    }

    /// Field by field, so the trajectory's buffer is reused: restoring a snapshot
    /// and recording the ring of recent steps allocate nothing once warmed up.
    fn clone_from(&mut self, o: &Self) {
        self.split = o.split;
        self.route = o.route;
        self.vehicle = o.vehicle;
        self.step = o.step;
        self.status = o.status;
        self.path_length_m = o.path_length_m;
        self.min_target_distance_m = o.min_target_distance_m;
        self.stuck_run = o.stuck_run;
        self.trajectory.clone_from(&o.trajectory);
        self.rng.clone_from(&o.rng);
        self.gust = o.gust;
        self.active.clone_from(&o.active);
        self.contact = o.contact;
        self.substeps = o.substeps;
    }
}

impl Snapshot {
    /// Steps taken when the snapshot was taken.
    pub fn step(&self) -> u32 {
        self.step
    }
    /// The pose at the snapshot.
    pub fn pose(&self) -> Pose {
        self.vehicle.pose()
    }
    /// The vehicle state at the snapshot.
    pub fn vehicle(&self) -> &VehicleState {
        &self.vehicle
    }
}

/// A snapshot taken just before a step, and the decision executed from it.
#[derive(Debug, Clone, PartialEq)]
pub struct RecentStep {
    /// The state before the step.
    pub snapshot: Snapshot,
    /// The decision taken there.
    pub decision: Decision,
}

/// The metrics of one finished (or interrupted) episode.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// Split.
    pub split: Split,
    /// Route index.
    pub route: u32,
    /// Easy/Hard.
    pub difficulty: Difficulty,
    /// Why it ended (`None` while running).
    pub end: Option<EndReason>,
    /// Steps taken.
    pub steps: u32,
    /// Stopped within 20 m of the target.
    pub success: bool,
    /// Came within 20 m of the target at some step.
    pub oracle_success: bool,
    /// Final distance to the end of the reference path, m.
    pub ne_m: f32,
    /// Final distance to the target, m.
    pub final_target_distance_m: f32,
    /// Flown path length, m.
    pub path_length_m: f32,
    /// Reference path length, m.
    pub reference_length_m: f32,
    /// Success weighted by path length: `S · L / max(P, L)`, `L = reference − 20 m`.
    pub spl: f32,
    /// What the body hit, for collisions.
    pub contact: Option<ContactKind>,
}

/// Success weighted by path length with TravelUAV's `L = reference − 20 m`.
pub fn spl(success: bool, reference_length_m: f32, path_length_m: f32) -> f32 {
    if !success {
        return 0.0;
    }
    let l = reference_length_m - SUCCESS_RADIUS_M;
    if l <= 0.0 {
        return 1.0;
    }
    l / path_length_m.max(l)
}

/// One route being flown.
pub struct Episode {
    world: Arc<World>,
    route: Arc<Route>,
    params: VehicleParams,
    s: Snapshot,
    ring: VecDeque<RecentStep>,
}

impl std::fmt::Debug for Episode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Episode")
            .field("split", &self.route.split)
            .field("route", &self.route.id)
            .field("step", &self.s.step)
            .field("status", &self.s.status)
            .finish()
    }
}

impl Episode {
    /// Starts `route` in `world` (its map) with default vehicle limits.
    pub fn new(world: Arc<World>, route: Arc<Route>) -> Self {
        Self::with_params(world, route, VehicleParams::default())
    }

    /// Starts `route` with explicit vehicle limits.
    pub fn with_params(world: Arc<World>, route: Arc<Route>, params: VehicleParams) -> Self {
        let seed = route.split.seed() ^ ((route.id as u64) << 32) ^ 0xE915_0DE5;
        let start = route.start;
        let d0 = (start.position - route.target).norm();
        let s = Snapshot {
            split: route.split,
            route: route.id,
            vehicle: VehicleState::at(start),
            step: 0,
            status: Status::Running,
            path_length_m: 0.0,
            min_target_distance_m: d0,
            stuck_run: 0,
            trajectory: {
                // Room for every step, so recording the trajectory never reallocates.
                let mut t = Vec::with_capacity(MAX_EPISODE_STEPS as usize + 1);
                t.push(start);
                t
            },
            rng: ChaCha8Rng::seed_from_u64(seed),
            gust: [0.0; 3],
            active: None,
            contact: None,
            substeps: 0,
        };
        Episode { world, route, params, s, ring: VecDeque::with_capacity(RING_LEN) }
    }

    /// The world.
    pub fn world(&self) -> &Arc<World> {
        &self.world
    }
    /// The route.
    pub fn route(&self) -> &Arc<Route> {
        &self.route
    }
    /// Vehicle limits.
    pub fn params(&self) -> &VehicleParams {
        &self.params
    }
    /// Current pose (NED).
    pub fn pose(&self) -> Pose {
        self.s.vehicle.pose()
    }
    /// Full vehicle state.
    pub fn vehicle(&self) -> &VehicleState {
        &self.s.vehicle
    }
    /// Steps taken.
    pub fn steps(&self) -> u32 {
        self.s.step
    }
    /// Status.
    pub fn status(&self) -> Status {
        self.s.status
    }
    /// True once ended.
    pub fn is_done(&self) -> bool {
        self.s.status != Status::Running
    }
    /// Poses at the start and after every step.
    pub fn trajectory(&self) -> &[Pose] {
        &self.s.trajectory
    }
    /// Sub-steps integrated so far (all steps).
    pub fn substeps(&self) -> u64 {
        self.s.substeps
    }
    /// The instruction's object description.
    pub fn description(&self) -> &str {
        &self.route.description
    }
    /// Distance to the target now, m.
    pub fn distance_to_target(&self) -> f32 {
        (self.pose().position - self.route.target).norm()
    }
    /// The fuzzy direction from the true target (see `aerodpo_core::DirectionHint`).
    pub fn hint(&self) -> DirectionHint {
        let p = self.pose();
        // The state is always finite (the integrator clamps nothing into NaN), so
        // `from_offset` cannot fail; fall back to `Here` rather than panic.
        DirectionHint::from_offset(self.route.target - p.position, p.yaw_rad).unwrap_or(DirectionHint::Here)
    }
    /// Route objects (target first).
    pub fn objects(&self) -> &[Primitive] {
        &self.route.objects
    }

    /// Renders the mosaic of the current pose (front over down) into `rgb` and
    /// optionally `depth`, laid out as `FrameLayout::mosaic(view_size, depth)`.
    pub fn render(&self, view_size: u32, rgb: &mut [u8], depth: Option<&mut [f32]>) -> Result<(), RenderError> {
        render::render_mosaic(&self.world, &self.route.objects, &self.pose(), view_size, rgb, depth)
    }

    /// [`Episode::render`], and in `objects` which route object each pixel shows
    /// (`i + 1` for [`Episode::objects`]`[i]`, so 1 is the target; 0 for
    /// anything else): privileged labels for training, never a camera's.
    pub fn render_labelled(
        &self,
        view_size: u32,
        rgb: &mut [u8],
        depth: Option<&mut [f32]>,
        objects: &mut [u16],
    ) -> Result<(), RenderError> {
        render::render_mosaic_labelled(
            &self.world,
            &self.route.objects,
            &self.pose(),
            view_size,
            rgb,
            depth,
            Some(objects),
        )
    }

    /// Executes one decision: a stop ends the episode where it is; anything else
    /// runs its motion primitive to completion (or a collision). A no-op once ended.
    pub fn step(&mut self, decision: &Decision) -> StepOutcome {
        if self.is_done() {
            return self.outcome(0.0);
        }
        if self.s.active.is_some() {
            // An externally driven action was left open: finish it first.
            let _ = self.end_action();
            if self.is_done() {
                return self.outcome(0.0);
            }
        }
        match self.begin_action(decision) {
            Ok(Some(_)) => {
                while let Some(a) = &mut self.s.active {
                    if a.tracker.done() || a.substeps as f32 * self.params.dt_s >= self.params.max_action_time_s {
                        break;
                    }
                    let sp = a.tracker.setpoint(&self.s.vehicle);
                    if self.substep(&sp).is_err() || self.is_done() {
                        break;
                    }
                }
                self.end_action().unwrap_or_else(|_| self.outcome(0.0))
            }
            Ok(None) => self.end_action().unwrap_or_else(|_| self.outcome(0.0)),
            Err(_) => self.outcome(0.0),
        }
    }

    /// Starts executing `decision` for an external driver (e.g. MAVLink setpoints):
    /// records the pre-step snapshot and draws the step's gust. Returns the motion
    /// primitive to follow, or `None` for a stop (call [`Episode::end_action`] next).
    pub fn begin_action(&mut self, decision: &Decision) -> Result<Option<MotionPrimitive>, StepError> {
        if let Status::Ended(r) = self.s.status {
            return Err(StepError::Ended(r));
        }
        if self.s.active.is_some() {
            return Err(StepError::Sequence("begin_action called while an action is active; call end_action first"));
        }
        let entry = match self.ring.len() == RING_LEN {
            // Reuse the oldest entry's buffers.
            true => self.ring.pop_front().map(|mut e| {
                e.snapshot.clone_from(&self.s);
                e.decision = *decision;
                e
            }),
            false => None,
        };
        let entry = entry.unwrap_or_else(|| RecentStep { snapshot: self.s.clone(), decision: *decision });
        self.ring.push_back(entry);
        let a: f32 = self.s.rng.gen_range(0.0..std::f32::consts::TAU);
        let m: f32 = self.s.rng.gen_range(0.0..1.0f32).sqrt() * self.params.gust_mps2;
        self.s.gust = [m * a.cos(), m * a.sin(), 0.0];
        let start = self.s.vehicle.p();
        if decision.is_stop() {
            let d = self.distance_to_target();
            self.s.status =
                Status::Ended(if d <= SUCCESS_RADIUS_M { EndReason::Success } else { EndReason::StoppedFar });
            self.s.active = Some(Active {
                tracker: PrimitiveTracker::new(MotionPrimitive::new(self.pose(), &aerodpo_core::Action::HOVER)),
                start,
                free_radius: 0.0,
                substeps: 0,
            });
            return Ok(None);
        }
        let prim = MotionPrimitive::new(self.pose(), &decision.action());
        let free_radius = self.world.distance(start, &self.route.objects) - self.params.radius_m - 1e-3;
        self.s.active = Some(Active { tracker: PrimitiveTracker::new(prim), start, free_radius, substeps: 0 });
        Ok(Some(prim))
    }

    /// Integrates one sub-step towards `sp` and checks the swept body for contact.
    /// Returns the contact if this sub-step collided (the episode then ends).
    pub fn substep(&mut self, sp: &Setpoint) -> Result<Option<Contact>, StepError> {
        if let Status::Ended(r) = self.s.status {
            return Err(StepError::Ended(r));
        }
        let Some(active) = &mut self.s.active else {
            return Err(StepError::Sequence("substep called without begin_action"));
        };
        active.substeps += 1;
        self.s.substeps += 1;
        let (start, free) = (active.start, active.free_radius);
        let p0 = self.s.vehicle.p();
        let mut next = self.s.vehicle;
        next.integrate(sp, V3::from(self.s.gust), &self.params);
        let p1 = next.p();
        // Inside the ball around the action's start that is free of geometry (by an exact
        // distance query) the segment cannot touch anything: skip the shape cast there.
        let safe = (p0 - start).length() < free && (p1 - start).length() < free;
        let contact = if safe { None } else { self.world.sweep(p0, p1, self.params.radius_m, &self.route.objects) };
        Ok(self.arrive(p0, next, contact))
    }

    /// The vehicle goes from `p0` to `next`, stopping at `contact` if there is one (the
    /// episode then ends in a collision); the path grows and the bounds are checked.
    fn arrive(&mut self, p0: V3, next: VehicleState, contact: Option<Contact>) -> Option<Contact> {
        let p1 = next.p();
        if let Some(c) = contact {
            let at = p0 + (p1 - p0) * c.fraction;
            self.s.path_length_m += (at - p0).length();
            self.s.vehicle = VehicleState { pos: at.into(), vel: [0.0; 3], yaw_rad: next.yaw_rad };
            self.s.contact = Some(c);
            self.s.status = Status::Ended(EndReason::Collision);
            return Some(c);
        }
        self.s.path_length_m += (p1 - p0).length();
        self.s.vehicle = next;
        let h = self.world.half_size() + OUT_OF_BOUNDS_MARGIN_M;
        if p1.x.abs() > h || p1.y.abs() > h || p1.z > MAX_ALTITUDE_M {
            self.s.status = Status::Ended(EndReason::OutOfBounds);
        }
        None
    }

    /// Moves the vehicle to `pose` (with `velocity`) as an outside dynamics model reports it —
    /// a real autopilot's estimate in hardware-in-the-loop — instead of integrating a
    /// setpoint, and checks the swept body for contact exactly as [`Episode::substep`] does
    /// (the episode then ends in a collision). Inside an action only, like `substep`.
    pub fn follow(&mut self, pose: Pose, velocity: Ned) -> Result<Option<Contact>, StepError> {
        if let Status::Ended(r) = self.s.status {
            return Err(StepError::Ended(r));
        }
        let Some(active) = &mut self.s.active else {
            return Err(StepError::Sequence("follow called without begin_action"));
        };
        if !(pose.position.is_finite() && pose.yaw_rad.is_finite() && velocity.is_finite()) {
            return Err(StepError::Sequence("follow called with a pose or velocity that is not finite"));
        }
        active.substeps += 1;
        self.s.substeps += 1;
        let p0 = self.s.vehicle.p();
        let p1 = to_v3(pose.position);
        let mut next = VehicleState::at(pose);
        next.vel = to_v3(velocity).into();
        let contact = self.world.sweep(p0, p1, self.params.radius_m, &self.route.objects);
        Ok(self.arrive(p0, next, contact))
    }

    /// Ends the current action: counts the step and applies the termination rules.
    pub fn end_action(&mut self) -> Result<StepOutcome, StepError> {
        let Some(active) = self.s.active.take() else {
            return Err(StepError::Sequence("end_action called without begin_action"));
        };
        self.s.step += 1;
        let pose = self.pose();
        let moved = {
            let d = self.s.vehicle.p() - active.start;
            (d.x * d.x + d.y * d.y).sqrt()
        };
        self.s.trajectory.push(pose);
        let d = self.distance_to_target();
        self.s.min_target_distance_m = self.s.min_target_distance_m.min(d);
        if moved < STUCK_MOVE_M {
            self.s.stuck_run += 1;
        } else {
            self.s.stuck_run = 0;
        }
        if self.s.status == Status::Running {
            if self.s.stuck_run > STUCK_STEPS {
                self.s.status = Status::Ended(EndReason::Stuck);
            } else if self.s.step >= MAX_EPISODE_STEPS {
                self.s.status = Status::Ended(EndReason::Timeout);
            }
        }
        Ok(self.outcome(moved))
    }

    fn outcome(&self, moved: f32) -> StepOutcome {
        StepOutcome {
            step: self.s.step,
            pose: self.pose(),
            status: self.s.status,
            contact: self.s.contact,
            distance_to_target_m: self.distance_to_target(),
            horizontal_move_m: moved,
        }
    }

    /// Moves the vehicle by `offset` and turns it by `yaw_rad` (at rest), e.g. to collect
    /// expert decisions on perturbed states. Refused when the episode has ended, an
    /// action is active, or the body would overlap the world there.
    pub fn perturb(&mut self, offset: Ned, yaw_rad: f32) -> Result<(), PerturbError> {
        if let Status::Ended(r) = self.s.status {
            return Err(PerturbError::Step(StepError::Ended(r)));
        }
        if self.s.active.is_some() {
            return Err(PerturbError::Step(StepError::Sequence("perturb called while an action is active")));
        }
        let p = self.pose();
        let to = Pose { position: p.position + offset, yaw_rad: aerodpo_core::wrap_angle(p.yaw_rad + yaw_rad) };
        if !to.position.is_finite() || !to.yaw_rad.is_finite() {
            return Err(PerturbError::NotFinite);
        }
        let clearance = self.world.distance(to_v3(to.position), &self.route.objects);
        if clearance < self.params.radius_m {
            return Err(PerturbError::Occupied { clearance_m: clearance });
        }
        self.s.vehicle = VehicleState::at(to);
        Ok(())
    }

    /// The whole state as a plain value.
    pub fn snapshot(&self) -> Snapshot {
        self.s.clone()
    }

    /// Restores a snapshot of this route; the future is then bit-identical to the
    /// one that followed the snapshot. Ring entries not older than it are dropped.
    pub fn restore(&mut self, snap: &Snapshot) -> Result<(), RestoreError> {
        if snap.split != self.route.split || snap.route != self.route.id {
            return Err(RestoreError::OtherRoute {
                snapshot_split: snap.split,
                snapshot_route: snap.route,
                split: self.route.split,
                route: self.route.id,
            });
        }
        self.s.clone_from(snap);
        self.ring.retain(|r| r.snapshot.step < snap.step);
        Ok(())
    }

    /// The snapshot taken before the `k`-th most recent step and its decision
    /// (`k = 0`: the last step). At least 3 are kept.
    pub fn recent(&self, k: usize) -> Option<&RecentStep> {
        self.ring.len().checked_sub(k + 1).and_then(|i| self.ring.get(i))
    }

    /// The metrics of the episode so far.
    pub fn result(&self) -> EpisodeResult {
        let end = match self.s.status {
            Status::Running => None,
            Status::Ended(r) => Some(r),
        };
        let success = end == Some(EndReason::Success);
        let pos = self.pose().position;
        EpisodeResult {
            split: self.route.split,
            route: self.route.id,
            difficulty: self.route.difficulty,
            end,
            steps: self.s.step,
            success,
            oracle_success: self.s.min_target_distance_m <= SUCCESS_RADIUS_M,
            ne_m: (pos - self.route.reference_end()).norm(),
            final_target_distance_m: (pos - self.route.target).norm(),
            path_length_m: self.s.path_length_m,
            reference_length_m: self.route.reference_length_m,
            spl: spl(success, self.route.reference_length_m, self.s.path_length_m),
            contact: self.contact_kind(),
        }
    }

    /// What the body touched, if the episode ended in a collision.
    pub fn contact(&self) -> Option<Contact> {
        self.s.contact
    }

    /// The contact kind, if any (shorthand for plots and reports).
    pub fn contact_kind(&self) -> Option<ContactKind> {
        self.s.contact.map(|c| c.kind)
    }
}

/// NED of a z-up point (re-exported helper for downstream tools).
pub fn ned_of(v: V3) -> Ned {
    to_ned(v)
}

/// z-up of a NED point.
pub fn v3_of(n: Ned) -> V3 {
    to_v3(n)
}
