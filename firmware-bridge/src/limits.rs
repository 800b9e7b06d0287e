//! Safety limits that clamp every setpoint: speeds, yaw rate, an altitude band and a
//! geofence.
//!
//! The fence and the altitude band form one convex region. Position setpoints are first
//! rate-limited (each step at most `max speed × dt` from the previous one) and then
//! projected into the region; because projection onto a convex set never lengthens a step
//! from a point already inside, both guarantees hold at once. Velocity setpoints are
//! scaled so that flying them for the autopilot's keep-alive horizon (what it would do if
//! our stream died right now) stays inside the region.

use aerodpo_core::{wrap_angle, Ned, Pose};
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// Tolerance of the containment checks, m (covers f32 rounding of the projection).
pub const FENCE_EPS_M: f32 = 1e-3;

/// The horizontal geofence, in the local NED frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Geofence {
    /// A vertical cylinder around a centre.
    Cylinder {
        /// Centre, north, m.
        center_north_m: f32,
        /// Centre, east, m.
        center_east_m: f32,
        /// Radius, m (> 0).
        radius_m: f32,
    },
    /// An axis-aligned box.
    Box {
        /// Southern edge, m.
        min_north_m: f32,
        /// Northern edge, m.
        max_north_m: f32,
        /// Western edge, m.
        min_east_m: f32,
        /// Eastern edge, m.
        max_east_m: f32,
    },
}

/// The configured limits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Limits {
    /// Horizontal speed limit, m/s.
    pub max_horizontal_speed_mps: f32,
    /// Vertical speed limit, m/s.
    pub max_vertical_speed_mps: f32,
    /// Yaw-rate limit, rad/s.
    pub max_yaw_rate_rps: f32,
    /// Lowest altitude above the local origin a setpoint may ask for, m.
    pub min_altitude_m: f32,
    /// Highest altitude above the local origin a setpoint may ask for, m.
    pub max_altitude_m: f32,
    /// The horizontal fence.
    pub geofence: Geofence,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_horizontal_speed_mps: 2.0,
            max_vertical_speed_mps: 1.0,
            max_yaw_rate_rps: 0.8,
            min_altitude_m: 1.0,
            max_altitude_m: 60.0,
            geofence: Geofence::Cylinder { center_north_m: 0.0, center_east_m: 0.0, radius_m: 200.0 },
        }
    }
}

/// Why a [`Limits`] value cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LimitsError {
    /// A limit is NaN, infinite, zero or negative where it must be positive.
    #[error("limit `{name}` must be a finite positive number, got {value}")]
    NotPositive {
        /// The field.
        name: &'static str,
        /// Its value.
        value: f32,
    },
    /// `min_altitude_m` is negative, not finite, or not below `max_altitude_m`.
    #[error("altitude band [{min}, {max}] m is empty or invalid (need 0 <= min < max, finite)")]
    AltitudeBand {
        /// `min_altitude_m`.
        min: f32,
        /// `max_altitude_m`.
        max: f32,
    },
    /// The geofence has a non-finite coordinate or an empty area.
    #[error("geofence {0:?} is empty or not finite")]
    Geofence(Geofence),
}

impl Geofence {
    fn validate(&self) -> Result<(), LimitsError> {
        let ok = match *self {
            Geofence::Cylinder { center_north_m, center_east_m, radius_m } => {
                center_north_m.is_finite() && center_east_m.is_finite() && radius_m.is_finite() && radius_m > 0.0
            }
            Geofence::Box { min_north_m, max_north_m, min_east_m, max_east_m } => {
                [min_north_m, max_north_m, min_east_m, max_east_m].iter().all(|v| v.is_finite())
                    && min_north_m < max_north_m
                    && min_east_m < max_east_m
            }
        };
        if ok {
            Ok(())
        } else {
            Err(LimitsError::Geofence(*self))
        }
    }

    /// True when the horizontal point is inside (within [`FENCE_EPS_M`]).
    pub fn contains(&self, north: f32, east: f32) -> bool {
        match *self {
            Geofence::Cylinder { center_north_m, center_east_m, radius_m } => {
                let (dn, de) = (north - center_north_m, east - center_east_m);
                (dn * dn + de * de).sqrt() <= radius_m + FENCE_EPS_M
            }
            Geofence::Box { min_north_m, max_north_m, min_east_m, max_east_m } => {
                north >= min_north_m - FENCE_EPS_M
                    && north <= max_north_m + FENCE_EPS_M
                    && east >= min_east_m - FENCE_EPS_M
                    && east <= max_east_m + FENCE_EPS_M
            }
        }
    }

