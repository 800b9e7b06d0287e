//! The decision loop with the real fixture policy and real iceoryx2 frames,
//! against a recording vehicle (a kinematic stand-in for the firmware bridge), on the
//! wall clock and on a manual clock (simulated time: deadlines and frame waits follow
//! it, not the wall clock).

mod common;

use aerodpo_bridge::{Clock, ManualClock, WallClock};
use aerodpo_core::{DirectionHint, FrameLayout, MotionPrimitive, Ned, Pose};
use aerodpo_runtime::bench::synthetic_observations;
use aerodpo_runtime::decision_loop::{EndReason, StepOutcome};
use aerodpo_runtime::frames::{IceoryxFramePublisher, IceoryxFrameSource};
use aerodpo_runtime::llama::{DecodeMode, LlamaConfig, LlamaPolicy};
use aerodpo_runtime::policy::{Observation, Policy, PolicyOutput};
use aerodpo_runtime::{run_episode, LoopLimits, Mission, MotionSink, SinkError, VehicleState, VehicleStateSource};
use common::fixture_dir;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

#[derive(Debug, Clone, PartialEq)]
enum Event {
    Submit(MotionPrimitive),
    Hold,
    Land,
}

/// Executes each primitive instantly (the pose jumps to its target) and records every call.
struct RecordingVehicle {
    pose: Mutex<Pose>,
    events: Mutex<Vec<(Instant, Event)>>,
    clock: Mutex<f64>,
}

impl RecordingVehicle {
    fn new(pose: Pose) -> Self {
        RecordingVehicle { pose: Mutex::new(pose), events: Mutex::new(Vec::new()), clock: Mutex::new(0.0) }
    }
    fn events(&self) -> Vec<Event> {
        self.events.lock().unwrap().iter().map(|(_, e)| e.clone()).collect()
    }
    fn push(&self, e: Event) {
        self.events.lock().unwrap().push((Instant::now(), e));
    }
}

impl MotionSink for RecordingVehicle {
    fn submit(&self, m: &MotionPrimitive) -> Result<(), SinkError> {
        self.push(Event::Submit(*m));
        *self.pose.lock().unwrap() = m.target_pose();
        *self.clock.lock().unwrap() += f64::from(m.translate_time_s());
        Ok(())
    }
    fn hold(&self) -> Result<(), SinkError> {
        self.push(Event::Hold);
        Ok(())
    }
    fn land(&self) -> Result<(), SinkError> {
        self.push(Event::Land);
        Ok(())
    }
    fn wait_settled(&self, _timeout: Duration) -> Result<bool, SinkError> {
        Ok(true)
    }
}

impl VehicleStateSource for RecordingVehicle {
    fn vehicle_state(&self) -> Result<VehicleState, SinkError> {
        Ok(VehicleState { pose: *self.pose.lock().unwrap(), time_s: *self.clock.lock().unwrap() })
    }
}

