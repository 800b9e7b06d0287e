//! `aerodpo-hil camera`: the world as the cameras of a real autopilot — the MAVLink SITL
//! hardware-in-the-loop users of PX4 and ArduPilot mean.
//!
//! A real SITL (ArduCopter) flies the dynamics; the runtime (`aerodpo-fly run`) flies it
//! through the bridge as it would a vehicle. This endpoint joins the autopilot's second
//! MAVLink port as the vehicle's camera (component 100) and:
//!
//! * reads the autopilot's pose (LOCAL_POSITION_NED, ATTITUDE) and puts the world's vehicle
//!   there ([`aerodpo_sim::Episode::follow`]): the autopilot's local frame is the route's,
//!   shifted so that the local origin (home, on the ground) is under the route's start;
//!   heights and headings are the same (SITL's home heading is the route's start heading);
//! * renders the front and down views at that pose into loaned iceoryx2 samples, once the
//!   vehicle is up at the route's start height, and after every step;
//! * steps the episode with the policy: the runtime announces each primitive to this
//!   component (`aerodpo-fly run --announce-to 100`; the autopilot routes the COMMAND_LONG
//!   here and the COMMAND_ACK back) and the step ends when the real vehicle has flown it —
//!   at the target and at rest, or after the world's longest action;
//! * judges collisions along the swept path between pose reports, and ends the episode
//!   there: the autopilot is told to LAND (as after every end but a collision-free stop).
//!   A LAND the runtime asks for during the episode is the stop decision.

use crate::sitl::{decision_for, Event, FinalState, Quantiles, Samples, SitlError, SitlRecord, SitlStats};
use aerodpo_bridge::dialect as mav;
use aerodpo_core::{Decision, FrameLayout, Ned, Pose};
use aerodpo_runtime::bridge_sink::ANNOUNCE_COMMAND;
use aerodpo_runtime::IceoryxFramePublisher;
use aerodpo_sim::{Episode, Split, Status};
use mavlink::{MavConnection, MavHeader};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Our component id: `MAV_COMP_ID_CAMERA`.
pub const CAMERA_COMPONENT: u8 = 100;
/// A step is over once the vehicle is this close to the primitive's target, m …
pub const DONE_POS_M: f32 = 0.15;
/// … slower than this, m/s …
pub const DONE_VEL_MPS: f32 = 0.15;
/// … and turned to within this, rad.
pub const DONE_YAW_RAD: f32 = 0.03;
/// The mission starts once the vehicle is this close to the route's start height, m.
pub const START_HEIGHT_TOLERANCE_M: f32 = 0.35;
/// ArduCopter's LAND mode number; GUIDED's.
const APM_LAND: u32 = 9;
const APM_GUIDED: u32 = 4;

/// What the camera endpoint needs.
#[derive(Debug, Clone)]
pub struct CameraConfig {
    /// Route split.
    pub split: Split,
    /// Route index.
    pub route: u32,
    /// The autopilot's second MAVLink port, e.g. `tcpout:127.0.0.1:5762`.
    pub autopilot: String,
    /// Camera view size, px.
    pub view_size: u32,
    /// iceoryx2 camera service.
    pub camera_service: String,
    /// Wall time after which the endpoint gives up.
    pub wall_limit: Duration,
    /// Where to write the episode record (JSON, atomically).
    pub result: Option<PathBuf>,
    /// Print one JSON line per finished step on stdout.
    pub progress: bool,
}

/// The route's start expressed in the autopilot's local frame, and back: a horizontal shift.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameMap {
    /// World position of the autopilot's local origin (north, east; down 0).
    pub offset: Ned,
}

impl FrameMap {
    /// The map that puts the local origin under `start`.
    pub fn for_start(start: Pose) -> FrameMap {
        FrameMap { offset: Ned::new(start.position.north, start.position.east, 0.0) }
    }
    /// Local → world.
    pub fn to_world(&self, p: Ned) -> Ned {
        p + self.offset
    }
    /// World → local.
    pub fn to_local(&self, p: Ned) -> Ned {
        p - self.offset
    }
}