    /// The nearest horizontal point inside the fence.
    pub fn project(&self, north: f32, east: f32) -> (f32, f32) {
        match *self {
            Geofence::Cylinder { center_north_m, center_east_m, radius_m } => {
                let (dn, de) = (north - center_north_m, east - center_east_m);
                let r = (dn * dn + de * de).sqrt();
                if r <= radius_m {
                    (north, east)
                } else {
                    // Slightly inside so that f32 rounding never leaves the point outside.
                    let s = (radius_m * (1.0 - 1e-6)) / r;
                    (center_north_m + dn * s, center_east_m + de * s)
                }
            }
            Geofence::Box { min_north_m, max_north_m, min_east_m, max_east_m } => {
                (north.clamp(min_north_m, max_north_m), east.clamp(min_east_m, max_east_m))
            }
        }
    }

    /// Largest `s` in [0, 1] such that `(n, e) + s·(dn, de)` is inside; `(n, e)` must be inside.
    fn ray_fraction(&self, n: f32, e: f32, dn: f32, de: f32) -> f32 {
        match *self {
            Geofence::Cylinder { center_north_m, center_east_m, radius_m } => {
                let (pn, pe) = (n - center_north_m, e - center_east_m);
                let a = dn * dn + de * de;
                if a <= f32::EPSILON {
                    return 1.0;
                }
                let b = 2.0 * (pn * dn + pe * de);
                let c = pn * pn + pe * pe - radius_m * radius_m;
                let disc = (b * b - 4.0 * a * c).max(0.0);
                let s = (-b + disc.sqrt()) / (2.0 * a);
                s.clamp(0.0, 1.0)
            }
            Geofence::Box { min_north_m, max_north_m, min_east_m, max_east_m } => {
                axis_fraction(n, dn, min_north_m, max_north_m).min(axis_fraction(e, de, min_east_m, max_east_m))
            }
        }
    }
}

/// Largest s in [0, 1] with lo <= x + s·d <= hi, for x already in [lo, hi].
fn axis_fraction(x: f32, d: f32, lo: f32, hi: f32) -> f32 {
    if d > 0.0 {
        ((hi - x) / d).clamp(0.0, 1.0)
    } else if d < 0.0 {
        ((lo - x) / d).clamp(0.0, 1.0)
    } else {
        1.0
    }
}

