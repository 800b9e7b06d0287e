//! Photometric augmentation of the mosaic (`sft --colour-jitter S`).
//!
//! The scene task ([`crate::scene`]) teaches the tower nearness from the seen
//! map families, whose palettes are few; a tower that learns "this colour of
//! wall is near" reads every wall of an unseen palette as near. Jittering the
//! colours of a sample keeps its geometry — the scene labels, the action, the
//! prompt — and takes the palette away from the cue.
//!
//! One [`ColourJitter`] is drawn per sample and step from `ChaCha8(seed, step)`
//! (a pure function of both, so a resumed run shows exactly the images an
//! uninterrupted one would) and applied to the whole mosaic, both views alike:
//! they are one camera rig in one light. With strength `s` ∈ (0, 1]:
//!
//! | part | draw |
//! |---|---|
//! | channel order | shuffled with probability `s / 2` (a coarse hue change: a blue sky turns orange) |
//! | gain per channel | `exp(U(−t s, t s))`, tint `t` = [`DEFAULT_TINT`] unless set (a tint that keeps the named colours) |
//! | contrast about the image's mean | `exp(U(−0.4 s, 0.4 s))` |
//! | brightness | `U(−40 s, 40 s)` levels |
//! | grey | with probability `s / 5` (luma, after the rest) |
//!
//! The description names the target's colour (`a large red …`). A shuffled or
//! grey image no longer shows that colour, so such a sample is shown with the
//! colour word taken out of its description ([`without_colour_word`]): the
//! prompt stays true, and the colour word is only ever seen beside its colour.
//! (`sft --jitter-keep-colour-words` keeps it, an ablation: the policy then
//! stops far from the target more often.)

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One draw of the photometric augmentation, applied to an RGB8 image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColourJitter {
    /// Output channel `c` takes input channel `order[c]`.
    pub order: [usize; 3],
    /// Gain per output channel.
    pub gain: [f32; 3],
    /// Contrast about the image's mean level.
    pub contrast: f32,
    /// Added level, 0..255 scale.
    pub brightness: f32,
    /// Turn the result into grey (Rec. 601 luma).
    pub grey: bool,
    /// Keep the colour word of the description even where the hue changed
    /// (the `--jitter-keep-colour-words` ablation).
    pub keep_colour_words: bool,
}

impl ColourJitter {
    /// The identity (leaves every pixel as it is).
    pub const IDENTITY: ColourJitter = ColourJitter {
        order: [0, 1, 2],
        gain: [1.0; 3],
        contrast: 1.0,
        brightness: 0.0,
        grey: false,
        keep_colour_words: false,
    };

    /// A draw of strength `s` and tint `tint` (see the module's table) from `rng`.
    pub fn draw(s: f32, tint: f32, rng: &mut impl Rng) -> ColourJitter {
        let mut order = [0, 1, 2];
        if rng.gen::<f32>() < s / 2.0 {
            order.shuffle(rng);
        }
        let mut log_u = |a: f32| if a > 0.0 { rng.gen_range(-a..a).exp() } else { 1.0 };
        let gain = [log_u(tint * s), log_u(tint * s), log_u(tint * s)];
        let contrast = log_u(0.4 * s);
        let b = 40.0 * s;
        let brightness = if b > 0.0 { rng.gen_range(-b..b) } else { 0.0 };
        let grey = rng.gen::<f32>() < s / 5.0;
        ColourJitter { order, gain, contrast, brightness, grey, keep_colour_words: false }
    }

    /// Whether the named colours stay what they are (channels in order, not grey).
    pub fn keeps_hue(&self) -> bool {
        self.order == [0, 1, 2] && !self.grey
    }

    /// The description to show beside the jittered image: without its colour
    /// word where the hue changed (see the module's notes).
    pub fn description(&self, description: &str) -> String {
        if self.keeps_hue() || self.keep_colour_words {
            description.to_string()
        } else {
            without_colour_word(description)
        }
    }