struct Action {
    target: Ned,
    target_yaw_rad: f32,
    params: [f32; 7],
    wall_start: Instant,
    ap_start_ms: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Preflight,
    Await,
    Acting,
    Ended,
}

struct Camera<'a> {
    cfg: &'a CameraConfig,
    ep: Episode,
    map: FrameMap,
    conn: Arc<mavlink::Connection<mav::MavMessage>>,
    header: MavHeader,
    camera: IceoryxFramePublisher,
    phase: Phase,
    action: Option<Action>,
    pose: Option<Pose>,
    velocity: Ned,
    ap_ms: u32,
    mode: u32,
    armed: bool,
    events: Vec<Event>,
    stats: SitlStats,
    step_world_ms: Vec<f64>,
    step_wall_ms: Vec<f64>,
    step_sim_s: Vec<f64>,
    last_step_end: Option<Instant>,
    last_frame: Instant,
    ended_at: Option<Instant>,
}

fn connect(addr: &str, deadline: Instant) -> Result<mavlink::Connection<mav::MavMessage>, String> {
    loop {
        match mavlink::connect::<mav::MavMessage>(addr) {
            Ok(c) => return Ok(c),
            // SITL opens its second port only after the first one has a client.
            Err(e) if Instant::now() < deadline => {
                tracing::debug!("waiting for {addr}: {e}");
                std::thread::sleep(Duration::from_millis(300));
            }
            Err(e) => return Err(format!("{addr}: {e}")),
        }
    }
}

fn reader(
    conn: Arc<mavlink::Connection<mav::MavMessage>>,
    stop: Arc<AtomicBool>,
) -> Receiver<(MavHeader, mav::MavMessage)> {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        while !stop.load(Ordering::Relaxed) {
            match conn.recv() {
                Ok(hm) => {
                    if tx.send(hm).is_err() {
                        return;
                    }
                }
                Err(mavlink::error::MessageReadError::Io(e)) if e.kind() != std::io::ErrorKind::WouldBlock => {
                    tracing::warn!("camera link: {e}");
                    return;
                }
                Err(_) => {}
            }
        }
    });
    rx
}

