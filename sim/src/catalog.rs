//! The target catalogue: 32 categories (4 shapes × 8 colours, each with a size),
//! described in natural language, split into 24 seen and 8 unseen categories.
//!
//! Every shape and every colour occurs among both the seen and the unseen
//! categories, so Unseen Object tests new *combinations* of known words.

use crate::geometry::{Kind, Primitive, Shape, Texture};
use serde::{Deserialize, Serialize};

/// Shape of a target object.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObjectShape {
    /// A cube-shaped crate.
    Crate,
    /// A cylindrical water tank.
    Tank,
    /// A spherical buoy-like ball.
    Ball,
    /// A slender square mast.
    Mast,
}

/// Size class of a category.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObjectSize {
    /// About 1–2 m.
    Small,
    /// About 3–4 m (masts 7 m tall).
    Large,
}

/// Colour names and their sRGB values.
pub const COLOURS: [(&str, [u8; 3]); 8] = [
    ("red", [214, 40, 40]),
    ("blue", [40, 80, 220]),
    ("yellow", [240, 210, 30]),
    ("green", [40, 180, 70]),
    ("orange", [245, 130, 20]),
    ("purple", [140, 50, 170]),
    ("white", [245, 245, 245]),
    ("black", [25, 25, 28]),
];

const SHAPES: [ObjectShape; 4] = [ObjectShape::Crate, ObjectShape::Tank, ObjectShape::Ball, ObjectShape::Mast];

/// Number of categories.
pub const CATEGORY_COUNT: u16 = 32;

/// One target category.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Category {
    /// Index, `0..32`.
    pub id: u16,
    /// Shape.
    pub shape: ObjectShape,
    /// Colour index into [`COLOURS`].
    pub colour: u8,
    /// Size class.
    pub size: ObjectSize,
}

impl Category {
    /// Every category, in id order.
    pub fn all() -> Vec<Category> {
        (0..CATEGORY_COUNT).map(Category::from_id).collect()
    }

    /// The category of an id (taken modulo the count).
    pub fn from_id(id: u16) -> Category {
        let id = id % CATEGORY_COUNT;
        let shape = SHAPES[(id / 8) as usize];
        let colour = (id % 8) as u8;
        let size = if (id / 8 + id % 8).is_multiple_of(2) { ObjectSize::Large } else { ObjectSize::Small };
        Category { id, shape, colour, size }
    }

    /// Whether the category is held out for Unseen Object: one colour per shape
    /// (colours `2s, 2s+1` for shape `s`), so every word also occurs in seen ones.
    pub fn is_unseen(&self) -> bool {
        let s = (self.id / 8) as u8;
        self.colour == 2 * s || self.colour == 2 * s + 1
    }

    /// The seen categories.
    pub fn seen() -> Vec<Category> {
        Self::all().into_iter().filter(|c| !c.is_unseen()).collect()
    }

    /// The unseen categories.
    pub fn unseen() -> Vec<Category> {
        Self::all().into_iter().filter(|c| c.is_unseen()).collect()
    }

    /// Colour name.
    pub fn colour_name(&self) -> &'static str {
        COLOURS[self.colour as usize].0
    }

    /// sRGB colour.
    pub fn rgb(&self) -> [u8; 3] {
        COLOURS[self.colour as usize].1
    }

    /// Short noun phrase, e.g. `large red cylindrical water tank`.
    pub fn noun(&self) -> String {
        let size = match self.size {
            ObjectSize::Small => "small",
            ObjectSize::Large => "large",
        };
        let what = match self.shape {
            ObjectShape::Crate => "cube-shaped crate",
            ObjectShape::Tank => "cylindrical water tank",
            ObjectShape::Ball => "spherical ball",
            ObjectShape::Mast => "slender square mast",
        };
        format!("{size} {} {what}", self.colour_name())
    }

    /// The natural-language description of an instance, e.g.
    /// `a large red cylindrical water tank on a rooftop`.
    pub fn describe(&self, on_roof: bool) -> String {
        let place = if on_roof { "on a rooftop" } else { "on the ground" };
        format!("a {} {place}", self.noun())
    }

    /// Half the horizontal footprint, m.
    pub fn half_footprint(&self) -> f32 {
        let k = if self.size == ObjectSize::Large { 2.0 } else { 1.0 };
        match self.shape {
            ObjectShape::Crate => 0.8 * k,
            ObjectShape::Tank => 0.9 * k,
            ObjectShape::Ball => 0.9 * k,
            ObjectShape::Mast => 0.4 * k,
        }
    }

    /// Height, m.
    pub fn height(&self) -> f32 {
        let k = if self.size == ObjectSize::Large { 2.0 } else { 1.0 };
        match self.shape {
            ObjectShape::Crate => 1.6 * k,
            ObjectShape::Tank => 2.2 * k,
            ObjectShape::Ball => 1.8 * k,
            ObjectShape::Mast => 3.5 * k,
        }
    }

    /// The primitive of an instance standing on a surface at height `base` at `(x, y)`
    /// (z-up frame); its centre is the target position.
    pub fn primitive(&self, x: f32, y: f32, base: f32, kind: Kind) -> Primitive {
        let (r, h) = (self.half_footprint(), self.height());
        let shape = match self.shape {
            ObjectShape::Crate | ObjectShape::Mast => Shape::boxed(x - r, y - r, base, x + r, y + r, base + h),
            ObjectShape::Tank => Shape::Cylinder { center: [x, y], radius: r, z0: base, z1: base + h },
            ObjectShape::Ball => Shape::Sphere { center: [x, y, base + h / 2.0], radius: h / 2.0 },
        };
        let texture = match self.shape {
            ObjectShape::Crate => Texture::Checker,
            ObjectShape::Tank | ObjectShape::Mast => Texture::Stripes,
            ObjectShape::Ball => Texture::Plain,
        };
        Primitive { shape, color: self.rgb(), texture, kind }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn catalogue_is_split_and_every_word_is_seen() {
        assert_eq!(Category::all().len(), 32);
        let (seen, unseen) = (Category::seen(), Category::unseen());
        assert_eq!((seen.len(), unseen.len()), (24, 8));
        for u in &unseen {
            assert!(seen.iter().any(|s| s.shape == u.shape));
            assert!(seen.iter().any(|s| s.colour == u.colour));
        }
        let d: std::collections::HashSet<String> = Category::all().iter().map(|c| c.noun()).collect();
        assert_eq!(d.len(), 32, "descriptions are distinct");
        assert_eq!(Category::from_id(9).describe(true), "a large blue cylindrical water tank on a rooftop");
    }
}