impl Limits {
    /// Checks every field; a bridge refuses to start with invalid limits.
    pub fn validate(&self) -> Result<(), LimitsError> {
        for (name, value) in [
            ("max_horizontal_speed_mps", self.max_horizontal_speed_mps),
            ("max_vertical_speed_mps", self.max_vertical_speed_mps),
            ("max_yaw_rate_rps", self.max_yaw_rate_rps),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(LimitsError::NotPositive { name, value });
            }
        }
        let (min, max) = (self.min_altitude_m, self.max_altitude_m);
        if !(min.is_finite() && max.is_finite() && min >= 0.0 && min < max) {
            return Err(LimitsError::AltitudeBand { min, max });
        }
        self.geofence.validate()
    }

    /// The NED `down` range allowed by the altitude band: `[-max_altitude, -min_altitude]`.
    pub fn down_range(&self) -> (f32, f32) {
        (-self.max_altitude_m, -self.min_altitude_m)
    }

    /// True when `p` is inside the fence and the altitude band (within [`FENCE_EPS_M`]).
    pub fn contains(&self, p: Ned) -> bool {
        let (lo, hi) = self.down_range();
        p.is_finite()
            && p.down >= lo - FENCE_EPS_M
            && p.down <= hi + FENCE_EPS_M
            && self.geofence.contains(p.north, p.east)
    }

    /// The nearest point of the allowed region (non-finite components go to the region's
    /// nearest edge of the band / fence centre rather than propagating NaN).
    pub fn project(&self, p: Ned) -> Ned {
        let (lo, hi) = self.down_range();
        let (cn, ce) = self.geofence_center();
        let n = if p.north.is_finite() { p.north } else { cn };
        let e = if p.east.is_finite() { p.east } else { ce };
        let d = if p.down.is_finite() { p.down } else { hi };
        let (n, e) = self.geofence.project(n, e);
        Ned::new(n, e, d.clamp(lo, hi))
    }

    fn geofence_center(&self) -> (f32, f32) {
        match self.geofence {
            Geofence::Cylinder { center_north_m, center_east_m, .. } => (center_north_m, center_east_m),
            Geofence::Box { min_north_m, max_north_m, min_east_m, max_east_m } => {
                ((min_north_m + max_north_m) / 2.0, (min_east_m + max_east_m) / 2.0)
            }
        }
    }

    /// Clamps an NED velocity to the speed limits (horizontal norm and vertical separately).
    pub fn clamp_velocity(&self, v: Ned) -> Ned {
        let v = Ned::new(finite_or_zero(v.north), finite_or_zero(v.east), finite_or_zero(v.down));
        let h = v.horizontal_norm();
        let s = if h > self.max_horizontal_speed_mps { self.max_horizontal_speed_mps / h } else { 1.0 };
        let vmax = self.max_vertical_speed_mps;
        Ned::new(v.north * s, v.east * s, v.down.clamp(-vmax, vmax))
    }

    /// Makes the NED velocity `v`, flown from `p` for `horizon`, stay in the region: inside,
    /// it is scaled down to the largest safe fraction; outside, it is replaced by a velocity
    /// straight back towards the region (never overshooting it within the horizon).
    pub fn fence_velocity(&self, p: Ned, v: Ned, horizon: Duration) -> Ned {
        let v = self.clamp_velocity(v);
        let t = horizon.as_secs_f32().max(1e-3);
        if !p.is_finite() {
            return Ned::ZERO;
        }
        if self.contains(p) {
            // The region is convex: the safe set of fractions along the ray is [0, s].
            let q = self.project(p); // within eps of p; start the ray from a point truly inside
            let (dn, de, dd) = (v.north * t, v.east * t, v.down * t);
            let (lo, hi) = self.down_range();
            let s_h = self.geofence.ray_fraction(q.north, q.east, dn, de);
            let s_v = axis_fraction(q.down, dd, lo, hi);
            let s = s_h.min(s_v);
            // A cut ray stops a hair short of the boundary so rounding cannot cross it.
            let s = if s >= 1.0 { 1.0 } else { s * (1.0 - 1e-4) };
            Ned::new(v.north * s, v.east * s, v.down * s)
        } else {
            let q = self.project(p);
            self.clamp_velocity((q - p) * (1.0 / t))
        }
    }
}

fn finite_or_zero(x: f32) -> f32 {
    if x.is_finite() {
        x
    } else {
        0.0
    }
}

/// Stateful limiter for a stream of position setpoints: bounded steps, inside the region.
#[derive(Debug, Clone)]
pub struct SetpointLimiter {
    limits: Limits,
    max_dt: Duration,
    prev: Option<(Ned, f32, Duration)>,
}

impl SetpointLimiter {
    /// A limiter for `limits`; steps are computed over at most `max_dt` (a late tick does
    /// not earn a larger jump than two periods would).
    pub fn new(limits: Limits, max_dt: Duration) -> Self {
        SetpointLimiter { limits, max_dt, prev: None }
    }

    /// The limits in force.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Forgets the previous setpoint; the next one starts from the given pose (projected).
    pub fn reseed(&mut self, pose: Pose, now: Duration) {
        let p = self.limits.project(pose.position);
        let yaw = if pose.yaw_rad.is_finite() { wrap_angle(pose.yaw_rad) } else { 0.0 };
        self.prev = Some((p, yaw, now));
    }

    /// Forgets the previous setpoint (used while velocity setpoints are flown).
    pub fn clear(&mut self) {
        self.prev = None;
    }

    /// The last position setpoint emitted, if any.
    pub fn last(&self) -> Option<Pose> {
        self.prev.map(|(p, yaw, _)| Pose { position: p, yaw_rad: yaw })
    }