/// Runs the camera endpoint until the episode is over and the vehicle has landed (or
/// `stop`, or the wall limit). Returns the record (also written to `cfg.result`).
pub fn run_camera(cfg: &CameraConfig, stop: &AtomicBool) -> Result<SitlRecord, SitlError> {
    let ep = crate::sitl::endpoint::open_episode(cfg.split, cfg.route)?;
    let start = Instant::now();
    let deadline = start + cfg.wall_limit;
    let conn =
        Arc::new(connect(&cfg.autopilot, deadline).map_err(|e| SitlError::Camera(format!("autopilot link {e}")))?);
    let layout = FrameLayout::mosaic(cfg.view_size, false).map_err(|e| SitlError::Camera(e.to_string()))?;
    let camera =
        IceoryxFramePublisher::open(&cfg.camera_service, layout).map_err(|e| SitlError::Camera(e.to_string()))?;
    let reader_stop = Arc::new(AtomicBool::new(false));
    let rx = reader(conn.clone(), reader_stop.clone());
    let map = FrameMap::for_start(ep.pose());
    let mut c = Camera {
        cfg,
        ep,
        map,
        conn,
        header: MavHeader { system_id: 1, component_id: CAMERA_COMPONENT, sequence: 0 },
        camera,
        phase: Phase::Preflight,
        action: None,
        pose: None,
        velocity: Ned::ZERO,
        ap_ms: 0,
        mode: 0,
        armed: false,
        events: Vec::new(),
        stats: SitlStats::default(),
        step_world_ms: Vec::new(),
        step_wall_ms: Vec::new(),
        step_sim_s: Vec::new(),
        last_step_end: None,
        last_frame: Instant::now(),
        ended_at: None,
    };
    c.event(format!("camera of the autopilot at {}; local origin at world {:?}", cfg.autopilot, c.map.offset));
    let mut last_hb = Instant::now() - Duration::from_secs(2);
    loop {
        if stop.load(Ordering::Relaxed) || Instant::now() >= deadline {
            if Instant::now() >= deadline {
                c.event("wall-clock limit reached".into());
            }
            break;
        }
        if last_hb.elapsed() >= Duration::from_secs(1) {
            last_hb = Instant::now();
            c.heartbeat();
        }
        match rx.recv_timeout(Duration::from_millis(5)) {
            Ok((h, m)) => c.handle(&h, m),
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => {
                c.event("the autopilot link closed".into());
                break;
            }
        }
        if c.phase == Phase::Await && c.last_frame.elapsed() >= Duration::from_millis(500) {
            c.publish_frame();
        }
        if c.phase == Phase::Ended {
            let since = c.ended_at.get_or_insert_with(Instant::now).elapsed();
            if !c.armed || since > Duration::from_secs(120) {
                break;
            }
        }
    }
    reader_stop.store(true, Ordering::Relaxed);
    c.stats.wall_time_s = start.elapsed().as_secs_f64();
    c.stats.step_world_wall_ms = Quantiles::of(&c.step_world_ms);
    c.stats.step_wall_ms = Quantiles::of(&c.step_wall_ms);
    c.stats.step_sim_s = Quantiles::of(&c.step_sim_s);
    let rec = SitlRecord {
        result: c.ep.result(),
        trajectory: c.ep.trajectory().to_vec(),
        events: c.events.clone(),
        stats: c.stats.clone(),
        final_state: FinalState { armed: c.armed, mode: format!("{}", c.mode), pose: c.ep.pose() },
        touchdown: None,
        samples: Samples {
            step_world_wall_ms: c.step_world_ms.clone(),
            step_wall_ms: c.step_wall_ms.clone(),
            step_sim_s: c.step_sim_s.clone(),
            ..Samples::default()
        },
    };
    if let Some(p) = &cfg.result {
        crate::write_atomic(p, &serde_json::to_vec(&rec).unwrap_or_default())
            .map_err(|source| SitlError::Write { path: p.clone(), source })?;
    }
    Ok(rec)
}