    /// Applies the draw in place to interleaved RGB8 pixels.
    pub fn apply(&self, rgb: &mut [u8]) {
        // What the description keeps does not touch the pixels.
        let pixels_only = ColourJitter { keep_colour_words: false, ..*self };
        if pixels_only == Self::IDENTITY || rgb.len() < 3 {
            return;
        }
        let n = (rgb.len() / 3) as f64;
        let mean = (rgb.iter().map(|&v| f64::from(v)).sum::<f64>() / (3.0 * n)) as f32;
        for px in rgb.chunks_exact_mut(3) {
            let src = [f32::from(px[0]), f32::from(px[1]), f32::from(px[2])];
            let mut out = [0f32; 3];
            for c in 0..3 {
                let v = src[self.order[c]] * self.gain[c];
                out[c] = (v - mean) * self.contrast + mean + self.brightness;
            }
            if self.grey {
                let y = 0.299 * out[0] + 0.587 * out[1] + 0.114 * out[2];
                out = [y; 3];
            }
            for c in 0..3 {
                px[c] = out[c].round().clamp(0.0, 255.0) as u8;
            }
        }
    }
}

/// `description` without its colour words (those of
/// [`aerodpo_sim::catalog::COLOURS`]): `a large red cylindrical water tank on a
/// rooftop` → `a large cylindrical water tank on a rooftop`.
pub fn without_colour_word(description: &str) -> String {
    let colour = |w: &str| aerodpo_sim::catalog::COLOURS.iter().any(|(name, _)| *name == w);
    description.split(' ').filter(|w| !colour(w)).collect::<Vec<_>>().join(" ")
}

/// The default log-range of the gain per channel at strength 1.
pub const DEFAULT_TINT: f64 = 0.25;