    /// The next position + yaw setpoint towards `target`, limited. Without a previous
    /// setpoint (after [`SetpointLimiter::clear`]) it starts from `fallback`.
    pub fn limit_position(&mut self, target: Pose, fallback: Pose, now: Duration) -> (Ned, f32) {
        if self.prev.is_none() {
            self.reseed(fallback, now);
        }
        let (prev_p, prev_yaw, prev_t) = self.prev.unwrap_or((Ned::ZERO, 0.0, now));
        let dt = now.saturating_sub(prev_t).min(self.max_dt).as_secs_f32();
        let l = &self.limits;
        let goal = Ned::new(
            finite_or(target.position.north, prev_p.north),
            finite_or(target.position.east, prev_p.east),
            finite_or(target.position.down, prev_p.down),
        );
        let step = goal - prev_p;
        let h = step.horizontal_norm();
        let hmax = l.max_horizontal_speed_mps * dt;
        let hs = if h > hmax { hmax / h } else { 1.0 };
        let vmax = l.max_vertical_speed_mps * dt;
        let limited = prev_p + Ned::new(step.north * hs, step.east * hs, step.down.clamp(-vmax, vmax));
        let p = l.project(limited);
        let goal_yaw = finite_or(target.yaw_rad, prev_yaw);
        let dy = wrap_angle(goal_yaw - prev_yaw);
        let ymax = l.max_yaw_rate_rps * dt;
        let yaw = wrap_angle(prev_yaw + dy.clamp(-ymax, ymax));
        self.prev = Some((p, yaw, now));
        (p, yaw)
    }
}

fn finite_or(x: f32, fallback: f32) -> f32 {
    if x.is_finite() {
        x
    } else {
        fallback
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn boxed() -> Limits {
        Limits {
            geofence: Geofence::Box { min_north_m: -10.0, max_north_m: 10.0, min_east_m: -5.0, max_east_m: 5.0 },
            ..Limits::default()
        }
    }

    #[test]
    fn validation_names_the_field() {
        let mut l = Limits::default();
        assert!(l.validate().is_ok());
        l.max_yaw_rate_rps = f32::NAN;
        let e = l.validate().unwrap_err();
        assert!(e.to_string().contains("max_yaw_rate_rps"), "{e}");
        let l = Limits { min_altitude_m: 10.0, max_altitude_m: 5.0, ..Limits::default() };
        assert!(matches!(l.validate(), Err(LimitsError::AltitudeBand { .. })));
        let l = Limits {
            geofence: Geofence::Cylinder { center_north_m: 0.0, center_east_m: 0.0, radius_m: 0.0 },
            ..Limits::default()
        };
        assert!(matches!(l.validate(), Err(LimitsError::Geofence(_))));
    }

    #[test]
    fn projection_lands_inside() {
        let l = boxed();
        let p = l.project(Ned::new(50.0, -50.0, 3.0));
        assert_eq!(p, Ned::new(10.0, -5.0, -1.0));
        assert!(l.contains(p));
        let c = Limits::default();
        let p = c.project(Ned::new(1000.0, 0.0, -500.0));
        assert!(c.contains(p) && (p.north - 200.0).abs() < 0.01 && p.down == -60.0);
        assert!(c.contains(c.project(Ned::new(f32::NAN, f32::INFINITY, f32::NAN))));
    }

    #[test]
    fn limiter_steps_at_most_speed_times_dt() {
        let l = boxed();
        let mut lim = SetpointLimiter::new(l, Duration::from_millis(100));
        let start = Pose { position: Ned::new(0.0, 0.0, -5.0), yaw_rad: 0.0 };
        lim.reseed(start, Duration::ZERO);
        let far = Pose { position: Ned::new(100.0, 0.0, -100.0), yaw_rad: 3.0 };
        let (p, yaw) = lim.limit_position(far, start, Duration::from_millis(50));
        assert!((p.north - 0.1).abs() < 1e-5, "{p:?}");
        assert!((p.down + 5.05).abs() < 1e-5, "{p:?}");
        assert!((yaw - 0.04).abs() < 1e-5);
    }

    #[test]
    fn velocity_towards_fence_is_cut_to_the_horizon() {
        let l = boxed();
        // 2 m from the northern edge, asking for 2 m/s north for 3 s: only 2 m are allowed.
        let v = l.fence_velocity(Ned::new(8.0, 0.0, -5.0), Ned::new(2.0, 0.0, 0.0), Duration::from_secs(3));
        assert!(v.north > 0.6 && v.north <= 2.0 / 3.0, "{v:?}");
        // Moving away from the edge is untouched.
        let v = l.fence_velocity(Ned::new(8.0, 0.0, -5.0), Ned::new(-2.0, 0.0, 0.0), Duration::from_secs(3));
        assert!((v.north + 2.0).abs() < 1e-3);
        // Outside: head back in.
        let v = l.fence_velocity(Ned::new(20.0, 0.0, -5.0), Ned::new(2.0, 0.0, 0.0), Duration::from_secs(1));
        assert!(v.north < 0.0);
    }
}