impl Camera<'_> {
    fn event(&mut self, what: String) {
        let t_s = f64::from(self.ap_ms) / 1e3;
        tracing::info!(t_s, step = self.ep.steps(), "{what}");
        self.events.push(Event { t_s, step: self.ep.steps(), what });
    }

    fn send(&self, msg: &mav::MavMessage) {
        let _ = self.conn.send(&self.header, msg);
    }

    fn heartbeat(&mut self) {
        self.send(&mav::MavMessage::HEARTBEAT(mav::HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: mav::MavType::MAV_TYPE_CAMERA,
            autopilot: mav::MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: mav::MavModeFlag::empty(),
            system_status: mav::MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }));
        // Position and attitude on this port, at the rate the sweep needs.
        for id in [32.0f32, 30.0] {
            self.command_to_autopilot(
                mav::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                [id, 40_000.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            );
        }
    }

    fn command_to_autopilot(&self, command: mav::MavCmd, p: [f32; 7]) {
        self.send(&aerodpo_bridge::command_long((1, 1), command, p, 0));
    }

    fn ack(&self, result: mav::MavResult) {
        self.send(&mav::MavMessage::COMMAND_ACK(mav::COMMAND_ACK_DATA { command: ANNOUNCE_COMMAND, result }));
    }

    fn world_pose(&self) -> Option<Pose> {
        self.pose.map(|p| Pose { position: self.map.to_world(p.position), yaw_rad: p.yaw_rad })
    }

    fn handle(&mut self, h: &MavHeader, m: mav::MavMessage) {
        // The autopilot's state from the autopilot (1/1); announcements from anyone (the
        // runtime's, routed here by the autopilot).
        let from_autopilot = h.system_id == 1 && h.component_id == 1;
        if !from_autopilot && !matches!(m, mav::MavMessage::COMMAND_LONG(_)) {
            return;
        }
        match m {
            mav::MavMessage::HEARTBEAT(h) if h.autopilot != mav::MavAutopilot::MAV_AUTOPILOT_INVALID => {
                self.armed = h.base_mode.contains(mav::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                if h.custom_mode != self.mode {
                    self.mode = h.custom_mode;
                    self.event(format!("autopilot mode {}", h.custom_mode));
                    self.on_mode();
                }
            }
            mav::MavMessage::LOCAL_POSITION_NED(p) => {
                self.ap_ms = p.time_boot_ms;
                let yaw = self.pose.map_or(0.0, |q| q.yaw_rad);
                self.pose = Some(Pose { position: Ned::new(p.x, p.y, p.z), yaw_rad: yaw });
                self.velocity = Ned::new(p.vx, p.vy, p.vz);
                self.on_pose();
            }
            mav::MavMessage::ATTITUDE(a) => {
                if let Some(p) = &mut self.pose {
                    p.yaw_rad = aerodpo_core::wrap_angle(a.yaw);
                }
            }
            mav::MavMessage::COMMAND_LONG(c)
                if c.target_component == CAMERA_COMPONENT && c.command == ANNOUNCE_COMMAND =>
            {
                self.on_announce(&c)
            }
            _ => {}
        }
    }

    fn on_mode(&mut self) {
        match self.phase {
            Phase::Await | Phase::Acting if self.mode == APM_LAND => {
                // The runtime's stop decision (or its stall landing).
                if self.phase == Phase::Acting {
                    self.finish_action("interrupted by LAND");
                }
                if self.phase == Phase::Await {
                    if let Ok(None) = self.ep.begin_action(&aerodpo_sim::LAND) {
                        let _ = self.ep.end_action();
                    }
                    self.end_episode();
                }
            }
            Phase::Await | Phase::Acting if self.mode != APM_GUIDED => {
                self.event("the autopilot left GUIDED: the flight is over".into());
                self.phase = Phase::Ended;
            }
            _ => {}
        }
    }

    fn on_pose(&mut self) {
        let Some(w) = self.world_pose() else { return };
        match self.phase {
            Phase::Preflight => {
                let h0 = -self.ep.pose().position.down;
                if self.armed && self.mode == APM_GUIDED && (-w.position.down - h0).abs() < START_HEIGHT_TOLERANCE_M {
                    self.event(format!("mission start at {:?} (route start {:?})", w, self.ep.pose()));
                    self.phase = Phase::Await;
                    self.last_step_end = Some(Instant::now());
                    self.publish_frame();
                }
            }
            Phase::Acting => {
                match self.ep.follow(w, self.velocity) {
                    Ok(Some(contact)) => {
                        self.event(format!("collision with {}", contact.kind.name()));
                        self.finish_action("collision");
                        return;
                    }
                    Ok(None) => {}
                    Err(e) => {
                        self.event(format!("follow: {e}"));
                    }
                }
                let Some(a) = &self.action else { return };
                let done = (w.position - a.target).norm() < DONE_POS_M
                    && self.velocity.norm() < DONE_VEL_MPS
                    && aerodpo_core::wrap_angle(w.yaw_rad - a.target_yaw_rad).abs() < DONE_YAW_RAD;
                let limit_ms = (self.ep.params().max_action_time_s * 1e3) as u32;
                if done {
                    self.finish_action("done");
                } else if self.ap_ms.saturating_sub(a.ap_start_ms) >= limit_ms {
                    self.finish_action("action time limit");
                } else if self.ep.is_done() {
                    self.finish_action("episode ended during the action");
                }
            }
            _ => {}
        }
    }

    fn on_announce(&mut self, c: &mav::COMMAND_LONG_DATA) {
        let params = [c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7];
        if let Some(a) = &self.action {
            if a.params == params {
                return self.ack(mav::MavResult::MAV_RESULT_IN_PROGRESS);
            }
        }
        let Some(w) = self.world_pose() else { return self.ack(mav::MavResult::MAV_RESULT_DENIED) };
        if self.phase != Phase::Await {
            self.event(format!("primitive refused ({:?})", self.phase));
            return self.ack(mav::MavResult::MAV_RESULT_DENIED);
        }
        // The primitive as the runtime computed it from its own pose, in the world's frame.
        let target = self.map.to_world(Ned::new(c.param1, c.param2, c.param3));
        let from = Pose { position: self.map.to_world(Ned::new(c.param5, c.param6, c.param7)), yaw_rad: w.yaw_rad };
        let decision = decision_for(from, target, c.param4).unwrap_or_else(|| {
            self.stats.unmatched_primitives += 1;
            let off = target - from.position;
            let a = aerodpo_core::Action {
                forward_m: off.horizontal_norm(),
                down_m: off.down,
                yaw_rad: aerodpo_core::wrap_angle(c.param4 - from.yaw_rad),
            };
            Decision::from_action(&a, false).ok().filter(|d| !d.is_stop()).unwrap_or(aerodpo_sim::HOVER)
        });
        if self.ep.begin_action(&decision).is_err() {
            return self.ack(mav::MavResult::MAV_RESULT_FAILED);
        }
        // Done when the real vehicle is at the runtime's target (not the world's copy of it).
        self.ack(mav::MavResult::MAV_RESULT_IN_PROGRESS);
        self.action = Some(Action {
            target,
            target_yaw_rad: c.param4,
            params,
            wall_start: Instant::now(),
            ap_start_ms: self.ap_ms,
        });
        self.phase = Phase::Acting;
    }

    fn finish_action(&mut self, why: &str) {
        let Some(a) = self.action.take() else { return };
        let _ = self.ep.end_action();
        self.step_world_ms.push(a.wall_start.elapsed().as_secs_f64() * 1e3);
        if let Some(t) = self.last_step_end.replace(Instant::now()) {
            self.step_wall_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
        self.step_sim_s.push(f64::from(self.ap_ms.saturating_sub(a.ap_start_ms)) / 1e3);
        if self.cfg.progress {
            println!(
                "{}",
                serde_json::json!({ "step": self.ep.steps(), "t_s": f64::from(self.ap_ms) / 1e3, "why": why })
            );
        }
        if self.ep.is_done() {
            self.end_episode();
        } else {
            self.phase = Phase::Await;
            self.publish_frame();
        }
        self.ack(mav::MavResult::MAV_RESULT_ACCEPTED);
    }

    fn end_episode(&mut self) {
        if self.phase == Phase::Ended {
            return;
        }
        self.phase = Phase::Ended;
        match self.ep.status() {
            Status::Ended(r) => self.event(format!("episode over: {r:?}")),
            Status::Running => self.event("episode over before its end".into()),
        }
        if self.mode != APM_LAND {
            // Whatever ended it, the vehicle comes down: LAND.
            self.command_to_autopilot(
                mav::MavCmd::MAV_CMD_DO_SET_MODE,
                [1.0, APM_LAND as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
            );
        }
    }

    fn publish_frame(&mut self) {
        self.last_frame = Instant::now();
        let ep = &self.ep;
        let size = self.cfg.view_size;
        let ns = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
        match self.camera.publish_in_place(ns, |v| ep.render(size, v.rgb, v.depth)) {
            Ok(Ok(_)) => self.stats.frames_sent += 1,
            Ok(Err(e)) => self.event(format!("render failed: {e}")),
            Err(e) => self.event(format!("camera: {e}")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_local_origin_sits_under_the_route_start() {
        let start = Pose { position: Ned::new(-120.0, 35.5, -12.0), yaw_rad: 1.0 };
        let m = FrameMap::for_start(start);
        // Up at the start height over home is the route's start.
        assert_eq!(m.to_world(Ned::new(0.0, 0.0, -12.0)), start.position);
        let p = Ned::new(3.0, -4.0, -7.5);
        assert_eq!(m.to_local(m.to_world(p)), p);
    }
}