/// The jitter of each of the `batch` samples of step `step` (strength `s`,
/// tint `tint`, [`ColourJitter::keep_colour_words`] as given; strength 0: none,
/// an empty list). A pure function of (seed, step).
pub fn jitter_at(batch: usize, seed: u64, step: u64, s: f64, tint: f64, keep_colour_words: bool) -> Vec<ColourJitter> {
    if s <= 0.0 {
        return Vec::new();
    }
    let mut rng =
        ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0xA24B_AED4_963E_E407) ^ step.rotate_left(41) ^ 0x6a_69_74);
    (0..batch)
        .map(|_| ColourJitter { keep_colour_words, ..ColourJitter::draw(s as f32, tint as f32, &mut rng) })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image() -> Vec<u8> {
        (0..48u32).flat_map(|i| [(i * 5) as u8, (200 - i * 3) as u8, (i * 7 % 256) as u8]).collect()
    }

    #[test]
    fn draws_are_seeded_and_vary_with_the_step() {
        assert_eq!(jitter_at(8, 3, 10, 0.7, DEFAULT_TINT, false), jitter_at(8, 3, 10, 0.7, DEFAULT_TINT, false));
        assert_ne!(jitter_at(8, 3, 10, 0.7, DEFAULT_TINT, false), jitter_at(8, 3, 11, 0.7, DEFAULT_TINT, false));
        assert_ne!(jitter_at(8, 3, 10, 0.7, DEFAULT_TINT, false), jitter_at(8, 4, 10, 0.7, DEFAULT_TINT, false));
        assert!(jitter_at(8, 3, 10, 0.0, DEFAULT_TINT, false).is_empty());
        let all: Vec<ColourJitter> = (0..200).flat_map(|st| jitter_at(8, 1, st, 1.0, DEFAULT_TINT, false)).collect();
        let shuffled = all.iter().filter(|j| j.order != [0, 1, 2]).count() as f64 / all.len() as f64;
        // Shuffled with probability 1/2, of which 1/6 land on the identity order.
        assert!((shuffled - 0.5 * 5.0 / 6.0).abs() < 0.06, "{shuffled}");
        let grey = all.iter().filter(|j| j.grey).count() as f64 / all.len() as f64;
        assert!((grey - 0.2).abs() < 0.05, "{grey}");
        for j in &all {
            assert!(j.gain.iter().all(|g| (0.77..1.3).contains(g)) && (0.66..1.5).contains(&j.contrast));
            assert_eq!(j.keeps_hue(), j.order == [0, 1, 2] && !j.grey);
            assert!(j.brightness.abs() <= 40.0);
        }
        // The tint changes the gains only: the stream of the other draws is the same.
        let wide = jitter_at(8, 3, 10, 1.0, 0.4, false);
        for (a, b) in wide.iter().zip(jitter_at(8, 3, 10, 1.0, DEFAULT_TINT, false)) {
            assert_eq!((a.order, a.contrast, a.brightness, a.grey), (b.order, b.contrast, b.brightness, b.grey));
            assert!(a.gain.iter().zip(b.gain).all(|(x, y)| (x.ln() * 0.25 - y.ln() * 0.4).abs() < 1e-5));
        }
    }

    #[test]
    fn the_colour_word_is_taken_out_and_nothing_else() {
        assert_eq!(
            without_colour_word("a large red cylindrical water tank on a rooftop"),
            "a large cylindrical water tank on a rooftop"
        );
        assert_eq!(
            without_colour_word("a small black spherical ball on the ground"),
            "a small spherical ball on the ground"
        );
        assert_eq!(without_colour_word("a reddish tank"), "a reddish tank");
        for c in aerodpo_sim::Category::all() {
            let d = without_colour_word(&c.describe(true));
            assert!(!d.contains(c.colour_name()) && d.split(' ').count() == c.describe(true).split(' ').count() - 1);
        }
        assert!(ColourJitter::IDENTITY.keeps_hue());
        let d = "a large red cylindrical water tank on a rooftop";
        let grey = ColourJitter { grey: true, ..ColourJitter::IDENTITY };
        assert_eq!(ColourJitter::IDENTITY.description(d), d);
        assert_eq!(grey.description(d), "a large cylindrical water tank on a rooftop");
        assert_eq!(ColourJitter { keep_colour_words: true, ..grey }.description(d), d);
    }

    #[test]
    fn the_identity_and_each_part_do_what_they_say() {
        let img = image();
        let mut same = img.clone();
        ColourJitter::IDENTITY.apply(&mut same);
        assert_eq!(same, img);

        let mut swapped = img.clone();
        ColourJitter { order: [2, 1, 0], ..ColourJitter::IDENTITY }.apply(&mut swapped);
        for (a, b) in swapped.chunks_exact(3).zip(img.chunks_exact(3)) {
            assert_eq!(a, [b[2], b[1], b[0]]);
        }

        let mut bright = img.clone();
        ColourJitter { brightness: 10.0, ..ColourJitter::IDENTITY }.apply(&mut bright);
        assert!(bright.iter().zip(&img).all(|(a, b)| *a == b.saturating_add(10)));

        let mut grey = img.clone();
        ColourJitter { grey: true, ..ColourJitter::IDENTITY }.apply(&mut grey);
        assert!(grey.chunks_exact(3).all(|p| p[0] == p[1] && p[1] == p[2]));

        // Contrast keeps the mean level (up to rounding and clamping) and widens the spread.
        let mut wide = img.clone();
        ColourJitter { contrast: 1.3, ..ColourJitter::IDENTITY }.apply(&mut wide);
        let stats = |v: &[u8]| {
            let m = v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len() as f64;
            let var = v.iter().map(|&x| (f64::from(x) - m).powi(2)).sum::<f64>() / v.len() as f64;
            (m, var.sqrt())
        };
        let ((m0, s0), (m1, s1)) = (stats(&img), stats(&wide));
        assert!((m1 - m0).abs() < 4.0 && s1 > 1.15 * s0, "{m0} {s0} → {m1} {s1}");
    }
}
