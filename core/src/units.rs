//! Frame and unit conventions.
//!
//! * World and vehicle state are in **NED**: `north` (x), `east` (y), `down` (z),
//!   in metres. Altitude above ground is `-down`.
//! * Angles are radians. **Yaw** (heading) is measured from north, clockwise
//!   positive (east = +π/2), and kept in (−π, π] by [`wrap_angle`].
//! * Degrees appear only in text (prompts, tables).

use serde::{Deserialize, Serialize};
use std::ops::{Add, Mul, Sub};

/// A vector in the local NED frame, metres (or metres per second).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Ned {
    /// Towards north (x), m.
    pub north: f32,
    /// Towards east (y), m.
    pub east: f32,
    /// Downwards (z), m: negative above the ground plane.
    pub down: f32,
}

impl Ned {
    /// The zero vector.
    pub const ZERO: Ned = Ned { north: 0.0, east: 0.0, down: 0.0 };

    /// Builds a vector from its north, east and down components.
    pub const fn new(north: f32, east: f32, down: f32) -> Self {
        Ned { north, east, down }
    }

    /// Euclidean length.
    pub fn norm(self) -> f32 {
        self.dot(self).sqrt()
    }

    /// Length of the horizontal (north, east) part.
    pub fn horizontal_norm(self) -> f32 {
        (self.north * self.north + self.east * self.east).sqrt()
    }

    /// Dot product.
    pub fn dot(self, o: Ned) -> f32 {
        self.north * o.north + self.east * o.east + self.down * o.down
    }

    /// Heading of the horizontal part, clockwise from north, in (−π, π].
    pub fn heading(self) -> f32 {
        self.east.atan2(self.north)
    }

    /// True when every component is finite.
    pub fn is_finite(self) -> bool {
        self.north.is_finite() && self.east.is_finite() && self.down.is_finite()
    }

    /// Height above the ground plane (`-down`), m.
    pub fn altitude(self) -> f32 {
        -self.down
    }
}

impl Add for Ned {
    type Output = Ned;
    fn add(self, o: Ned) -> Ned {
        Ned::new(self.north + o.north, self.east + o.east, self.down + o.down)
    }
}

impl Sub for Ned {
    type Output = Ned;
    fn sub(self, o: Ned) -> Ned {
        Ned::new(self.north - o.north, self.east - o.east, self.down - o.down)
    }
}

impl Mul<f32> for Ned {
    type Output = Ned;
    fn mul(self, s: f32) -> Ned {
        Ned::new(self.north * s, self.east * s, self.down * s)
    }
}

/// Position and heading of the vehicle.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Position in the local NED frame, m.
    pub position: Ned,
    /// Heading, clockwise from north, rad, in (−π, π].
    pub yaw_rad: f32,
}

impl Pose {
    /// Body-frame bearing (rad, in (−π, π], positive = to the right) of a world point.
    pub fn bearing_to(&self, point: Ned) -> f32 {
        wrap_angle((point - self.position).heading() - self.yaw_rad)
    }

    /// Rotates a body-frame horizontal vector (forward, right) into NED (north, east).
    pub fn body_to_ned(&self, forward: f32, right: f32) -> (f32, f32) {
        let (s, c) = self.yaw_rad.sin_cos();
        (forward * c - right * s, forward * s + right * c)
    }

    /// Rotates a horizontal NED vector (north, east) into the body frame
    /// (forward, right): the inverse of [`Pose::body_to_ned`].
    pub fn ned_to_body(&self, north: f32, east: f32) -> (f32, f32) {
        let (s, c) = self.yaw_rad.sin_cos();
        (north * c + east * s, -north * s + east * c)
    }
}

/// Wraps an angle in radians into (−π, π].
pub fn wrap_angle(a: f32) -> f32 {
    use std::f32::consts::{PI, TAU};
    if !a.is_finite() {
        return a;
    }
    let mut r = a.rem_euclid(TAU); // [0, 2π)
    if r > PI {
        r -= TAU;
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f32::consts::{FRAC_PI_2, PI};

    #[test]
    fn heading_is_clockwise_from_north() {
        assert_eq!(Ned::new(1.0, 0.0, 0.0).heading(), 0.0);
        assert!((Ned::new(0.0, 1.0, 0.0).heading() - FRAC_PI_2).abs() < 1e-6);
        assert!((Ned::new(0.0, -1.0, 0.0).heading() + FRAC_PI_2).abs() < 1e-6);
    }

    #[test]
    fn wrap_angle_range() {
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-5);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-6);
        assert!((wrap_angle(0.5) - 0.5).abs() < 1e-7);
        assert!((wrap_angle(-0.5 - 2.0 * PI) + 0.5).abs() < 1e-5);
        assert!(wrap_angle(f32::NAN).is_nan());
    }

    #[test]
    fn bearing_and_body_rotation() {
        let pose = Pose { position: Ned::ZERO, yaw_rad: FRAC_PI_2 }; // facing east
                                                                     // A point to the south is to the right of an east-facing vehicle.
        assert!((pose.bearing_to(Ned::new(-10.0, 0.0, 0.0)) - FRAC_PI_2).abs() < 1e-5);
        let (n, e) = pose.body_to_ned(1.0, 0.0);
        assert!(n.abs() < 1e-6 && (e - 1.0).abs() < 1e-6);
        let tilted = Pose { position: Ned::ZERO, yaw_rad: -2.3 };
        let (n, e) = tilted.body_to_ned(3.0, -4.0);
        let (f, r) = tilted.ned_to_body(n, e);
        assert!((f - 3.0).abs() < 1e-5 && (r + 4.0).abs() < 1e-5);
        assert_eq!(Ned::new(0.0, 0.0, -12.0).altitude(), 12.0);
    }
}
