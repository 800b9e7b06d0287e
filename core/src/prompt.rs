//! The fuzzy direction hint and the user turn of the model contract.
//!
//! The user turn is the image first, then
//! `Fly {dir}and find the target. {object description}\nAction: `,
//! where `{dir}` (trailing space included) comes from the body-frame bearing to
//! the target:
//!
//! | bearing (deg) | text |
//! |---|---|
//! | [−15, 15] | `straight ahead ` |
//! | (15, 60] | `forward-right ` |
//! | (60, 120] | `to your right ` |
//! | (120, 180] | `to your right rear ` |
//! | [−60, −15) | `forward-left ` |
//! | [−120, −60) | `to your left ` |
//! | otherwise ([−180, −120)) | `to your left rear ` |
//!
//! and is empty when the target is less than 0.01 m away horizontally.

use crate::units::{wrap_angle, Ned};
use serde::{Deserialize, Serialize};
use std::fmt;

/// Below this horizontal distance (m) the hint is empty.
pub const HINT_MIN_DISTANCE_M: f32 = 0.01;
/// The longest object description accepted, bytes.
pub const MAX_DESCRIPTION_LEN: usize = 512;

/// The fuzzy direction to the target, as the model reads it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum DirectionHint {
    /// Bearing in [−15°, 15°].
    StraightAhead,
    /// Bearing in (15°, 60°].
    ForwardRight,
    /// Bearing in (60°, 120°].
    Right,
    /// Bearing in (120°, 180°].
    RightRear,
    /// Bearing in [−60°, −15°).
    ForwardLeft,
    /// Bearing in [−120°, −60°).
    Left,
    /// Bearing in [−180°, −120°).
    LeftRear,
    /// The target is (horizontally) here: the hint text is empty.
    Here,
}

/// Why a hint could not be computed.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum HintError {
    /// The bearing or offset was NaN or infinite.
    #[error("direction hint needs a finite bearing/offset, got {0}")]
    NotFinite(f64),
}

impl DirectionHint {
    /// Every hint, in table order.
    pub const ALL: [DirectionHint; 8] = [
        DirectionHint::StraightAhead,
        DirectionHint::ForwardRight,
        DirectionHint::Right,
        DirectionHint::RightRear,
        DirectionHint::ForwardLeft,
        DirectionHint::Left,
        DirectionHint::LeftRear,
        DirectionHint::Here,
    ];

    /// The hint of a body-frame bearing in degrees (positive = right).
    ///
    /// Bearings in [−180, 180] are used as given, so −180 is `to your left rear `
    /// and 180 `to your right rear `; others are first wrapped into (−180, 180].
    pub fn from_bearing_deg(deg: f64) -> Result<Self, HintError> {
        if !deg.is_finite() {
            return Err(HintError::NotFinite(deg));
        }
        let d = if (-180.0..=180.0).contains(&deg) {
            deg
        } else {
            let r = deg.rem_euclid(360.0);
            if r > 180.0 {
                r - 360.0
            } else {
                r
            }
        };
        use DirectionHint::*;
        Ok(if (-15.0..=15.0).contains(&d) {
            StraightAhead
        } else if d > 15.0 && d <= 60.0 {
            ForwardRight
        } else if d > 60.0 && d <= 120.0 {
            Right
        } else if d > 120.0 && d <= 180.0 {
            RightRear
        } else if (-60.0..-15.0).contains(&d) {
            ForwardLeft
        } else if (-120.0..-60.0).contains(&d) {
            Left
        } else {
            LeftRear
        })
    }

    /// The hint of a body-frame bearing in radians (compared in degrees).
    pub fn from_bearing_rad(rad: f64) -> Result<Self, HintError> {
        Self::from_bearing_deg(rad.to_degrees())
    }

    /// The hint for a target at `offset` (target − vehicle, NED) seen from a
    /// vehicle with heading `yaw_rad`: empty when closer than 0.01 m horizontally.
    pub fn from_offset(offset: Ned, yaw_rad: f32) -> Result<Self, HintError> {
        if !offset.is_finite() {
            return Err(HintError::NotFinite(f64::NAN));
        }
        if !yaw_rad.is_finite() {
            return Err(HintError::NotFinite(yaw_rad as f64));
        }
        if offset.horizontal_norm() < HINT_MIN_DISTANCE_M {
            return Ok(DirectionHint::Here);
        }
        let b = wrap_angle(offset.heading() - yaw_rad);
        Self::from_bearing_rad(b as f64)
    }

