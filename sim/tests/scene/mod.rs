//! Hand-built scenes shared by the integration tests: a plain palette, primitives of one
//! colour, and an episode on a one-leg route through them with no gusts.
// Each test crate uses part of this module.
#![allow(dead_code)]

use aerodpo_core::{Ned, Pose};
use aerodpo_sim::geometry::{Kind, Primitive, Shape, Texture};
use aerodpo_sim::{Difficulty, Episode, Palette, Route, Split, Streets, VehicleParams, World};
use std::sync::Arc;

/// A plain palette (no texture worth the name: tests look at geometry).
pub fn palette() -> Palette {
    Palette {
        sky_zenith: [0, 0, 200],
        sky_horizon: [200, 200, 230],
        ground: [0, 150, 0],
        road: [60, 60, 60],
        line: [250, 250, 250],
        fog_m: 300.0,
        sun: [0.0, 0.0, 1.0],
    }
}

/// A red primitive of `kind`.
pub fn prim(shape: Shape, kind: Kind) -> Primitive {
    Primitive { shape, color: [200, 0, 0], texture: Texture::Plain, kind }
}

/// A 200 m world of `prims`.
pub fn world(prims: Vec<Primitive>) -> World {
    World::from_primitives(100.0, prims, palette(), Streets::Paved)
}

/// An episode from `start` (facing north) towards `target` in a scene of `prims`, route 0
/// of `split`, with no gusts.
pub fn episode(prims: Vec<Primitive>, start: Ned, target: Ned, split: Split) -> Episode {
    let route = Route {
        id: 0,
        split,
        map: aerodpo_sim::MapId { family: aerodpo_sim::MapFamily::Downtown, seed: 0 },
        start: Pose { position: start, yaw_rad: 0.0 },
        target,
        category: aerodpo_sim::Category::from_id(0),
        on_roof: false,
        description: "a test object".into(),
        objects: vec![],
        reference: vec![start, target],
        reference_length_m: (target - start).norm(),
        difficulty: Difficulty::Easy,
    };
    let params = VehicleParams { gust_mps2: 0.0, ..Default::default() };
    Episode::with_params(Arc::new(world(prims)), Arc::new(route), params)
}
