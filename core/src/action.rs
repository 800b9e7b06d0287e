//! Actions, their 99-bin token codec and the action text.
//!
//! An [`Action`] is body-relative: `forward_m` along the heading, `down_m` in NED
//! (positive descends; [`Action::climb_m`] is its negation) and `yaw_rad`
//! (positive turns right). The model speaks it as three two-digit bins
//! `FF DD YY`, each `00..=98`, optionally followed by ` LAND`:
//!
//! | axis | range |
//! |---|---|
//! | forward | 0 ..= 5 m |
//! | down | −5 ..= +5 m |
//! | yaw | −1.1 ..= +1.1 rad |
//!
//! `bin = trunc((clip(v) − min) / (max − min) · 98)` and
//! `value = bin / 98 · (max − min) + min`. A stop is ` LAND`, or the bins `00 49 49`.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

pub use crate::action_text::{BINS_TEXT_LEN, BIN_COUNT, BIN_MAX, LAND_SUFFIX, MAX_ACTION_TEXT_LEN};

/// Tolerance (in bins) added before truncation; see [`Axis::bin_of`].
const BIN_EPSILON: f64 = 1e-4;

/// One of the three action axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Axis {
    /// Forward along the heading after the turn, m, `0..=5`.
    Forward,
    /// Down in NED (positive descends), m, `-5..=5`.
    Down,
    /// Yaw change, rad (positive = turn right), `-1.1..=1.1`.
    Yaw,
}

impl Axis {
    /// All axes in text order.
    pub const ALL: [Axis; 3] = [Axis::Forward, Axis::Down, Axis::Yaw];

    /// `(min, max)` of the axis in its unit.
    pub const fn range(self) -> (f32, f32) {
        match self {
            Axis::Forward => (0.0, 5.0),
            Axis::Down => (-5.0, 5.0),
            Axis::Yaw => (-1.1, 1.1),
        }
    }

    /// `max − min`.
    pub fn span(self) -> f32 {
        let (lo, hi) = self.range();
        hi - lo
    }

    /// Short lowercase name used in errors and tables.
    pub const fn name(self) -> &'static str {
        match self {
            Axis::Forward => "forward",
            Axis::Down => "down",
            Axis::Yaw => "yaw",
        }
    }

    /// The bin of a value: clipped into the axis range, then
    /// `trunc((v − min) / (max − min) · 98)`. Non-finite values are an error.
    ///
    /// The product is formed in f64 and nudged by 1e-4 of a bin before
    /// truncation, so that every decoded bin value (an f32) encodes back to its
    /// own bin despite the f32 round-off of the value itself.
    pub fn bin_of(self, v: f32) -> Result<u8, CodecError> {
        if !v.is_finite() {
            return Err(CodecError::NotFinite { axis: self, value: v });
        }
        let (lo, hi) = self.range();
        let c = v.clamp(lo, hi) as f64;
        let x = (c - lo as f64) / (hi as f64 - lo as f64) * BIN_MAX as f64;
        Ok(((x + BIN_EPSILON).floor() as i64).clamp(0, BIN_MAX as i64) as u8)
    }

    /// Like [`Axis::bin_of`], but a value outside the axis range is an error
    /// instead of being clipped.
    pub fn bin_of_strict(self, v: f32) -> Result<u8, CodecError> {
        let (lo, hi) = self.range();
        if v.is_finite() && !(lo..=hi).contains(&v) {
            return Err(CodecError::OutOfRange { axis: self, value: v });
        }
        self.bin_of(v)
    }

    /// The value of a bin: `bin / 98 · (max − min) + min`.
    pub fn value_of(self, bin: u8) -> Result<f32, CodecError> {
        if bin > BIN_MAX {
            return Err(CodecError::BinOutOfRange { axis: self, bin });
        }
        let (lo, hi) = self.range();
        Ok((bin as f64 / BIN_MAX as f64 * (hi as f64 - lo as f64) + lo as f64) as f32)
    }
}