    /// The text inserted after `Fly ` (trailing space included; empty for [`DirectionHint::Here`]).
    pub const fn text(self) -> &'static str {
        match self {
            DirectionHint::StraightAhead => "straight ahead ",
            DirectionHint::ForwardRight => "forward-right ",
            DirectionHint::Right => "to your right ",
            DirectionHint::RightRear => "to your right rear ",
            DirectionHint::ForwardLeft => "forward-left ",
            DirectionHint::Left => "to your left ",
            DirectionHint::LeftRear => "to your left rear ",
            DirectionHint::Here => "",
        }
    }

    /// The hint's name on command lines and in reports: `straight-ahead`,
    /// `forward-right`, `right`, `right-rear`, `forward-left`, `left`,
    /// `left-rear` or `here`.
    pub const fn name(self) -> &'static str {
        match self {
            DirectionHint::StraightAhead => "straight-ahead",
            DirectionHint::ForwardRight => "forward-right",
            DirectionHint::Right => "right",
            DirectionHint::RightRear => "right-rear",
            DirectionHint::ForwardLeft => "forward-left",
            DirectionHint::Left => "left",
            DirectionHint::LeftRear => "left-rear",
            DirectionHint::Here => "here",
        }
    }
}

/// A hint name that [`DirectionHint::name`] does not produce.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "unknown direction hint {0:?}; valid: straight-ahead, forward-right, right, right-rear, forward-left, left, \
     left-rear, here"
)]
pub struct UnknownHint(pub String);

impl std::str::FromStr for DirectionHint {
    type Err = UnknownHint;
    fn from_str(s: &str) -> Result<Self, UnknownHint> {
        DirectionHint::ALL.into_iter().find(|h| h.name() == s).ok_or_else(|| UnknownHint(s.to_string()))
    }
}

impl fmt::Display for DirectionHint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.text())
    }
}

/// Why a prompt could not be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PromptError {
    /// The description is empty or blank.
    #[error("the object description is empty")]
    EmptyDescription,
    /// The description is longer than [`MAX_DESCRIPTION_LEN`].
    #[error("the object description is {0} bytes long; at most {MAX_DESCRIPTION_LEN} are accepted")]
    DescriptionTooLong(usize),
    /// The description holds a newline or another control character.
    #[error("the object description contains the control character {0:?}")]
    ControlCharacter(char),
    /// The description holds the media marker, which would insert a second image.
    #[error("the object description contains the media marker {0:?}")]
    ContainsMarker(String),
}

/// The user turn of one step: direction hint and object description.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct UserTurn<'a> {
    hint: DirectionHint,
    description: &'a str,
}

impl<'a> UserTurn<'a> {
    /// Validates the description (non-empty, ≤ 512 bytes, no control characters).
    pub fn new(hint: DirectionHint, description: &'a str) -> Result<Self, PromptError> {
        if description.trim().is_empty() {
            return Err(PromptError::EmptyDescription);
        }
        if description.len() > MAX_DESCRIPTION_LEN {
            return Err(PromptError::DescriptionTooLong(description.len()));
        }
        if let Some(c) = description.chars().find(|c| c.is_control()) {
            return Err(PromptError::ControlCharacter(c));
        }
        Ok(UserTurn { hint, description })
    }

