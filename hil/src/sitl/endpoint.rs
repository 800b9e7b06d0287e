//! The endpoint around the [`FlightController`]: the UDP link, the iceoryx2 camera, fault
//! injection, and the pacing of simulated time against the wall clock (real time, N ×, or
//! lockstep with its stall guard). Everything that reads the wall clock lives here.

use super::config::{SitlConfig, Speed};
use super::error::SitlError;
use super::fc::{FcConfig, FlightController, Output, Phase, WallSamples};
use super::record::SitlRecord;
use super::rules::{Mode, COMPONENT_ID, LOCKSTEP_WINDOW_MS, SUBSTEP_MS, SYSTEM_ID};
use crate::faults::Faults;
use aerodpo_bridge::dialect as mav;
use aerodpo_core::FrameLayout;
use aerodpo_runtime::IceoryxFramePublisher;
use aerodpo_sim::{Catalog, Episode, Split};
use mavlink::{Connectable, MavConnection, MavHeader};
use std::net::UdpSocket;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

fn unix_ns() -> u64 {
    // The frame stamp is for latency measurement only; the world never reads it.
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0)
}

/// The episode of route `route` of `split`, at its start.
pub fn open_episode(split: Split, route: u32) -> Result<Episode, SitlError> {
    let catalog = Catalog::new();
    let r = catalog.route(split, route).map_err(|e| SitlError::Route { split, route, what: e.to_string() })?;
    Ok(Episode::new(catalog.world(r.map), r))
}

/// The flight controller's I/O and its wall-clock measurements.
struct Endpoint<'a> {
    cfg: &'a SitlConfig,
    fc: FlightController,
    conn: mavlink::Connection<mav::MavMessage>,
    header: MavHeader,
    camera: IceoryxFramePublisher,
    faults: Faults,
    last_rx_wall: Instant,
    any_rx: bool,
    last_frame_wall: Instant,
    step_end_wall: Option<Instant>,
    action_wall: Option<Instant>,
    sp_prev_wall: Option<Instant>,
    wall: WallSamples,
}