/// A camera: publishes a new synthetic mosaic every few milliseconds until stopped.
struct Camera {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Camera {
    fn start(service: &str) -> Camera {
        let stop = Arc::new(AtomicBool::new(false));
        let (s, svc) = (stop.clone(), service.to_string());
        let (ready_tx, ready_rx) = mpsc::channel();
        let thread = std::thread::spawn(move || {
            let layout = FrameLayout::mosaic(96, false).unwrap();
            let mut p = IceoryxFramePublisher::open(&svc, layout).unwrap();
            ready_tx.send(()).unwrap();
            let frames = synthetic_observations(77, 8, 96);
            let mut k = 0usize;
            while !s.load(Ordering::Relaxed) {
                let f = &frames[k % frames.len()];
                p.publish(k as u64, None, None, |i| f.rgb[i]).unwrap();
                k += 1;
                std::thread::sleep(Duration::from_millis(3));
            }
        });
        ready_rx.recv().unwrap();
        Camera { stop, thread: Some(thread) }
    }
}

impl Drop for Camera {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn service(tag: &str) -> String {
    let n = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    format!("aerodpo/test/loop-{tag}/{}/{n}", std::process::id())
}

fn policy() -> LlamaPolicy {
    let cfg =
        LlamaConfig { n_threads: Some(1), n_threads_batch: Some(1), mode: DecodeMode::Fast, ..LlamaConfig::default() };
    LlamaPolicy::load(&fixture_dir(), &cfg).unwrap()
}

/// `b > 0`: favour ` LAND` (stop whenever the grammar allows it);
/// `b < 0`: favour end of generation right after the bins (never stop by ` LAND`).
fn bias_land(p: &mut LlamaPolicy, b: f32) {
    let bias: Vec<(i32, f32)> = if b > 0.0 {
        p.action_token_ids()
            .into_iter()
            .filter(|&t| String::from_utf8_lossy(&p.piece(t)).contains("LAND"))
            .map(|t| (t, b))
            .collect()
    } else {
        let model = p.model();
        model.tokens(true).filter(|(t, _)| model.is_eog(*t)).map(|(t, _)| (t, -b)).collect()
    };
    assert!(!bias.is_empty());
    p.set_logit_bias(&bias).unwrap();
}

fn mission() -> Mission {
    Mission { target: Ned::new(60.0, 40.0, -10.0), description: "a red water tower on a flat roof".into() }
}

fn limits() -> LoopLimits {
    LoopLimits {
        decision_timeout: Duration::from_secs(30),
        frame_timeout: Duration::from_secs(5),
        max_steps: 6,
        ..LoopLimits::default()
    }
}

#[test]
fn flies_steps_with_hints_from_the_target_bearing() {
    let svc = service("fly");
    let mut frames = IceoryxFrameSource::open(&svc, Some(FrameLayout::mosaic(96, false).unwrap())).unwrap();
    let _cam = Camera::start(&svc);
    let mut p = policy();
    bias_land(&mut p, -1000.0); // never stop: fly every step
    let start = Pose { position: Ned::new(0.0, 0.0, -5.0), yaw_rad: 0.3 };
    let v = RecordingVehicle::new(start);
    let m = mission();
    let r =
        run_episode(&mut p, &mut frames, &v, &v, &m, &limits(), &WallClock::new(), &AtomicBool::new(false)).unwrap();
    assert_eq!(r.end, EndReason::StepLimit);
    assert_eq!(r.steps.len(), 6);
    let submits: Vec<MotionPrimitive> =
        v.events().into_iter().filter_map(|e| if let Event::Submit(m) = e { Some(m) } else { None }).collect();
    let mut moved = 0;
    for (i, s) in r.steps.iter().enumerate() {
        assert_eq!(s.step as usize, i);
        let want = DirectionHint::from_offset(m.target - s.state.pose.position, s.state.pose.yaw_rad).unwrap();
        assert_eq!(s.hint, want, "step {i}: the hint is the fuzzy direction of the target's body-frame bearing");
        let d = s.decision.expect("a decision");
        assert!(!d.is_stop());
        match s.outcome {
            StepOutcome::Moved { settled } => {
                assert!(settled);
                // The primitive is the contract's motion from the pose at decision time.
                assert_eq!(submits[moved], MotionPrimitive::new(s.state.pose, &d.action()));
                moved += 1;
            }
            StepOutcome::LimitRejected => {}
            other => panic!("step {i}: unexpected {other:?}"),
        }
    }
    assert_eq!(moved, submits.len());
    assert!(moved > 0);
    // The camera is faster than the policy: stale frames were dropped, fresh ones used.
    assert!(r.frames.delivered >= 6);
    let seqs: Vec<u64> = r.steps.iter().filter_map(|s| s.frame_seq).collect();
    assert!(seqs.windows(2).all(|w| w[1] > w[0]), "{seqs:?}");
    // The final hold at the step limit.
    assert_eq!(v.events().last(), Some(&Event::Hold));
}

#[test]
fn a_stop_decision_lands() {
    let svc = service("land");
    let mut frames = IceoryxFrameSource::open(&svc, None).unwrap();
    let _cam = Camera::start(&svc);
    let mut p = policy();
    bias_land(&mut p, 1000.0); // LAND whenever the grammar allows it
    let v = RecordingVehicle::new(Pose::default());
    let r = run_episode(&mut p, &mut frames, &v, &v, &mission(), &limits(), &WallClock::new(), &AtomicBool::new(false))
        .unwrap();
    assert_eq!(r.end, EndReason::Landed);
    assert_eq!(r.steps.len(), 1);
    assert!(r.steps[0].decision.unwrap().land);
    assert_eq!(v.events(), vec![Event::Land]);
}

#[test]
fn a_late_decision_holds_and_is_dropped() {
    let svc = service("late");
    let mut frames = IceoryxFrameSource::open(&svc, None).unwrap();
    let _cam = Camera::start(&svc);
    let mut p = policy();
    bias_land(&mut p, -1000.0);
    let v = RecordingVehicle::new(Pose::default());
    // No real decision takes under a nanosecond.
    let l = LoopLimits { decision_timeout: Duration::from_nanos(1), max_steps: 3, ..limits() };
    let r =
        run_episode(&mut p, &mut frames, &v, &v, &mission(), &l, &WallClock::new(), &AtomicBool::new(false)).unwrap();
    assert_eq!(r.end, EndReason::StepLimit);
    assert!(r.steps.iter().all(|s| s.outcome == StepOutcome::DeadlineMissed && s.decision.is_some()));
    let ev = v.events();
    assert!(ev.iter().all(|e| *e == Event::Hold), "{ev:?}");
    assert_eq!(ev.len(), 4, "one hold per late step, one at the step limit: {ev:?}");
}

/// A policy that waits for a go-ahead before deciding (wraps the real one).
struct Gated {
    inner: LlamaPolicy,
    gate: mpsc::Receiver<()>,
}

impl Policy for Gated {
    type Error = aerodpo_runtime::DecideError;
    fn decide(&mut self, obs: &Observation<'_>) -> Result<PolicyOutput, Self::Error> {
        let _ = self.gate.recv_timeout(Duration::from_secs(20));
        self.inner.decide(obs)
    }
}

#[test]
fn the_hold_comes_at_the_deadline_while_inference_still_runs() {
    let svc = service("gate");
    let _cam = Camera::start(&svc);
    let mut inner = policy();
    bias_land(&mut inner, -1000.0);
    let (go, gate) = mpsc::channel();
    let mut p = Gated { inner, gate };
    let v = Arc::new(RecordingVehicle::new(Pose::default()));
    let l = LoopLimits { decision_timeout: Duration::from_millis(50), max_steps: 1, ..limits() };
    let v2 = v.clone();
    let runner = std::thread::spawn(move || {
        // iceoryx2 ports stay on the thread that opened them.
        let mut frames = IceoryxFrameSource::open(&svc, None).unwrap();
        let r =
            run_episode(&mut p, &mut frames, &*v2, &*v2, &mission(), &l, &WallClock::new(), &AtomicBool::new(false));
        r.unwrap()
    });
    // The decision is blocked; the watchdog must hold on its own.
    let t0 = Instant::now();
    while !v.events().contains(&Event::Hold) {
        assert!(t0.elapsed() < Duration::from_secs(10), "no hold while the decision was stuck");
        std::thread::sleep(Duration::from_millis(5));
    }
    go.send(()).unwrap();
    let r = runner.join().unwrap();
    assert_eq!(r.steps[0].outcome, StepOutcome::DeadlineMissed);
    assert!(r.steps[0].decision_ms >= 50.0);
    // Hold at the deadline, the late decision dropped, hold at the step limit.
    assert_eq!(v.events(), vec![Event::Hold, Event::Hold]);
}

#[test]
fn no_camera_means_hold_then_stop() {
    let mut frames = IceoryxFrameSource::open(&service("dark"), None).unwrap();
    let mut p = policy();
    let v = RecordingVehicle::new(Pose::default());
    let l = LoopLimits { frame_timeout: Duration::from_millis(20), max_missed_frames: 3, ..limits() };
    let r =
        run_episode(&mut p, &mut frames, &v, &v, &mission(), &l, &WallClock::new(), &AtomicBool::new(false)).unwrap();
    assert_eq!(r.end, EndReason::CameraLost);
    assert_eq!(r.frame_timeouts, 3);
    assert!(r.steps.is_empty());
    assert_eq!(v.events(), vec![Event::Hold; 3]);
    // Invalid limits are refused before anything moves.
    let bad = LoopLimits { max_steps: 0, ..limits() };
    assert!(
        run_episode(&mut p, &mut frames, &v, &v, &mission(), &bad, &WallClock::new(), &AtomicBool::new(false)).is_err()
    );
    let cancel = AtomicBool::new(true);
    let r = run_episode(&mut p, &mut frames, &v, &v, &mission(), &limits(), &WallClock::new(), &cancel).unwrap();
    assert_eq!(r.end, EndReason::Cancelled);
}

/// A policy that takes `think[i]` of the loop's (manual) clock for decision `i`: the clock
/// moves while it decides, as simulated time does while a real policy runs.
struct Thinks {
    inner: LlamaPolicy,
    clock: Arc<ManualClock>,
    think: Vec<Duration>,
    n: usize,
}

impl Policy for Thinks {
    type Error = aerodpo_runtime::DecideError;
    fn decide(&mut self, obs: &Observation<'_>) -> Result<PolicyOutput, Self::Error> {
        let out = self.inner.decide(obs);
        self.clock.advance(self.think[self.n.min(self.think.len() - 1)]);
        self.n += 1;
        out
    }
}

fn holds_and_lands(ev: &[Event]) -> (usize, usize) {
    (ev.iter().filter(|e| **e == Event::Hold).count(), ev.iter().filter(|e| **e == Event::Land).count())
}

#[test]
fn deadlines_are_measured_on_the_loop_clock_not_the_wall_clock() {
    let svc = service("sim-deadline");
    let mut frames = IceoryxFrameSource::open(&svc, None).unwrap();
    let _cam = Camera::start(&svc);
    let mut inner = policy();
    bias_land(&mut inner, -1000.0);
    let clock = Arc::new(ManualClock::new());
    let ms = Duration::from_millis;
    // On time, late, on time, stuck past the stall landing.
    let mut p = Thinks { inner, clock: clock.clone(), think: vec![ms(400), ms(1500), ms(200), ms(10_000)], n: 0 };
    let v = RecordingVehicle::new(Pose { position: Ned::new(0.0, 0.0, -20.0), yaw_rad: 0.0 });
    let l = LoopLimits {
        decision_timeout: Duration::from_secs(1),
        stall_land_timeout: Some(Duration::from_secs(3)),
        max_steps: 10,
        ..limits()
    };
    let r = run_episode(&mut p, &mut frames, &v, &v, &mission(), &l, &*clock, &AtomicBool::new(false)).unwrap();
    assert_eq!(r.clock, "manual");
    assert_eq!(r.end, EndReason::PolicyStalled);
    let outcomes: Vec<StepOutcome> = r.steps.iter().map(|s| s.outcome).collect();
    assert!(matches!(outcomes[0], StepOutcome::Moved { .. } | StepOutcome::LimitRejected), "{outcomes:?}");
    assert_eq!(outcomes[1], StepOutcome::DeadlineMissed);
    assert!(matches!(outcomes[2], StepOutcome::Moved { .. } | StepOutcome::LimitRejected), "{outcomes:?}");
    assert_eq!(outcomes[3], StepOutcome::StalledLanded);
    assert_eq!(outcomes.len(), 4);
    // Exactly the clock time the policy took, whatever the wall clock did.
    let clock_ms: Vec<f64> = r.steps.iter().map(|s| s.decision_clock_ms).collect();
    assert_eq!(clock_ms, vec![400.0, 1500.0, 200.0, 10_000.0]);
    // The late decision was dropped (one hold); the stuck one held and landed once each.
    let ev = v.events();
    let submits = ev.iter().filter(|e| matches!(e, Event::Submit(_))).count();
    assert_eq!(submits, outcomes.iter().filter(|o| matches!(o, StepOutcome::Moved { .. })).count());
    let limit_holds = outcomes.iter().filter(|o| **o == StepOutcome::LimitRejected).count();
    assert_eq!(holds_and_lands(&ev), (2 + limit_holds, 1), "{ev:?}");
    assert_eq!(ev.last(), Some(&Event::Land));
    // Whoever held (the watchdog, or the loop when the decision returned first), it was at
    // the clock time the late decision reached.
    for s in &r.steps[1..=1] {
        assert!(s.held_at_s.is_none_or(|t| t == 0.4 + 1.5), "{:?}", s.held_at_s);
    }
}

/// A policy that tells when it starts deciding and then waits for a go-ahead.
struct Announced {
    inner: LlamaPolicy,
    started: mpsc::Sender<()>,
    gate: mpsc::Receiver<()>,
}

impl Policy for Announced {
    type Error = aerodpo_runtime::DecideError;
    fn decide(&mut self, obs: &Observation<'_>) -> Result<PolicyOutput, Self::Error> {
        let _ = self.started.send(());
        let _ = self.gate.recv_timeout(Duration::from_secs(30));
        self.inner.decide(obs)
    }
}

fn wait_for(v: &RecordingVehicle, e: &Event) {
    let t0 = Instant::now();
    while !v.events().contains(e) {
        // A bound for a broken build only, not a speed requirement.
        assert!(t0.elapsed() < Duration::from_secs(20), "no {e:?}: {:?}", v.events());
        std::thread::sleep(Duration::from_millis(2));
    }
}

#[test]
fn a_stuck_decision_holds_then_lands_on_the_loop_clock_while_inference_runs() {
    let svc = service("sim-stall");
    let _cam = Camera::start(&svc);
    let mut inner = policy();
    bias_land(&mut inner, -1000.0);
    let (started_tx, started) = mpsc::channel();
    let (go, gate) = mpsc::channel();
    let mut p = Announced { inner, started: started_tx, gate };
    let clock = Arc::new(ManualClock::new());
    let v = Arc::new(RecordingVehicle::new(Pose::default()));
    let l = LoopLimits {
        decision_timeout: Duration::from_secs(1),
        stall_land_timeout: Some(Duration::from_secs(3)),
        max_steps: 3,
        ..limits()
    };
    let (v2, c2) = (v.clone(), clock.clone());
    let runner = std::thread::spawn(move || {
        let mut frames = IceoryxFrameSource::open(&svc, None).unwrap();
        run_episode(&mut p, &mut frames, &*v2, &*v2, &mission(), &l, &*c2, &AtomicBool::new(false)).unwrap()
    });
    started.recv_timeout(Duration::from_secs(20)).expect("the decision started");
    // The loop's clock stands still (lockstep: the simulator waits for the decision): wall
    // time passing must not fire a deadline of the loop's clock.
    std::thread::sleep(Duration::from_millis(150));
    assert!(v.events().is_empty(), "held on the wall clock: {:?}", v.events());
    clock.set(Duration::from_millis(1200));
    wait_for(&v, &Event::Hold);
    // 1.2 s < 1 s + 3 s: holding, not landing.
    assert_eq!(holds_and_lands(&v.events()), (1, 0));
    clock.set(Duration::from_millis(4500));
    wait_for(&v, &Event::Land);
    go.send(()).unwrap();
    let r = runner.join().unwrap();
    assert_eq!(r.end, EndReason::PolicyStalled);
    assert_eq!(r.steps.len(), 1);
    let s = &r.steps[0];
    assert_eq!(s.outcome, StepOutcome::StalledLanded);
    assert_eq!(s.decision_started_s, 0.0);
    assert_eq!((s.held_at_s, s.landed_at_s), (Some(1.2), Some(4.5)));
    assert_eq!(s.decision_clock_ms, 4500.0);
    assert_eq!(v.events(), vec![Event::Hold, Event::Land]);
}

#[test]
fn frame_waits_run_on_the_loop_clock() {
    let svc = service("sim-dark");
    let clock = Arc::new(ManualClock::new());
    let v = Arc::new(RecordingVehicle::new(Pose::default()));
    let l = LoopLimits { frame_timeout: Duration::from_secs(1), max_missed_frames: 3, ..limits() };
    let (v2, c2) = (v.clone(), clock.clone());
    let done = Arc::new(AtomicBool::new(false));
    let d2 = done.clone();
    let runner = std::thread::spawn(move || {
        let mut frames = IceoryxFrameSource::open(&svc, None).unwrap();
        let mut p = policy();
        let r = run_episode(&mut p, &mut frames, &*v2, &*v2, &mission(), &l, &*c2, &AtomicBool::new(false));
        d2.store(true, Ordering::Release);
        r.unwrap()
    });
    // A frozen clock never times a frame wait out, however long the wall clock runs.
    std::thread::sleep(Duration::from_millis(150));
    assert!(v.events().is_empty(), "{:?}", v.events());
    // 100 ms of loop time per step: three waits of 1 s each.
    let t0 = Instant::now();
    while !done.load(Ordering::Acquire) {
        assert!(t0.elapsed() < Duration::from_secs(30), "the loop did not end");
        clock.advance(Duration::from_millis(100));
        std::thread::sleep(Duration::from_millis(2));
    }
    let r = runner.join().unwrap();
    assert_eq!(r.end, EndReason::CameraLost);
    assert_eq!(r.frame_timeouts, 3);
    assert!(clock.now() >= Duration::from_secs(3), "{:?}", clock.now());
    assert_eq!(v.events(), vec![Event::Hold; 3]);
}

/// A vehicle that refuses the `ok`-th and later primitives (it disarmed: a collision, a failsafe).
struct Disarms {
    inner: RecordingVehicle,
    ok: usize,
    n: Mutex<usize>,
}

impl MotionSink for Disarms {
    fn submit(&self, m: &MotionPrimitive) -> Result<(), SinkError> {
        let mut n = self.n.lock().unwrap();
        *n += 1;
        if *n > self.ok {
            return Err(SinkError("vehicle disarmed (vehicle says: Collision with ground: disarming)".into()));
        }
        self.inner.submit(m)
    }
    fn hold(&self) -> Result<(), SinkError> {
        self.inner.hold()
    }
    fn land(&self) -> Result<(), SinkError> {
        self.inner.land()
    }
    fn wait_settled(&self, t: Duration) -> Result<bool, SinkError> {
        self.inner.wait_settled(t)
    }
}

impl VehicleStateSource for Disarms {
    fn vehicle_state(&self) -> Result<VehicleState, SinkError> {
        self.inner.vehicle_state()
    }
}

#[test]
fn a_vehicle_that_ends_the_mission_ends_the_loop_with_every_step_kept() {
    let svc = service("disarm");
    let mut frames = IceoryxFrameSource::open(&svc, None).unwrap();
    let _cam = Camera::start(&svc);
    let mut p = policy();
    bias_land(&mut p, -1000.0);
    let v = Disarms {
        inner: RecordingVehicle::new(Pose { position: Ned::new(0.0, 0.0, -20.0), yaw_rad: 0.0 }),
        ok: 2,
        n: Mutex::new(0),
    };
    let l = LoopLimits { max_steps: 20, max_altitude_m: 1e4, geofence_radius_m: 1e5, ..limits() };
    let r =
        run_episode(&mut p, &mut frames, &v, &v, &mission(), &l, &WallClock::new(), &AtomicBool::new(false)).unwrap();
    assert_eq!(r.end, EndReason::VehicleEnded);
    assert!(r.vehicle_error.as_deref().unwrap().contains("disarmed"), "{:?}", r.vehicle_error);
    let moved = r.steps.iter().filter(|s| matches!(s.outcome, StepOutcome::Moved { .. })).count();
    assert_eq!(moved, 2, "{:?}", r.steps.iter().map(|s| s.outcome).collect::<Vec<_>>());
}

/// A vehicle whose link is lost (its simulator died: the simulated clock stands still).
struct Lost(RecordingVehicle);

impl MotionSink for Lost {
    fn submit(&self, m: &MotionPrimitive) -> Result<(), SinkError> {
        self.0.submit(m)
    }
    fn hold(&self) -> Result<(), SinkError> {
        self.0.hold()
    }
    fn land(&self) -> Result<(), SinkError> {
        self.0.land()
    }
    fn wait_settled(&self, t: Duration) -> Result<bool, SinkError> {
        self.0.wait_settled(t)
    }
}

impl VehicleStateSource for Lost {
    fn vehicle_state(&self) -> Result<VehicleState, SinkError> {
        self.0.vehicle_state()
    }
    fn link_lost(&self) -> Option<String> {
        Some("flight controller heartbeat lost".into())
    }
}

#[test]
fn a_lost_link_ends_a_frame_wait_on_a_frozen_clock() {
    let mut frames = IceoryxFrameSource::open(&service("lost"), None).unwrap();
    let mut p = policy();
    let v = Lost(RecordingVehicle::new(Pose::default()));
    // The clock never moves: without the link check this wait would never end.
    let clock = ManualClock::new();
    let r = run_episode(&mut p, &mut frames, &v, &v, &mission(), &limits(), &clock, &AtomicBool::new(false)).unwrap();
    assert_eq!(r.end, EndReason::VehicleEnded);
    assert!(r.vehicle_error.as_deref().unwrap().contains("heartbeat lost"), "{:?}", r.vehicle_error);
    assert_eq!(r.frame_timeouts, 0);
}