impl fmt::Display for Axis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Errors of the numeric codec.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    /// A NaN or infinite value was given for an axis.
    #[error("{axis} value {value} is not a finite number")]
    NotFinite {
        /// The axis.
        axis: Axis,
        /// The offending value.
        value: f32,
    },
    /// A value outside the axis range was given where clipping is not allowed.
    #[error("{axis} value {value} is outside the axis range {lo}..={hi}", lo = axis.range().0, hi = axis.range().1)]
    OutOfRange {
        /// The axis.
        axis: Axis,
        /// The offending value.
        value: f32,
    },
    /// A bin above 98.
    #[error("{axis} bin {bin} is outside 0..=98")]
    BinOutOfRange {
        /// The axis.
        axis: Axis,
        /// The offending bin.
        bin: u8,
    },
}

/// A body-relative action in physical units.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Action {
    /// Forward along the heading after the turn, m (0..=5).
    pub forward_m: f32,
    /// Down in NED, m (−5..=5): positive descends.
    pub down_m: f32,
    /// Yaw change, rad (−1.1..=1.1): positive turns right (clockwise seen from above).
    pub yaw_rad: f32,
}

impl Action {
    /// The hover action (bins `00 49 49`).
    pub const HOVER: Action = Action { forward_m: 0.0, down_m: 0.0, yaw_rad: 0.0 };

    /// Builds an action from forward, climb (positive up) and yaw.
    pub fn from_climb(forward_m: f32, climb_m: f32, yaw_rad: f32) -> Self {
        Action { forward_m, down_m: -climb_m, yaw_rad }
    }

    /// Climb in metres (positive up), the negation of `down_m`.
    pub fn climb_m(&self) -> f32 {
        -self.down_m
    }

    /// The value on one axis.
    pub fn get(&self, axis: Axis) -> f32 {
        match axis {
            Axis::Forward => self.forward_m,
            Axis::Down => self.down_m,
            Axis::Yaw => self.yaw_rad,
        }
    }

    /// Sets the value on one axis.
    pub fn set(&mut self, axis: Axis, v: f32) {
        match axis {
            Axis::Forward => self.forward_m = v,
            Axis::Down => self.down_m = v,
            Axis::Yaw => self.yaw_rad = v,
        }
    }

    /// Quantizes into bins (values clipped into range, NaN/inf rejected).
    pub fn to_bins(&self) -> Result<ActionBins, CodecError> {
        Ok(ActionBins {
            forward: Axis::Forward.bin_of(self.forward_m)?,
            down: Axis::Down.bin_of(self.down_m)?,
            yaw: Axis::Yaw.bin_of(self.yaw_rad)?,
        })
    }
}

/// The three bins of an action, each `0..=98`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct ActionBins {
    /// Forward bin.
    pub forward: u8,
    /// Down bin (49 = level).
    pub down: u8,
    /// Yaw bin (49 = no turn).
    pub yaw: u8,
}

impl ActionBins {
    /// The stop bins `00 49 49`.
    pub const STOP: ActionBins = ActionBins { forward: 0, down: 49, yaw: 49 };

    /// Builds bins, checking each is `0..=98`.
    pub fn new(forward: u8, down: u8, yaw: u8) -> Result<Self, CodecError> {
        for (axis, bin) in [(Axis::Forward, forward), (Axis::Down, down), (Axis::Yaw, yaw)] {
            if bin > BIN_MAX {
                return Err(CodecError::BinOutOfRange { axis, bin });
            }
        }
        Ok(ActionBins { forward, down, yaw })
    }

    /// The bin on one axis.
    pub fn get(&self, axis: Axis) -> u8 {
        match axis {
            Axis::Forward => self.forward,
            Axis::Down => self.down,
            Axis::Yaw => self.yaw,
        }
    }