/// Runs one episode behind the endpoint until it has ended and the runtime went quiet
/// (or `stop` is set, or the wall limit passes). Returns the record (also written to
/// `cfg.result`).
pub fn run_sitl(cfg: &SitlConfig, stop: &AtomicBool) -> Result<SitlRecord, SitlError> {
    let ep = open_episode(cfg.split, cfg.route)?;
    let link_err = |source| SitlError::Link { peer: cfg.peer.clone(), source };
    let sock = UdpSocket::bind("127.0.0.1:0").map_err(link_err)?;
    sock.connect(&cfg.peer).map_err(link_err)?;
    sock.set_read_timeout(Some(Duration::from_millis(1))).map_err(link_err)?;
    let conn = mavlink::UdpConfig::from_socket(sock, mavlink::UdpMode::Udpout)
        .and_then(|c| c.connect::<mav::MavMessage>())
        .map_err(link_err)?;
    let layout = FrameLayout::mosaic(cfg.view_size, cfg.depth).map_err(|e| SitlError::Camera(e.to_string()))?;
    let camera =
        IceoryxFramePublisher::open(&cfg.camera_service, layout).map_err(|e| SitlError::Camera(e.to_string()))?;
    let now = Instant::now();
    let mut s = Endpoint {
        cfg,
        fc: FlightController::new(FcConfig::of(cfg), ep),
        conn,
        header: MavHeader { system_id: SYSTEM_ID.into(), component_id: COMPONENT_ID, sequence: 0 },
        camera,
        faults: cfg.faults.clone(),
        last_rx_wall: now,
        any_rx: false,
        last_frame_wall: now,
        step_end_wall: None,
        action_wall: None,
        sp_prev_wall: None,
        wall: WallSamples::default(),
    };
    let start = Instant::now();
    let mut wall_anchor = (Instant::now(), 0u64);
    let mut last_tick_wall = Instant::now();
    // Wall time and simulated time when the lockstep was last released or resumed (1× pacing).
    let mut released_anchor = (Instant::now(), 0u64);
    let mut released = false;
    let mut await_since_wall: Option<Instant> = None;
    let mut ended_at_wall: Option<Instant> = None;
    let mut last_frozen_tx = now - Duration::from_secs(1);
    loop {
        if stop.load(Ordering::Relaxed) || start.elapsed() > cfg.wall_limit {
            if start.elapsed() > cfg.wall_limit {
                s.fc.event("wall-clock limit reached: endpoint stops".into());
            }
            // Whatever stopped us, the vehicle does not stay under external control.
            s.fc.shut_down();
            s.flush();
            break;
        }
        s.receive();
        let phase = s.fc.phase();
        // Done: the episode ended, the autopilot's own flight is over (a failsafe hold has
        // landed, the landing touched down and disarmed) and the runtime has gone quiet.
        if phase == Phase::Ended {
            let quiet = s.last_rx_wall.elapsed() > Duration::from_millis(1500);
            let since = ended_at_wall.get_or_insert_with(Instant::now).elapsed();
            if (!s.fc.autopilot_busy() && quiet && since > Duration::from_millis(300))
                || since > Duration::from_secs(300)
            {
                break;
            }
        }
        // The lockstep's stall guard (wall clock): a silent runtime, or a frame unanswered.
        match (phase, await_since_wall) {
            (Phase::Await, None) => await_since_wall = Some(Instant::now()),
            (Phase::Await, Some(_)) => {}
            _ => await_since_wall = None,
        }
        let silent = s.any_rx && s.last_rx_wall.elapsed() > cfg.lockstep_timeout;
        let unanswered = await_since_wall.is_some_and(|t| t.elapsed() > cfg.lockstep_timeout);
        // Released while waiting for a decision, it stays released until the decision comes
        // (the runtime's heartbeats and setpoints resuming with time are not an answer).
        let release = silent || unanswered || (released && phase == Phase::Await);
        if cfg.speed == Speed::Lockstep && release != released && phase != Phase::Ended {
            released = release;
            released_anchor = (Instant::now(), s.fc.now_ms());
            if release {
                s.fc.stats_mut().lockstep_releases += 1;
                let why = if unanswered { "no decision on the frame" } else { "nothing from the runtime" };
                s.fc.event(format!(
                    "lockstep released: {why} for {:.1} s of wall time; simulated time runs at 1x",
                    cfg.lockstep_timeout.as_secs_f64()
                ));
            } else {
                s.fc.event("lockstep resumed: the runtime answered".into());
            }
        }
        let now_ms = s.fc.now_ms();
        let advance = match cfg.speed {
            Speed::Factor(f) => {
                if phase == Phase::Await && now_ms == 0 {
                    wall_anchor = (Instant::now(), now_ms);
                }
                let target = wall_anchor.1 + (wall_anchor.0.elapsed().as_secs_f64() * f * 1e3) as u64;
                now_ms + SUBSTEP_MS <= target
            }
            Speed::Lockstep => {
                if release {
                    // The runtime is gone or stuck: time runs at 1× while it is in control, so
                    // its timers and the link's act as on a vehicle; once the autopilot took
                    // over (hold, land) only the autopilot's timers are left: 10×.
                    if s.fc.mode() == Mode::External {
                        let (w0, t0) = released_anchor;
                        now_ms + SUBSTEP_MS <= t0 + w0.elapsed().as_millis() as u64
                    } else {
                        released_anchor = (Instant::now(), now_ms);
                        last_tick_wall.elapsed() >= Duration::from_millis(2)
                    }
                } else {
                    match (phase, s.fc.stream_stamp_ms()) {
                        (Phase::Await, _) => false,
                        // The flight is over: let the autopilot's own timers (landing) run.
                        (Phase::Ended, _) => last_tick_wall.elapsed() >= Duration::from_millis(2),
                        // Relative to the bridge's own clock as stamped on its latest
                        // setpoint, not to when it arrived: a runtime whose receive side
                        // lags (a loaded machine) then holds the world back instead of
                        // letting telemetry pile up (and overflow) in its socket.
                        (_, Some(stamp)) => now_ms < stamp + LOCKSTEP_WINDOW_MS,
                        // No stream yet (connecting, ArduPilot's take-off): run at 10×.
                        (_, None) => last_tick_wall.elapsed() >= Duration::from_millis(2),
                    }
                }
            }
        };
        if advance {
            last_tick_wall = Instant::now();
            s.fc.tick();
            s.flush();
        } else if last_frozen_tx.elapsed() >= Duration::from_millis(200) {
            // Frozen time: keep the link alive (same stamps: the bridge's clock does not move).
            last_frozen_tx = Instant::now();
            s.fc.keep_alive();
            s.flush();
        }
        if s.fc.phase() == Phase::Await
            && cfg.speed == Speed::Lockstep
            && s.last_frame_wall.elapsed() >= Duration::from_millis(300)
        {
            // The frame may have been lost (or dropped on purpose): the camera keeps running;
            // so may the answer to the last primitive (a lossy link): the bridge takes the
            // first and ignores the rest.
            s.fc.repeat_frame();
            s.flush();
        }
    }
    s.wall.wall_time_s = start.elapsed().as_secs_f64();
    let rec = s.fc.into_record(s.wall);
    if let Some(p) = &cfg.result {
        crate::write_atomic(p, &serde_json::to_vec(&rec).unwrap_or_default())
            .map_err(|source| SitlError::Write { path: p.clone(), source })?;
    }
    Ok(rec)
}

