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

impl Observation {
    /// What the model sees in `ep` now: its mosaic rendered at `view` px per
    /// camera view, with the episode's hint and description.
    pub fn of_episode(ep: &aerodpo_sim::Episode, view: u32) -> Result<Self, aerodpo_sim::RenderError> {
        let mut rgb = vec![0u8; (view * 2 * view * 3) as usize];
        ep.render(view, &mut rgb, None)?;
        Ok(Observation {
            rgb,
            width: view as usize,
            height: 2 * view as usize,
            hint: ep.hint(),
            description: ep.description().to_string(),
        })
    }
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

/// Which camera view of the mosaic a [`SquareTask`] draws its square in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MosaicView {
    /// The upper half (front camera).
    Front,
    /// The lower half (down camera).
    Down,
}

/// A synthetic check of the image pathway alone: plain grey mosaics with one
/// coloured square in one of the 3 × 3 cells of a view, answered by the cell
/// as an action text `FF DD YY` (column and row as the bins 00 / 49 / 98, and
/// the view: 49 when the task fixes it, else 00 front / 98 down). The prompt is
/// the same for every sample (no hint, one description), so only the image
/// tells the answer: chance is one over [`SquareTask::answers`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SquareTask {
    /// Side of one camera view, px.
    pub view: usize,
    /// Smallest side of the square, px.
    pub min_square: usize,
    /// Largest side of the square, px (at most a third of the view is drawn).
    pub max_square: usize,
    /// The view the square is in; `None`: either, drawn per sample.
    pub in_view: Option<MosaicView>,
    /// Draw the square's colour per sample from a palette (else always red).
    pub any_colour: bool,
    /// Squares of other colours in other cells; the description then names
    /// the colour of the one asked about (grounding the text in the image).
    pub distractors: usize,
}

const SQUARE_PALETTE: [([u8; 3], &str); 6] = [
    ([220, 30, 30], "red"),
    ([30, 200, 40], "green"),
    ([40, 60, 230], "blue"),
    ([235, 220, 30], "yellow"),
    ([220, 40, 220], "magenta"),
    ([245, 245, 245], "white"),
];
const BINS3: [&str; 3] = ["00", "49", "98"];

impl SquareTask {
    /// The description every sample carries.
    pub const DESCRIPTION: &'static str = "a coloured square";

    /// A red square of side `square` px, always in `in_view`.
    pub fn fixed(view: usize, square: usize, in_view: MosaicView) -> Self {
        SquareTask {
            view,
            min_square: square,
            max_square: square,
            in_view: Some(in_view),
            any_colour: false,
            distractors: 0,
        }
    }

    /// Every answer of the task, indexed as [`SquareTask::sample`] returns them.
    pub fn answers(&self) -> Vec<String> {
        let views: &[&str] = if self.in_view.is_some() { &["49"] } else { &["00", "98"] };
        views
            .iter()
            .flat_map(|v| (0..9).map(move |cell| format!("{} {} {v}", BINS3[cell % 3], BINS3[cell / 3])))
            .collect()
    }

    /// One sample and the index of its answer: grey level, view, cell, size,
    /// colour and the square's place in the cell all drawn from `rng`; with
    /// distractors, the description names the colour of the square asked
    /// about and the others have other colours and other cells.
    pub fn sample(&self, rng: &mut ChaCha8Rng) -> (Observation, usize) {
        let (w, h) = (self.view, 2 * self.view);
        let grey: u8 = rng.gen_range(90..150);
        let mut rgb = vec![grey; w * h * 3];
        let span = self.view / 3;
        let draw = |rgb: &mut [u8], slot: usize, colour: [u8; 3], rng: &mut ChaCha8Rng| {
            let (down, cell) = (slot >= 9, slot % 9);
            let (row, col) = (cell / 3, cell % 3);
            let side = rng.gen_range(self.min_square.min(self.max_square)..=self.max_square).clamp(1, span.max(1));
            let x0 = col * span + rng.gen_range(0..=span.saturating_sub(side));
            let y0 = row * span + rng.gen_range(0..=span.saturating_sub(side)) + if down { self.view } else { 0 };
            fill_rect(rgb, w, x0, y0, (x0 + side).min(w), (y0 + side).min(h), colour);
        };
        let slots: Vec<usize> = match self.in_view {
            Some(MosaicView::Front) => (0..9).collect(),
            Some(MosaicView::Down) => (9..18).collect(),
            None => (0..18).collect(),
        };
        let slot = slots[rng.gen_range(0..slots.len())];
        let pick = if self.any_colour || self.distractors > 0 { rng.gen_range(0..SQUARE_PALETTE.len()) } else { 0 };
        draw(&mut rgb, slot, SQUARE_PALETTE[pick].0, rng);
        let others = self.distractors.min(SQUARE_PALETTE.len() - 1).min(slots.len() - 1);
        let (mut free_slots, mut free_colours): (Vec<usize>, Vec<usize>) = (
            slots.iter().copied().filter(|&s| s != slot).collect(),
            (0..SQUARE_PALETTE.len()).filter(|&c| c != pick).collect(),
        );
        for _ in 0..others {
            let s = free_slots.swap_remove(rng.gen_range(0..free_slots.len()));
            let c = free_colours.swap_remove(rng.gen_range(0..free_colours.len()));
            draw(&mut rgb, s, SQUARE_PALETTE[c].0, rng);
        }
        let description = if self.distractors > 0 {
            format!("a {} square", SQUARE_PALETTE[pick].1)
        } else {
            Self::DESCRIPTION.into()
        };
        let obs = Observation { rgb, width: w, height: h, hint: DirectionHint::Here, description };
        let index = if self.in_view.is_none() { slot } else { slot % 9 };
        (obs, index)
    }