    /// The physical action these bins stand for.
    pub fn to_action(&self) -> Action {
        // Bins are validated on construction; `new` is the only public builder
        // besides struct literals, so clamp rather than fail here.
        let v = |axis: Axis, b: u8| axis.value_of(b.min(BIN_MAX)).unwrap_or(0.0);
        Action {
            forward_m: v(Axis::Forward, self.forward),
            down_m: v(Axis::Down, self.down),
            yaw_rad: v(Axis::Yaw, self.yaw),
        }
    }
}

/// One decision of the policy: the action bins and whether it asked to land.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Decision {
    /// The action bins.
    pub bins: ActionBins,
    /// True when the text ended with ` LAND`.
    pub land: bool,
}

impl Decision {
    /// A decision from bins without ` LAND`.
    pub fn new(bins: ActionBins) -> Self {
        Decision { bins, land: false }
    }

    /// Quantizes an action (clipping into range) into a decision.
    pub fn from_action(action: &Action, land: bool) -> Result<Self, CodecError> {
        Ok(Decision { bins: action.to_bins()?, land })
    }

    /// The physical action.
    pub fn action(&self) -> Action {
        self.bins.to_action()
    }

    /// A stop: ` LAND`, or the bins `00 49 49`.
    pub fn is_stop(&self) -> bool {
        self.land || self.bins == ActionBins::STOP
    }

    /// Writes the action text into a fixed buffer without allocating; returns its length.
    pub fn write_text(&self, buf: &mut [u8; MAX_ACTION_TEXT_LEN]) -> usize {
        let b = [self.bins.forward, self.bins.down, self.bins.yaw];
        for (i, v) in b.iter().enumerate() {
            let v = (*v).min(BIN_MAX);
            buf[i * 3] = b'0' + v / 10;
            buf[i * 3 + 1] = b'0' + v % 10;
            if i < 2 {
                buf[i * 3 + 2] = b' ';
            }
        }
        if self.land {
            buf[BINS_TEXT_LEN..].copy_from_slice(LAND_SUFFIX.as_bytes());
            MAX_ACTION_TEXT_LEN
        } else {
            BINS_TEXT_LEN
        }
    }

    /// Parses the action text strictly: exactly `FF DD YY` or `FF DD YY LAND`,
    /// bins `00..=98`. Nothing is trimmed, guessed or skipped.
    pub fn parse(text: &str) -> Result<Self, ParseError> {
        use crate::action_text::{Slot, SLOTS};
        let b = text.as_bytes();
        if b.is_empty() {
            return Err(ParseError::Empty);
        }
        // The bins walk the action language's slots (`crate::action_text`);
        // each refusal names the slot it happened in.
        for (i, slot) in SLOTS[..BINS_TEXT_LEN].iter().enumerate() {
            let axis = Axis::ALL[i / 3];
            let Some(&c) = b.get(i) else {
                return Err(match slot {
                    Slot::Low => ParseError::Truncated { axis },
                    Slot::Space => ParseError::MissingBin { axis: Axis::ALL[i / 3 + 1] },
                    _ => ParseError::MissingBin { axis },
                });
            };
            if slot.admits(i.checked_sub(1).map(|j| b[j]), c) {
                continue;
            }
            return Err(match slot {
                Slot::Low if c.is_ascii_digit() => {
                    ParseError::BinOutOfRange { axis, bin: (b[i - 1] - b'0') * 10 + (c - b'0') }
                }
                Slot::Space => {
                    ParseError::Unexpected { at: i, found: char_at(text, i), expected: "a space between bins" }
                }
                _ => ParseError::Unexpected {
                    at: i,
                    found: char_at(text, i),
                    expected: "a digit (each bin is two digits)",
                },
            });
        }
        let bin = |i: usize| (b[i] - b'0') * 10 + (b[i + 1] - b'0');
        let rest = &text[BINS_TEXT_LEN..];
        let land = match rest {
            "" => false,
            LAND_SUFFIX => true,
            _ => return Err(ParseError::Trailing { text: rest.chars().take(32).collect() }),
        };
        Ok(Decision { bins: ActionBins { forward: bin(0), down: bin(3), yaw: bin(6) }, land })
    }
}