impl Endpoint<'_> {
    /// Reads everything queued on the link, each message handled (and its outputs carried
    /// out) before the next, so seeded faults draw in the same order on every run.
    fn receive(&mut self) {
        for _ in 0..64 {
            let Ok((_, m)) = self.conn.try_recv() else { return };
            if self.faults.drop_mavlink() {
                self.fc.stats_mut().mavlink_dropped += 1;
                continue;
            }
            self.last_rx_wall = Instant::now();
            self.any_rx = true;
            self.fc.receive(m);
            self.flush();
        }
    }

    /// Carries out what the flight controller did, in order.
    fn flush(&mut self) {
        while let Some(o) = self.fc.next_output() {
            match o {
                Output::Mavlink(m) => self.send(&m),
                Output::Frame => self.publish_frame(),
                Output::MissionStarted => self.step_end_wall = Some(Instant::now()),
                Output::ActionBegan => self.action_wall = Some(Instant::now()),
                Output::ActionFinished { step, t_s, why } => {
                    if let Some(t) = self.action_wall.take() {
                        self.wall.step_world_ms.push(t.elapsed().as_secs_f64() * 1e3);
                    }
                    // Step to step on the wall clock: the decision (runtime) plus the action (world).
                    if let Some(t) = self.step_end_wall.replace(Instant::now()) {
                        self.wall.step_wall_ms.push(t.elapsed().as_secs_f64() * 1e3);
                    }
                    if self.cfg.progress {
                        println!("{}", serde_json::json!({ "step": step, "t_s": t_s, "why": why }));
                    }
                }
                Output::SetpointAccepted => {
                    if let Some(w) = self.sp_prev_wall.replace(Instant::now()) {
                        self.wall.interval_wall_ms.push(w.elapsed().as_secs_f64() * 1e3);
                    }
                }
            }
        }
    }

    fn send(&mut self, msg: &mav::MavMessage) {
        if self.faults.drop_mavlink() {
            self.fc.stats_mut().mavlink_dropped += 1;
            return;
        }
        // A peer not listening yet is normal (udpout before the runtime binds).
        let _ = self.conn.send(&self.header, msg);
    }

    fn publish_frame(&mut self) {
        self.last_frame_wall = Instant::now();
        if self.faults.drop_frame() {
            self.fc.stats_mut().frames_dropped += 1;
            return;
        }
        if let Some(d) = self.faults.frame_delay {
            std::thread::sleep(d);
        }
        let ep = self.fc.episode();
        let size = self.cfg.view_size;
        let r = self.camera.publish_in_place(unix_ns(), |v| ep.render(size, v.rgb, v.depth));
        match r {
            Ok(Ok(_)) => self.fc.stats_mut().frames_sent += 1,
            Ok(Err(e)) => self.fc.event(format!("render failed: {e}")),
            Err(e) => self.fc.event(format!("camera: {e}")),
        }
    }
}
