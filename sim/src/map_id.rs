//! Map identities: a family of procedural maps and a seed ([`MapId`]). The
//! world records which map it is; `mapgen` generates it.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::str::FromStr;

/// A family of maps (layout statistics and palette).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MapFamily {
    /// Dense grid of towers.
    Downtown,
    /// Low houses, trees, fences and poles.
    Suburb,
    /// Warehouses, chimneys, tanks, pipe bridges, cranes.
    Industrial,
    /// Held out: irregular narrow alleys, arches and bell towers.
    OldTown,
}

impl MapFamily {
    /// Every family.
    pub const ALL: [MapFamily; 4] = [MapFamily::Downtown, MapFamily::Suburb, MapFamily::Industrial, MapFamily::OldTown];
    /// The families of training and the Seen splits.
    pub const SEEN: [MapFamily; 3] = [MapFamily::Downtown, MapFamily::Suburb, MapFamily::Industrial];

    /// The name used in text and JSON.
    pub const fn name(self) -> &'static str {
        match self {
            MapFamily::Downtown => "downtown",
            MapFamily::Suburb => "suburb",
            MapFamily::Industrial => "industrial",
            MapFamily::OldTown => "old-town",
        }
    }

    /// Half the side of the square maps of this family, m.
    pub const fn half_size(self) -> f32 {
        match self {
            MapFamily::Downtown => 200.0,
            MapFamily::Suburb | MapFamily::Industrial => 225.0,
            MapFamily::OldTown => 175.0,
        }
    }

    /// Start altitudes of routes in this family, m above ground.
    pub const fn start_altitude(self) -> (f32, f32) {
        match self {
            MapFamily::Downtown => (10.0, 24.0),
            MapFamily::Suburb => (6.0, 14.0),
            MapFamily::Industrial => (8.0, 18.0),
            MapFamily::OldTown => (8.0, 18.0),
        }
    }
}

impl fmt::Display for MapFamily {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown family name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown map family {0:?}; valid: downtown, suburb, industrial, old-town")]
pub struct UnknownFamily(pub String);

impl FromStr for MapFamily {
    type Err = UnknownFamily;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        MapFamily::ALL.into_iter().find(|f| f.name() == s).ok_or_else(|| UnknownFamily(s.to_string()))
    }
}

/// One map: a family and a seed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct MapId {
    /// The family.
    pub family: MapFamily,
    /// The seed.
    pub seed: u64,
}

impl fmt::Display for MapId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}-{}", self.family, self.seed)
    }
}