fn char_at(text: &str, byte: usize) -> char {
    // `byte` is always at or before the first non-ASCII byte seen, so find the char there.
    text.get(byte..).and_then(|s| s.chars().next()).unwrap_or('\u{FFFD}')
}

impl fmt::Display for Decision {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut buf = [0u8; MAX_ACTION_TEXT_LEN];
        let n = self.write_text(&mut buf);
        // The buffer holds only ASCII digits, spaces and LAND.
        f.write_str(std::str::from_utf8(&buf[..n]).map_err(|_| fmt::Error)?)
    }
}

impl FromStr for Decision {
    type Err = ParseError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Decision::parse(s)
    }
}

/// Why a text is not a valid action.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ParseError {
    /// Nothing was produced.
    #[error("the action text is empty (expected `FF DD YY` with an optional ` LAND`)")]
    Empty,
    /// The text ended before a bin started.
    #[error("the action text ends before the {axis} bin")]
    MissingBin {
        /// The missing axis.
        axis: Axis,
    },
    /// The text ended inside a bin (one digit only).
    #[error("the {axis} bin has only one digit (bins are two digits, 00..98)")]
    Truncated {
        /// The axis.
        axis: Axis,
    },
    /// A character other than the one the format requires.
    #[error("unexpected {found:?} at byte {at} of the action text: expected {expected}")]
    Unexpected {
        /// Byte offset.
        at: usize,
        /// What was found.
        found: char,
        /// What the format requires there.
        expected: &'static str,
    },
    /// A two-digit bin above 98.
    #[error("the {axis} bin {bin:02} is outside 00..98")]
    BinOutOfRange {
        /// The axis.
        axis: Axis,
        /// The value read.
        bin: u8,
    },
    /// Anything after `FF DD YY` other than exactly ` LAND`.
    #[error("unexpected text {text:?} after the three bins (only \" LAND\" may follow)")]
    Trailing {
        /// The first characters of what followed.
        text: String,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bins_of_axis_boundaries() {
        assert_eq!(Axis::Forward.bin_of(0.0), Ok(0));
        assert_eq!(Axis::Forward.bin_of(5.0), Ok(98));
        assert_eq!(Axis::Forward.bin_of(7.0), Ok(98)); // clipped
        assert_eq!(Axis::Forward.bin_of(-1.0), Ok(0));
        assert_eq!(Axis::Down.bin_of(0.0), Ok(49));
        assert_eq!(Axis::Down.bin_of(-5.0), Ok(0));
        assert_eq!(Axis::Yaw.bin_of(0.0), Ok(49));
        assert_eq!(Axis::Yaw.bin_of(1.1), Ok(98));
        assert_eq!(Axis::Yaw.bin_of(-1.1), Ok(0));
        // trunc, not round: just below the next bin's value stays in the bin.
        let v1 = Axis::Forward.value_of(1).unwrap();
        assert_eq!(Axis::Forward.bin_of(v1 - 1e-3), Ok(0));
        assert_eq!(Axis::Forward.bin_of(v1), Ok(1));
        assert_eq!(Axis::Forward.bin_of(2.5), Ok(49));
    }

    #[test]
    fn values_of_bins() {
        assert_eq!(Axis::Forward.value_of(0), Ok(0.0));
        assert_eq!(Axis::Forward.value_of(98), Ok(5.0));
        assert_eq!(Axis::Down.value_of(49), Ok(0.0));
        assert_eq!(Axis::Yaw.value_of(49), Ok(0.0));
        assert!((Axis::Yaw.value_of(98).unwrap() - 1.1).abs() < 1e-6);
        assert_eq!(Axis::Yaw.value_of(99), Err(CodecError::BinOutOfRange { axis: Axis::Yaw, bin: 99 }));
    }

    #[test]
    fn encode_decode_is_identity_on_every_bin() {
        for axis in Axis::ALL {
            for b in 0..=BIN_MAX {
                assert_eq!(axis.bin_of(axis.value_of(b).unwrap()), Ok(b), "{axis} bin {b}");
            }
        }
    }

    #[test]
    fn non_finite_and_strict_range_are_errors() {
        assert!(matches!(Axis::Down.bin_of(f32::NAN), Err(CodecError::NotFinite { .. })));
        assert!(matches!(Axis::Yaw.bin_of(f32::INFINITY), Err(CodecError::NotFinite { .. })));
        assert!(matches!(Axis::Yaw.bin_of_strict(1.2), Err(CodecError::OutOfRange { .. })));
        assert_eq!(Axis::Yaw.bin_of_strict(1.1), Ok(98));
        let e = Action { forward_m: 1.0, down_m: f32::NAN, yaw_rad: 0.0 }.to_bins().unwrap_err();
        assert!(e.to_string().contains("down"), "{e}");
        assert!(ActionBins::new(0, 99, 0).is_err());
    }

    #[test]
    fn stop_forms() {
        assert!(Decision::parse("00 49 49").unwrap().is_stop());
        assert!(Decision::parse("12 30 70 LAND").unwrap().is_stop());
        assert!(!Decision::parse("01 49 49").unwrap().is_stop());
        assert_eq!(Action::HOVER.to_bins().unwrap(), ActionBins::STOP);
    }

    #[test]
    fn climb_is_negative_down() {
        let a = Action::from_climb(1.0, 2.0, 0.1);
        assert_eq!(a.down_m, -2.0);
        assert_eq!(a.climb_m(), 2.0);
        // Climbing 5 m is the lowest down bin.
        assert_eq!(a.to_bins().unwrap().down, Axis::Down.bin_of(-2.0).unwrap());
    }

    #[test]
    fn parse_accepts_exact_forms() {
        let d = Decision::parse("00 00 00").unwrap();
        assert_eq!(d.bins, ActionBins { forward: 0, down: 0, yaw: 0 });
        let d = Decision::parse("98 98 98 LAND").unwrap();
        assert!(d.land);
        assert_eq!(d.to_string(), "98 98 98 LAND");
        assert_eq!(Decision::parse("07 49 51").unwrap().to_string(), "07 49 51");
    }

    #[test]
    fn parse_rejects_with_reasons() {
        use ParseError::*;
        assert_eq!(Decision::parse(""), Err(Empty));
        assert_eq!(Decision::parse("12 34"), Err(MissingBin { axis: Axis::Yaw }));
        assert_eq!(Decision::parse("12 34 "), Err(MissingBin { axis: Axis::Yaw }));
        assert_eq!(Decision::parse("12 34 5"), Err(Truncated { axis: Axis::Yaw }));
        assert_eq!(Decision::parse("12 99 50"), Err(BinOutOfRange { axis: Axis::Down, bin: 99 }));
        assert!(matches!(Decision::parse("12,34,50"), Err(Unexpected { at: 2, .. })));
        assert!(matches!(Decision::parse("1 34 50"), Err(Unexpected { at: 1, .. })));
        assert!(matches!(Decision::parse(" 12 34 50"), Err(Unexpected { at: 0, .. })));
        assert!(matches!(Decision::parse("12 34 50 land"), Err(Trailing { .. })));
        assert!(matches!(Decision::parse("12 34 50 LAND now"), Err(Trailing { .. })));
        assert!(matches!(Decision::parse("12 34 50\n"), Err(Trailing { .. })));
        assert!(matches!(Decision::parse("12 34 50 60"), Err(Trailing { .. })));
        assert!(matches!(Decision::parse("NaN 34 50"), Err(Unexpected { at: 0, .. })));
        assert!(matches!(Decision::parse("1é 34 50"), Err(Unexpected { at: 1, found: 'é', .. })));
        assert!(matches!(Decision::parse("12 34 5é"), Err(Unexpected { at: 7, found: 'é', .. })));
        // Messages name the problem.
        assert!(Decision::parse("12 99 50").unwrap_err().to_string().contains("down bin 99"));
    }
}