    /// `n` samples with their answer texts (a training batch).
    pub fn batch(&self, rng: &mut ChaCha8Rng, n: usize) -> (Vec<Observation>, Vec<String>) {
        let answers = self.answers();
        (0..n).map(|_| self.sample(rng)).map(|(o, i)| (o, answers[i].clone())).unzip()
    }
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

    #[test]
    fn square_task_draws_one_square_in_the_answered_cell() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let both =
            SquareTask { view: 96, min_square: 4, max_square: 16, in_view: None, any_colour: true, distractors: 0 };
        for t in [SquareTask::fixed(96, 6, MosaicView::Front), SquareTask::fixed(96, 6, MosaicView::Down), both] {
            let answers = t.answers();
            assert_eq!(answers.len(), if t.in_view.is_some() { 9 } else { 18 });
            for _ in 0..60 {
                let (o, i) = t.sample(&mut rng);
                let grey = o
                    .rgb
                    .chunks(3)
                    .find(|c| c[0] == c[1] && c[1] == c[2] && (90..150).contains(&c[0]))
                    .unwrap()
                    .to_vec();
                let px: Vec<(usize, usize)> = (0..o.width * o.height)
                    .filter(|p| o.rgb[p * 3..p * 3 + 3] != grey[..])
                    .map(|p| (p % o.width, p / o.width))
                    .collect();
                let side = (px.len() as f64).sqrt() as usize;
                assert_eq!(side * side, px.len(), "one square");
                assert!((t.min_square..=t.max_square).contains(&side));
                let (x, y) = px[0];
                let down = y >= 96;
                assert_eq!(t.in_view.map(|v| v == MosaicView::Down).unwrap_or(down), down);
                let cell = ((y % 96) / 32) * 3 + x / 32;
                let want = if t.in_view.is_none() && down { 9 + cell } else { cell };
                assert_eq!(i, want);
                let d: aerodpo_core::Decision = answers[i].parse().unwrap();
                assert!(!d.land);
            }
        }
        // With distractors: three squares of three colours in three slots; the
        // one the description names is at the answered slot.
        let ground = SquareTask { distractors: 2, ..both };
        for _ in 0..60 {
            let (o, i) = ground.sample(&mut rng);
            let name = o.description.strip_prefix("a ").and_then(|d| d.strip_suffix(" square")).unwrap();
            let colour = SQUARE_PALETTE.iter().find(|c| c.1 == name).unwrap().0;
            let coloured: std::collections::BTreeSet<[u8; 3]> = o
                .rgb
                .chunks(3)
                .filter(|c| SQUARE_PALETTE.iter().any(|p| p.0 == **c))
                .map(|c| [c[0], c[1], c[2]])
                .collect();
            assert_eq!(coloured.len(), 3);
            let p = (0..o.width * o.height).find(|p| o.rgb[p * 3..p * 3 + 3] == colour).unwrap();
            let (x, y) = (p % o.width, p / o.width);
            assert_eq!(usize::from(y >= 96) * 9 + ((y % 96) / 32) * 3 + x / 32, i);
        }
        assert_eq!(SquareTask::fixed(96, 6, MosaicView::Front).answers()[5], "98 49 49");
        assert_eq!(both.answers()[9 + 7], "49 98 98");
    }
}
