//! Fault injection in the world's endpoint, drawn from a seeded generator (runs repeat).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Duration;

/// Faults the endpoint injects.
#[derive(Debug, Clone)]
pub struct Faults {
    /// Probability that a camera frame is not published.
    pub drop_frames: f64,
    /// Wall-clock delay before each frame is published.
    pub frame_delay: Option<Duration>,
    /// Probability that a MAVLink message is lost (each way).
    pub mavlink_loss: f64,
    rng: ChaCha8Rng,
}

impl Default for Faults {
    fn default() -> Self {
        Faults::new(0.0, None, 0.0, 0)
    }
}

impl Faults {
    /// Faults with their own generator seeded by `seed`.
    pub fn new(drop_frames: f64, frame_delay: Option<Duration>, mavlink_loss: f64, seed: u64) -> Self {
        Faults {
            drop_frames: drop_frames.clamp(0.0, 1.0),
            frame_delay,
            mavlink_loss: mavlink_loss.clamp(0.0, 1.0),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0xFA17_5EED),
        }
    }

    /// Whether to drop this frame.
    pub fn drop_frame(&mut self) -> bool {
        self.drop_frames > 0.0 && self.rng.gen_bool(self.drop_frames)
    }

    /// Whether to lose this MAVLink message.
    pub fn drop_mavlink(&mut self) -> bool {
        self.mavlink_loss > 0.0 && self.rng.gen_bool(self.mavlink_loss)
    }

    /// True when no fault is injected.
    pub fn is_none(&self) -> bool {
        self.drop_frames == 0.0 && self.frame_delay.is_none() && self.mavlink_loss == 0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_follow_the_probabilities_and_repeat() {
        let mut a = Faults::new(0.25, None, 0.0, 7);
        let mut b = Faults::new(0.25, None, 0.0, 7);
        let xa: Vec<bool> = (0..4000).map(|_| a.drop_frame()).collect();
        let xb: Vec<bool> = (0..4000).map(|_| b.drop_frame()).collect();
        assert_eq!(xa, xb);
        let n = xa.iter().filter(|x| **x).count();
        assert!((800..1200).contains(&n), "{n}");
        assert!(!(0..1000).any(|_| a.drop_mavlink()));
        assert!(Faults::default().is_none());
    }
}
