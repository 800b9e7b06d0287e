//! Seeded synthetic observations (mosaic + hint + description) for parity checks
//! and smoke tests, drawn without the world: a sky/ground gradient front view
//! with random boxes over a top-down view of random rectangles.

use aerodpo_core::DirectionHint;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// One observation as the model sees it.
#[derive(Debug, Clone)]
pub struct Observation {
    /// RGB8 mosaic, row-major, `width × height × 3`.
    pub rgb: Vec<u8>,
    /// Width, px.
    pub width: usize,
    /// Height, px.
    pub height: usize,
    /// Direction hint.
    pub hint: aerodpo_core::DirectionHint,
    /// Object description.
    pub description: String,
}

/// Object descriptions the generator picks from.
pub const DESCRIPTIONS: &[&str] = &[
    "a red cylindrical water tank on a rooftop",
    "a blue cube next to a tall grey building",
    "a yellow billboard on the roof of a brick house",
    "a white dome between two dark towers",
    "a green umbrella in the middle of a plaza",
    "an orange crate near the corner of a parking lot",
    "a black antenna mast on top of a concrete building",
    "a striped flag pole beside a small shed",
    "a purple sphere above the gate of a park",
    "a wooden bench under a large tree",
    "a metal chimney on a flat roof",
    "a bright helipad marker on a tall tower",
];

fn fill_rect(img: &mut [u8], w: usize, x0: usize, y0: usize, x1: usize, y1: usize, c: [u8; 3]) {
    for y in y0..y1 {
        for x in x0..x1 {
            let i = (y * w + x) * 3;
            img[i..i + 3].copy_from_slice(&c);
        }
    }
}

/// A deterministic observation of side `view` px per camera view (`view × 2·view`).
pub fn random_observation(rng: &mut ChaCha8Rng, view: usize) -> Observation {
    let (w, h) = (view, 2 * view);
    let mut img = vec![0u8; w * h * 3];
    // Front view: sky gradient above a horizon, ground below.
    let horizon = rng.gen_range(view / 4..=3 * view / 4);
    let sky: [u8; 3] = [rng.gen_range(90..160), rng.gen_range(140..200), rng.gen_range(200..255)];
    for y in 0..view {
        for x in 0..w {
            let i = (y * w + x) * 3;
            let c = if y < horizon {
                let f = y as f32 / horizon.max(1) as f32;
                [(sky[0] as f32 * (1.0 - 0.3 * f)) as u8, (sky[1] as f32 * (1.0 - 0.2 * f)) as u8, sky[2]]
            } else {
                let g = 60 + ((y - horizon) * 80 / view) as u8;
                [g, g + 10, g - 10]
            };
            img[i..i + 3].copy_from_slice(&c);
        }
    }
    // Buildings (front) and roofs (down view).
    for (y_lo, y_hi) in [(0, view), (view, h)] {
        for _ in 0..rng.gen_range(2..7) {
            // Box sides in 1..=view/2 (any view size works, even tiny ones).
            let bw = rng.gen_range(1..=(view / 2).max(1));
            let bh = rng.gen_range(1..=(view / 2).max(1));
            let x0 = rng.gen_range(0..=w - bw);
            let y0 = if y_lo == 0 { horizon.saturating_sub(bh / 2) } else { rng.gen_range(y_lo..=y_hi - bh) };
            let c = [rng.gen(), rng.gen(), rng.gen()];
            fill_rect(&mut img, w, x0, y0, x0 + bw, (y0 + bh).min(y_hi), c);
        }
    }
    let hint = DirectionHint::ALL[rng.gen_range(0..DirectionHint::ALL.len())];
    let description = DESCRIPTIONS[rng.gen_range(0..DESCRIPTIONS.len())].to_string();
    Observation { rgb: img, width: w, height: h, hint, description }
}

/// `n` observations from `seed`.
pub fn observations(seed: u64, n: usize, view: usize) -> Vec<Observation> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| random_observation(&mut rng, view)).collect()
}

/// `n` observations recorded from the world: the expert's flights over `split`
/// (see `aerodpo_sim::expert_observations`), as the model sees them.
pub fn world_observations(
    split: aerodpo_sim::Split,
    n: usize,
    view: usize,
) -> Result<Vec<Observation>, aerodpo_sim::RecordError> {
    let catalog = aerodpo_sim::Catalog::new();
    Ok(aerodpo_sim::expert_observations(&catalog, split, n, view as u32)?
        .into_iter()
        .map(|o| Observation { rgb: o.rgb, width: view, height: 2 * view, hint: o.hint, description: o.description })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn observations_are_seeded_and_any_size_works() {
        let a = observations(4, 3, 96);
        let b = observations(4, 3, 96);
        assert_eq!(a[2].rgb, b[2].rgb);
        assert_ne!(a[0].rgb, a[1].rgb);
        assert_eq!(a[0].rgb.len(), 96 * 192 * 3);
        for v in [1, 2, 3, 7] {
            let o = observations(1, 5, v);
            assert_eq!(o[4].rgb.len(), v * 2 * v * 3);
        }
    }
}
