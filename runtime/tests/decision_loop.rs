//! The decision loop with the real fixture policy and real iceoryx2 frames,
//! against a recording vehicle (a kinematic stand-in for the firmware bridge).

mod common;

use aerodpo_core::{DirectionHint, FrameLayout, MotionPrimitive, Ned, Pose};
use aerodpo_runtime::bench::synthetic_observations;
use aerodpo_runtime::decision_loop::{EndReason, StepOutcome};
use aerodpo_runtime::frames::{IceoryxFramePublisher, IceoryxFrameSource};
use aerodpo_runtime::llama::{DecodeMode, LlamaConfig, LlamaPolicy};
use aerodpo_runtime::policy::{Observation, Policy, PolicyOutput};
use aerodpo_runtime::{run_episode, LoopLimits, Mission, MotionSink, SinkError, VehicleState, VehicleStateSource};
use common::fixture_dir;
use llama_cpp_2::token::LlamaToken;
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
    let bias: Vec<(LlamaToken, f32)> = if b > 0.0 {
        p.action_token_ids()
            .into_iter()
            .filter(|&t| String::from_utf8_lossy(&p.piece(t)).contains("LAND"))
            .map(|t| (t, b))
            .collect()
    } else {
        let vocab = p.model().vocab();
        p.model().tokens(true).filter(|(t, _)| vocab.is_eog(*t)).map(|(t, _)| (t, -b)).collect()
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
    let r = run_episode(&mut p, &mut frames, &v, &v, &m, &limits(), &AtomicBool::new(false)).unwrap();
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
    let r = run_episode(&mut p, &mut frames, &v, &v, &mission(), &limits(), &AtomicBool::new(false)).unwrap();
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
    let r = run_episode(&mut p, &mut frames, &v, &v, &mission(), &l, &AtomicBool::new(false)).unwrap();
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
        let r = run_episode(&mut p, &mut frames, &*v2, &*v2, &mission(), &l, &AtomicBool::new(false));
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
    let r = run_episode(&mut p, &mut frames, &v, &v, &mission(), &l, &AtomicBool::new(false)).unwrap();
    assert_eq!(r.end, EndReason::CameraLost);
    assert_eq!(r.frame_timeouts, 3);
    assert!(r.steps.is_empty());
    assert_eq!(v.events(), vec![Event::Hold; 3]);
    // Invalid limits are refused before anything moves.
    let bad = LoopLimits { max_steps: 0, ..limits() };
    assert!(run_episode(&mut p, &mut frames, &v, &v, &mission(), &bad, &AtomicBool::new(false)).is_err());
    let cancel = AtomicBool::new(true);
    let r = run_episode(&mut p, &mut frames, &v, &v, &mission(), &limits(), &cancel).unwrap();
    assert_eq!(r.end, EndReason::Cancelled);
}
