//! Observations recorded from the world: the expert flies routes of a split and
//! every few steps the mosaic it sees is kept, with the hint and description the
//! policy would get there. A fixed, deterministic set for a given split and
//! count — what parity checks and quantization reports compare models on.

use crate::episode::Episode;
use crate::pilot::{Expert, Pilot};
use crate::render::RenderError;
use crate::routes::{Catalog, RouteError, Split};
use aerodpo_core::DirectionHint;

/// Keep every this many steps of each flight.
pub const RECORD_STRIDE: u32 = 3;
/// Keep at most this many observations per route.
pub const RECORD_PER_ROUTE: usize = 8;

/// One recorded observation.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedObservation {
    /// RGB8 mosaic (front over down), `view × 2·view`.
    pub rgb: Vec<u8>,
    /// View size, px.
    pub view: u32,
    /// The fuzzy direction at that state.
    pub hint: DirectionHint,
    /// The target description.
    pub description: String,
    /// Route index and step it was recorded at.
    pub route: u32,
    /// Step within the route.
    pub step: u32,
}

/// Why observations could not be recorded.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    /// A route could not be made.
    #[error(transparent)]
    Route(#[from] RouteError),
    /// Rendering failed (e.g. a view size of 0).
    #[error(transparent)]
    Render(#[from] RenderError),
    /// The expert failed.
    #[error("the expert failed on route {route} of {split}: {source}")]
    Expert {
        /// Split.
        split: Split,
        /// Route.
        route: u32,
        /// Its error.
        source: anyhow::Error,
    },
}

/// Records `n` observations of `view`-pixel views from the expert's flights over
/// routes `0, 1, …` of `split` (wrapping around the split if needed).
pub fn expert_observations(
    catalog: &Catalog,
    split: Split,
    n: usize,
    view: u32,
) -> Result<Vec<RecordedObservation>, RecordError> {
    let mut out = Vec::with_capacity(n);
    let mut rgb = vec![0u8; view as usize * view as usize * 2 * 3];
    let mut i = 0u32;
    while out.len() < n {
        let index = i % split.len();
        let route = catalog.route(split, index)?;
        let mut ep = Episode::new(catalog.world(route.map), route);
        let mut expert = Expert::new();
        expert.reset(&ep);
        let mut kept = 0;
        while !ep.is_done() && out.len() < n && kept < RECORD_PER_ROUTE {
            if ep.steps().is_multiple_of(RECORD_STRIDE) {
                ep.render(view, &mut rgb, None)?;
                out.push(RecordedObservation {
                    rgb: rgb.clone(),
                    view,
                    hint: ep.hint(),
                    description: ep.description().to_string(),
                    route: index,
                    step: ep.steps(),
                });
                kept += 1;
            }
            let d = expert.decide(&ep).map_err(|source| RecordError::Expert { split, route: index, source })?;
            ep.step(&d);
        }
        i += 1;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recording_is_deterministic_and_varied() {
        let c = Catalog::new();
        let a = expert_observations(&c, Split::Seen, 12, 16).unwrap();
        let b = expert_observations(&c, Split::Seen, 12, 16).unwrap();
        assert_eq!(a, b);
        assert_eq!(a.len(), 12);
        assert!(a.iter().all(|o| o.rgb.len() == 16 * 32 * 3));
        assert!(a.windows(2).any(|w| w[0].rgb != w[1].rgb));
        assert!(a.iter().map(|o| o.route).max().unwrap() >= 1, "spans several routes");
        assert!(expert_observations(&c, Split::Seen, 1, 0).is_err());
    }
}