    /// The hint.
    pub fn hint(&self) -> DirectionHint {
        self.hint
    }
    /// The description.
    pub fn description(&self) -> &'a str {
        self.description
    }

    /// The text after the image: `Fly {dir}and find the target. {object}\nAction: `.
    pub fn text(&self) -> String {
        let mut s = String::with_capacity(48 + self.description.len());
        self.write_text(&mut s);
        s
    }

    /// Appends [`UserTurn::text`] to `out` (no allocation when `out` has room).
    pub fn write_text(&self, out: &mut String) {
        out.push_str("Fly ");
        out.push_str(self.hint.text());
        out.push_str("and find the target. ");
        out.push_str(self.description);
        out.push_str("\nAction: ");
    }

    /// The whole user content with the image first: `marker` (the media marker
    /// of the multimodal tokenizer) followed by [`UserTurn::text`].
    pub fn with_image_marker(&self, marker: &str) -> Result<String, PromptError> {
        if !marker.is_empty() && self.description.contains(marker) {
            return Err(PromptError::ContainsMarker(marker.to_string()));
        }
        let mut s = String::with_capacity(marker.len() + 48 + self.description.len());
        s.push_str(marker);
        self.write_text(&mut s);
        Ok(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use DirectionHint::*;

    fn h(d: f64) -> DirectionHint {
        DirectionHint::from_bearing_deg(d).unwrap()
    }

    #[test]
    fn names_parse_back_and_unknown_names_are_refused() {
        for h in DirectionHint::ALL {
            assert_eq!(h.name().parse::<DirectionHint>(), Ok(h));
        }
        let e = "rear".parse::<DirectionHint>().unwrap_err();
        assert_eq!(e, UnknownHint("rear".into()));
        assert!(e.to_string().contains("left-rear"));
    }

    #[test]
    fn exact_boundaries() {
        assert_eq!(h(0.0), StraightAhead);
        assert_eq!(h(15.0), StraightAhead);
        assert_eq!(h(-15.0), StraightAhead);
        assert_eq!(h(15.000001), ForwardRight);
        assert_eq!(h(60.0), ForwardRight);
        assert_eq!(h(60.000001), Right);
        assert_eq!(h(120.0), Right);
        assert_eq!(h(120.000001), RightRear);
        assert_eq!(h(180.0), RightRear);
        assert_eq!(h(-15.000001), ForwardLeft);
        assert_eq!(h(-60.0), ForwardLeft);
        assert_eq!(h(-60.000001), Left);
        assert_eq!(h(-120.0), Left);
        assert_eq!(h(-120.000001), LeftRear);
        assert_eq!(h(-180.0), LeftRear);
        // Outside [−180, 180] wraps.
        assert_eq!(h(370.0), StraightAhead);
        assert_eq!(h(-190.0), RightRear);
        assert_eq!(h(200.0), LeftRear);
        assert!(DirectionHint::from_bearing_deg(f64::NAN).is_err());
        assert!(DirectionHint::from_bearing_deg(f64::INFINITY).is_err());
    }

    #[test]
    fn texts_keep_their_trailing_space() {
        for hint in DirectionHint::ALL {
            let t = hint.text();
            assert!(t.is_empty() || t.ends_with(' '), "{hint:?}");
        }
        assert_eq!(Right.text(), "to your right ");
        assert_eq!(LeftRear.text(), "to your left rear ");
    }

    #[test]
    fn from_offset_uses_body_bearing() {
        // Facing north, a target to the east is to the right.
        assert_eq!(DirectionHint::from_offset(Ned::new(0.0, 50.0, 0.0), 0.0).unwrap(), Right);
        // Facing east, the same target is straight ahead.
        let yaw = std::f32::consts::FRAC_PI_2;
        assert_eq!(DirectionHint::from_offset(Ned::new(0.0, 50.0, -3.0), yaw).unwrap(), StraightAhead);
        // Behind-left.
        assert_eq!(DirectionHint::from_offset(Ned::new(-10.0, -10.0, 0.0), 0.0).unwrap(), LeftRear);
        // Right overhead: empty, whatever the height difference.
        assert_eq!(DirectionHint::from_offset(Ned::new(0.005, 0.005, -30.0), 0.3).unwrap(), Here);
        assert_eq!(DirectionHint::from_offset(Ned::new(0.01, 0.0, 0.0), 0.0).unwrap(), StraightAhead);
        assert!(DirectionHint::from_offset(Ned::new(f32::NAN, 0.0, 0.0), 0.0).is_err());
        assert!(DirectionHint::from_offset(Ned::new(1.0, 0.0, 0.0), f32::INFINITY).is_err());
    }

    #[test]
    fn user_turn_text() {
        let t = UserTurn::new(ForwardLeft, "a red cylindrical water tank on a rooftop").unwrap();
        assert_eq!(
            t.text(),
            "Fly forward-left and find the target. a red cylindrical water tank on a rooftop\nAction: "
        );
        let here = UserTurn::new(Here, "a blue cube").unwrap();
        assert_eq!(here.text(), "Fly and find the target. a blue cube\nAction: ");
        assert_eq!(
            t.with_image_marker("<__media__>").unwrap(),
            "<__media__>Fly forward-left and find the target. a red cylindrical water tank on a rooftop\nAction: "
        );
    }

    #[test]
    fn bad_descriptions() {
        assert_eq!(UserTurn::new(Right, "  "), Err(PromptError::EmptyDescription));
        assert_eq!(UserTurn::new(Right, "a\nb"), Err(PromptError::ControlCharacter('\n')));
        let long = "x".repeat(600);
        assert_eq!(UserTurn::new(Right, &long), Err(PromptError::DescriptionTooLong(600)));
        let t = UserTurn::new(Right, "a <__media__> trick").unwrap();
        assert!(matches!(t.with_image_marker("<__media__>"), Err(PromptError::ContainsMarker(_))));
    }
}
