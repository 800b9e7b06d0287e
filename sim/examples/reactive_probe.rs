use aerodpo_core::{wrap_angle, Action, Decision, DirectionHint};
use aerodpo_sim::geometry::{to_v3, V3};
use aerodpo_sim::metrics::evaluate_parallel;
use aerodpo_sim::pilot::LAND;
use aerodpo_sim::{Catalog, Episode, Pilot, Split};

struct Reactive {
    hint_only: bool,
    climb_first: bool,
}

const R: f32 = 0.9;

impl Pilot for Reactive {
    fn name(&self) -> &str {
        "reactive"
    }
    fn decide(&mut self, ep: &Episode) -> anyhow::Result<Decision> {
        if ep.distance_to_target() <= 8.0 {
            return Ok(LAND);
        }
        let pose = ep.pose();
        let p = to_v3(pose.position);
        let goal = to_v3(ep.route().reference_end());
        let off = goal - p;
        let dh = (off.x * off.x + off.y * off.y).sqrt();
        let b = if self.hint_only {
            match ep.hint() {
                DirectionHint::StraightAhead | DirectionHint::Here => 0.0,
                DirectionHint::ForwardRight => 0.6,
                DirectionHint::ForwardLeft => -0.6,
                DirectionHint::Right | DirectionHint::RightRear => 1.1,
                DirectionHint::Left | DirectionHint::LeftRear => -1.1,
            }
        } else {
            wrap_angle(off.y.atan2(off.x) - pose.yaw_rad)
        };
        let w = ep.world();
        let objs = ep.objects();
        let blocked = |from: V3, to: V3| w.sweep(from, to, R, objs).is_some();
        let exact = wrap_angle(off.y.atan2(off.x) - pose.yaw_rad);
        let hint_turn = match ep.hint() {
            DirectionHint::StraightAhead | DirectionHint::Here => 0.0,
            DirectionHint::ForwardRight => 0.3,
            DirectionHint::ForwardLeft => -0.3,
            DirectionHint::Right | DirectionHint::RightRear => 1.1,
            DirectionHint::Left | DirectionHint::LeftRear => -1.1,
        };
        if self.hint_only && hint_turn != 0.0 && dh > 3.0 {
            let a = Action { forward_m: 0.0, down_m: 0.0, yaw_rad: hint_turn };
            return Ok(Decision::from_action(&a, false)?);
        }
        let b = if self.hint_only { exact } else { b };
        if b.abs() >= 0.25 && dh > 3.0 {
            let a = Action { forward_m: 0.0, down_m: 0.0, yaw_rad: b.clamp(-1.1, 1.1) };
            return Ok(Decision::from_action(&a, false)?);
        }
        let want_dz_up = if dh < 40.0 { off.z } else { 0.0 }; // z up
        let mut best: Option<(f32, Action)> = None;
        let yaws = [0.0f32, -0.1, 0.1, -0.2, 0.2];
        for &dy in &yaws {
                        let ya = (b + dy).clamp(-0.24, 0.24);
            let h = pose.yaw_rad + ya;
            for &f in &[5.0f32, 3.5, 2.0, 1.0] {
                for &up in &[want_dz_up.clamp(-5.0, 5.0) * (f / 5.0).max(0.4), 0.0, 2.5, 5.0] {
                    let up = up.clamp(-5.0, 5.0);
                    let end = p + V3::new(f * h.cos(), f * h.sin(), up);
                    if blocked(p, end) {
                        continue;
                    }
                    let c = w.clearance(end, 5.0);
                    let prog = (goal - p).length() - (goal - end).length();
                    let fwd_prog = f * ya.cos();
                    let _ = fwd_prog; let score = prog
                        - 2.0 * (3.0 - c).max(0.0).powi(2)
                        - 0.15 * up.max(0.0) * if self.climb_first { 0.2 } else { 1.0 }
                        - 0.5 * dy.abs();
                    if best.as_ref().is_none_or(|(s, _)| score > *s) {
                        best = Some((score, Action { forward_m: f, down_m: -up, yaw_rad: ya }));
                    }
                }
            }
        }
        if let Some((s, a)) = best {
            if s > 0.3 {
                return Ok(Decision::from_action(&a, false)?);
            }
        }
        // Blocked ahead: climb if clear, else turn.
        let up = p + V3::new(0.0, 0.0, 5.0);
        if !blocked(p, up) && p.z < 110.0 {
            return Ok(Decision::from_action(&Action { forward_m: 0.0, down_m: -5.0, yaw_rad: 0.0 }, false)?);
        }
        Ok(Decision::from_action(&Action { forward_m: 0.0, down_m: 0.0, yaw_rad: 0.6 }, false)?)
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let hint_only = args.iter().any(|a| a == "--hint");
    let climb_first = args.iter().any(|a| a == "--climb");
    let n: u32 = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(100);
    let cat = Catalog::new();
    if args.iter().any(|a| a == "--stats") { return stats(&cat, n); }
    for split in [Split::Seen, Split::UnseenMap] {
        let (rep, _) = evaluate_parallel(&cat, split, n, || Reactive { hint_only, climb_first }, |_, _| {})?;
        println!("{split}: {}", rep.summary_line());
        println!("{}", serde_json::to_string(&(&rep.ncf_breakdown, &rep.collision_breakdown))?);
    }
    Ok(())
}

#[allow(dead_code)]
pub fn stats(cat: &Catalog, n: u32) -> anyhow::Result<()> {
    let mut counts = std::collections::BTreeMap::<&str, u32>::new();
    let mut alt = Vec::new();
    for i in 0..n {
        let route = cat.route(Split::Seen, i)?;
        let mut ep = Episode::new(cat.world(route.map), route);
        let mut p = Reactive { hint_only: true, climb_first: false };
        while !ep.is_done() {
            let d = p.decide(&ep)?;
            let a = d.action();
            let k = if d.is_stop() { "stop" } else if a.yaw_rad.abs() >= 0.25 { "turn" } else if a.down_m < -0.5 && a.forward_m < 0.5 { "climb" } else if a.down_m < -0.5 { "fwd+climb" } else if a.down_m > 0.5 { "fwd+descend" } else { "fwd" };
            *counts.entry(k).or_default() += 1;
            alt.push(-ep.pose().position.down);
            ep.step(&d);
        }
    }
    alt.sort_by(|a, b| a.partial_cmp(b).unwrap());
    println!("{counts:?} alt median {} p90 {} max {}", alt[alt.len() / 2], alt[alt.len() * 9 / 10], alt[alt.len() - 1]);
    Ok(())
}
