//! Procedural city maps: four families, each a deterministic function of a seed.
//!
//! Why ~620 lines: the four family generators share one geometry builder and its street,
//! block and furniture helpers; each family is one function of ~100 lines.
//!
//! | family | across | layout | what makes it hard |
//! |---|---|---|---|
//! | `downtown` | 400 m | 60 m street grid, towers 8–85 m | tall blocks, skybridges, lamp arms, roof antennas |
//! | `suburb` | 450 m | 50 m grid, low houses | many trees, fences, power poles, water towers |
//! | `industrial` | 450 m | 90 m grid, warehouses | chimneys, tanks, pipe bridges, crane jibs, walls |
//! | `old-town` | 350 m | no grid: narrow irregular alleys | dense mid-height houses, arches, bell towers, squares full of trees |
//!
//! The first three are used for training and the Seen splits; `old-town` (other layout
//! statistics and palette) is held out for Unseen Map.

use crate::geometry::{Kind, Primitive, Shape, Texture};
use crate::world::{Palette, Streets, World};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub use crate::map_id::{MapFamily, MapId, UnknownFamily};

impl MapId {
    /// Generates the world of this map (deterministic; a few milliseconds).
    pub fn generate(self) -> World {
        let salt = match self.family {
            MapFamily::Downtown => 0x0D0E_0001,
            MapFamily::Suburb => 0x5AB0_0002,
            MapFamily::Industrial => 0x1DD5_0003,
            MapFamily::OldTown => 0x01D7_0004,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(self.seed ^ (salt << 20));
        let mut g = Gen { prims: Vec::new(), half: self.family.half_size() };
        let (palette, streets) = match self.family {
            MapFamily::Downtown => downtown(&mut g, &mut rng),
            MapFamily::Suburb => suburb(&mut g, &mut rng),
            MapFamily::Industrial => industrial(&mut g, &mut rng),
            MapFamily::OldTown => old_town(&mut g, &mut rng),
        };
        World::build(Some(self), g.half, g.prims, palette, streets)
    }
}

struct Gen {
    prims: Vec<Primitive>,
    half: f32,
}

impl Gen {
    fn push(&mut self, shape: Shape, color: [u8; 3], texture: Texture, kind: Kind) {
        self.prims.push(Primitive { shape, color, texture, kind });
    }
    fn inside(&self, x: f32, y: f32, margin: f32) -> bool {
        x.abs() <= self.half - margin && y.abs() <= self.half - margin
    }
    #[allow(clippy::too_many_arguments)]
    fn bx(&mut self, x0: f32, y0: f32, z0: f32, x1: f32, y1: f32, z1: f32, c: [u8; 3], t: Texture, k: Kind) {
        self.push(Shape::boxed(x0, y0, z0, x1, y1, z1), c, t, k);
    }
    #[allow(clippy::too_many_arguments)]
    fn cyl(&mut self, x: f32, y: f32, r: f32, z0: f32, z1: f32, c: [u8; 3], t: Texture, k: Kind) {
        self.push(Shape::Cylinder { center: [x, y], radius: r, z0, z1 }, c, t, k);
    }
    fn tree(&mut self, rng: &mut ChaCha8Rng, x: f32, y: f32, scale: f32, leaf: [u8; 3]) {
        let trunk_h = rng.gen_range(2.5..5.0) * scale;
        let r = rng.gen_range(1.8..3.5) * scale;
        self.cyl(x, y, 0.25 * scale.max(1.0), 0.0, trunk_h + r * 0.5, [92, 66, 44], Texture::Plain, Kind::Trunk);
        let jitter = |rng: &mut ChaCha8Rng, c: u8| c.saturating_add(rng.gen_range(0..24));
        let col = [jitter(rng, leaf[0]), jitter(rng, leaf[1]), jitter(rng, leaf[2])];
        self.push(Shape::Sphere { center: [x, y, trunk_h + r], radius: r }, col, Texture::Foliage, Kind::Canopy);
    }
    /// A pole with an arm reaching `arm` metres towards `(dx, dy)` at its top.
    #[allow(clippy::too_many_arguments)]
    fn pole(&mut self, x: f32, y: f32, r: f32, h: f32, arm: f32, dx: f32, dy: f32, c: [u8; 3]) {
        self.cyl(x, y, r, 0.0, h, c, Texture::Stripes, Kind::Pole);
        if arm > 0.0 {
            let (ex, ey) = (x + dx * arm, y + dy * arm);
            let w = 0.12;
            self.bx(
                x.min(ex) - w,
                y.min(ey) - w,
                h - 0.4,
                x.max(ex) + w,
                y.max(ey) + w,
                h - 0.1,
                c,
                Texture::Plain,
                Kind::Overhang,
            );
        }
    }
}

fn pick<T: Copy>(rng: &mut ChaCha8Rng, xs: &[T]) -> T {
    xs[rng.gen_range(0..xs.len())]
}

/// Street centre lines of a grid inside the map.
fn grid_lines(half: f32, pitch: f32) -> Vec<f32> {
    let k = (half / pitch).floor() as i32;
    (-k..=k).map(|i| i as f32 * pitch).collect()
}

fn downtown(g: &mut Gen, rng: &mut ChaCha8Rng) -> (Palette, Streets) {
    let (pitch, width) = (60.0, 18.0);
    let facades: [[u8; 3]; 5] = [[150, 156, 166], [120, 130, 150], [176, 170, 160], [96, 104, 118], [190, 186, 178]];
    let lines = grid_lines(g.half, pitch);
    let mut block_min_h = std::collections::HashMap::new();
    for w in lines.windows(2) {
        for v in lines.windows(2) {
            let (bx0, bx1) = (w[0] + width / 2.0, w[1] - width / 2.0);
            let (by0, by1) = (v[0] + width / 2.0, v[1] - width / 2.0);
            let key = ((w[0] / pitch) as i32, (v[0] / pitch) as i32);
            if rng.gen_bool(0.12) {
                // A plaza: trees, a fountain, lamps.
                for _ in 0..rng.gen_range(5..10) {
                    let (x, y) = (rng.gen_range(bx0 + 3.0..bx1 - 3.0), rng.gen_range(by0 + 3.0..by1 - 3.0));
                    g.tree(rng, x, y, 1.2, [52, 110, 48]);
                }
                g.cyl(
                    (bx0 + bx1) / 2.0,
                    (by0 + by1) / 2.0,
                    3.0,
                    0.0,
                    1.2,
                    [170, 170, 175],
                    Texture::Plain,
                    Kind::Building,
                );
                block_min_h.insert(key, 0.0f32);
                continue;
            }
            let nx = rng.gen_range(1..=2);
            let ny = rng.gen_range(1..=2);
            let mut min_h = f32::INFINITY;
            for i in 0..nx {
                for j in 0..ny {
                    let lw = (bx1 - bx0) / nx as f32;
                    let lh = (by1 - by0) / ny as f32;
                    let (x0, x1) = (bx0 + i as f32 * lw + 1.5, bx0 + (i + 1) as f32 * lw - 1.5);
                    let (y0, y1) = (by0 + j as f32 * lh + 1.5, by0 + (j + 1) as f32 * lh - 1.5);
                    let u: f64 = rng.gen();
                    let h = if u < 0.25 {
                        rng.gen_range(8.0..16.0)
                    } else if u < 0.75 {
                        rng.gen_range(18.0..45.0)
                    } else {
                        rng.gen_range(50.0..85.0)
                    };
                    let c = pick(rng, &facades);
                    if h > 30.0 && rng.gen_bool(0.4) {
                        // A podium with a narrower tower on it.
                        let ph = rng.gen_range(8.0..14.0);
                        g.bx(x0, y0, 0.0, x1, y1, ph, c, Texture::Facade, Kind::Building);
                        let (mx, my) = ((x1 - x0) * 0.2, (y1 - y0) * 0.2);
                        g.bx(x0 + mx, y0 + my, ph, x1 - mx, y1 - my, h, c, Texture::Facade, Kind::Building);
                    } else {
                        g.bx(x0, y0, 0.0, x1, y1, h, c, Texture::Facade, Kind::Building);
                    }
                    if h > 45.0 && rng.gen_bool(0.35) {
                        let (ax, ay) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
                        g.cyl(
                            ax,
                            ay,
                            0.3,
                            h,
                            h + rng.gen_range(8.0..16.0),
                            [200, 60, 50],
                            Texture::Stripes,
                            Kind::Pole,
                        );
                    }
                    min_h = min_h.min(h);
                }
            }
            block_min_h.insert(key, min_h);
        }
    }
    // Skybridges between facing blocks (pass under or over them).
    for w in lines.windows(2) {
        for v in lines.windows(2) {
            let key = ((w[0] / pitch) as i32, (v[0] / pitch) as i32);
            let Some(&h0) = block_min_h.get(&key) else { continue };
            for (dk, along_x) in [((1, 0), true), ((0, 1), false)] {
                let Some(&h1) = block_min_h.get(&(key.0 + dk.0, key.1 + dk.1)) else { continue };
                if !rng.gen_bool(0.2) {
                    continue;
                }
                let z0: f32 = rng.gen_range(10.0..26.0);
                let z1 = z0 + 3.0;
                if h0.min(h1) < z1 + 2.0 {
                    continue;
                }
                let mid = if along_x { (v[0] + v[1]) / 2.0 } else { (w[0] + w[1]) / 2.0 };
                let street = if along_x { w[1] } else { v[1] };
                let off = rng.gen_range(-8.0..8.0);
                let c = [130, 140, 150];
                if along_x {
                    g.bx(
                        street - width / 2.0 - 3.0,
                        mid + off - 2.0,
                        z0,
                        street + width / 2.0 + 3.0,
                        mid + off + 2.0,
                        z1,
                        c,
                        Texture::Checker,
                        Kind::Overhang,
                    );
                } else {
                    g.bx(
                        mid + off - 2.0,
                        street - width / 2.0 - 3.0,
                        z0,
                        mid + off + 2.0,
                        street + width / 2.0 + 3.0,
                        z1,
                        c,
                        Texture::Checker,
                        Kind::Overhang,
                    );
                }
            }
        }
    }
    // Street lamps with arms over the road.
    street_poles(g, rng, &lines, width, 30.0, (0.15, 7.0, 9.0, 2.5), [70, 72, 78]);
    (
        Palette {
            sky_zenith: [70, 120, 200],
            sky_horizon: [185, 205, 225],
            ground: [110, 112, 108],
            road: [62, 64, 68],
            line: [220, 220, 210],
            fog_m: 260.0,
            sun: norm3([0.35, 0.45, 0.82]),
        },
        Streets::Grid { pitch, width, origin: 0.0 },
    )
}

/// Poles along both sides of every street, arms reaching over the road.
fn street_poles(
    g: &mut Gen,
    rng: &mut ChaCha8Rng,
    lines: &[f32],
    width: f32,
    spacing: f32,
    (r, h0, h1, arm): (f32, f32, f32, f32),
    c: [u8; 3],
) {
    let half = g.half;
    for &l in lines {
        let mut s = -half + rng.gen_range(5.0..spacing);
        while s < half - 5.0 {
            for side in [-1.0f32, 1.0] {
                if rng.gen_bool(0.7) {
                    let off = l + side * (width / 2.0 - 1.0);
                    let h = rng.gen_range(h0..h1);
                    // Skip the crossings so poles stand on pavements, not mid-junction.
                    let near_cross = lines.iter().any(|&m| (s - m).abs() < width / 2.0 + 1.0);
                    if !near_cross {
                        if g.inside(off, s, 2.0) {
                            g.pole(off, s, r, h, arm, -side, 0.0, c);
                        }
                        if g.inside(s, off, 2.0) {
                            g.pole(s, off, r, h, arm, 0.0, -side, c);
                        }
                    }
                }
            }
            s += spacing * rng.gen_range(0.8..1.2);
        }
    }
}

fn suburb(g: &mut Gen, rng: &mut ChaCha8Rng) -> (Palette, Streets) {
    let (pitch, width) = (50.0, 12.0);
    let walls: [[u8; 3]; 5] = [[222, 210, 188], [200, 170, 150], [236, 230, 220], [180, 196, 210], [214, 196, 150]];
    let lines = grid_lines(g.half, pitch);
    for w in lines.windows(2) {
        for v in lines.windows(2) {
            let (bx0, bx1) = (w[0] + width / 2.0, w[1] - width / 2.0);
            let (by0, by1) = (v[0] + width / 2.0, v[1] - width / 2.0);
            let (cx, cy) = ((bx0 + bx1) / 2.0, (by0 + by1) / 2.0);
            if rng.gen_bool(0.08) {
                // A park with a water tower: a tank on a single leg (fly under or over it).
                for _ in 0..rng.gen_range(8..14) {
                    let (x, y) = (rng.gen_range(bx0 + 2.0..bx1 - 2.0), rng.gen_range(by0 + 2.0..by1 - 2.0));
                    if (x - cx).hypot(y - cy) > 7.0 {
                        g.tree(rng, x, y, 1.3, [48, 120, 40]);
                    }
                }
                let z0 = rng.gen_range(16.0..22.0);
                g.cyl(cx, cy, 1.2, 0.0, z0, [150, 150, 150], Texture::Stripes, Kind::Pole);
                g.cyl(cx, cy, 5.0, z0, z0 + 7.0, [200, 205, 210], Texture::Stripes, Kind::Tank);
                continue;
            }
            // Four lots, one house each; trees in the yards.
            let mut houses = Vec::new();
            for (qx, qy) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                let lx0 = if qx == 0 { bx0 } else { cx };
                let ly0 = if qy == 0 { by0 } else { cy };
                let (lw, lh) = ((bx1 - bx0) / 2.0, (by1 - by0) / 2.0);
                let (hw, hl) = (rng.gen_range(7.0..11.0f32).min(lw - 3.0), rng.gen_range(7.0..11.0f32).min(lh - 3.0));
                let x0 = lx0 + rng.gen_range(1.5..(lw - hw - 1.5).max(1.6));
                let y0 = ly0 + rng.gen_range(1.5..(lh - hl - 1.5).max(1.6));
                let h = if rng.gen_bool(0.1) { rng.gen_range(14.0..24.0) } else { rng.gen_range(5.0..9.0) };
                let c = pick(rng, &walls);
                g.bx(x0, y0, 0.0, x0 + hw, y0 + hl, h, c, Texture::Facade, Kind::Building);
                if h < 10.0 {
                    // A chimney on the roof.
                    g.bx(
                        x0 + 1.0,
                        y0 + 1.0,
                        h,
                        x0 + 2.0,
                        y0 + 2.0,
                        h + 1.5,
                        [140, 80, 60],
                        Texture::Checker,
                        Kind::Building,
                    );
                }
                houses.push((x0 - 1.0, y0 - 1.0, x0 + hw + 1.0, y0 + hl + 1.0));
            }
            for _ in 0..rng.gen_range(3..8) {
                let (x, y) = (rng.gen_range(bx0 + 2.0..bx1 - 2.0), rng.gen_range(by0 + 2.0..by1 - 2.0));
                if houses.iter().all(|&(a, b, c, d)| x < a - 3.0 || x > c + 3.0 || y < b - 3.0 || y > d + 3.0) {
                    g.tree(rng, x, y, 1.0, [60, 128, 50]);
                }
            }
            // Fences on some block sides.
            let fc = [170, 150, 120];
            if rng.gen_bool(0.5) {
                g.bx(bx0, by0, 0.0, bx1, by0 + 0.25, 1.8, fc, Texture::Checker, Kind::Wall);
            }
            if rng.gen_bool(0.5) {
                g.bx(bx0, by0, 0.0, bx0 + 0.25, by1, 1.8, fc, Texture::Checker, Kind::Wall);
            }
        }
    }
    // Street trees and power poles with cross arms.
    for &l in &lines {
        let mut s = -g.half + rng.gen_range(4.0..20.0);
        while s < g.half - 4.0 {
            let near_cross = lines.iter().any(|&m| (s - m).abs() < width / 2.0 + 2.0);
            if !near_cross && rng.gen_bool(0.5) {
                let off = l + width / 2.0 - 1.0;
                if g.inside(off, s, 3.0) {
                    g.tree(rng, off, s, 0.9, [70, 130, 56]);
                }
            }
            s += rng.gen_range(12.0..24.0);
        }
    }
    street_poles(g, rng, &lines, width, 35.0, (0.18, 9.0, 11.0, 2.0), [110, 90, 70]);
    (
        Palette {
            sky_zenith: [90, 140, 215],
            sky_horizon: [200, 215, 230],
            ground: [96, 140, 70],
            road: [80, 80, 84],
            line: [230, 226, 200],
            fog_m: 240.0,
            sun: norm3([0.5, 0.2, 0.84]),
        },
        Streets::Grid { pitch, width, origin: 0.0 },
    )
}

fn industrial(g: &mut Gen, rng: &mut ChaCha8Rng) -> (Palette, Streets) {
    let (pitch, width) = (90.0, 20.0);
    let sheds: [[u8; 3]; 4] = [[150, 130, 110], [120, 128, 120], [170, 160, 140], [110, 115, 130]];
    let lines = grid_lines(g.half, pitch);
    for w in lines.windows(2) {
        for v in lines.windows(2) {
            let (bx0, bx1) = (w[0] + width / 2.0, w[1] - width / 2.0);
            let (by0, by1) = (v[0] + width / 2.0, v[1] - width / 2.0);
            let (cx, cy) = ((bx0 + bx1) / 2.0, (by0 + by1) / 2.0);
            // Warehouses in one half, tanks/chimneys in the other.
            let split_x = rng.gen_bool(0.5);
            let h = rng.gen_range(8.0..18.0);
            let c = pick(rng, &sheds);
            if split_x {
                g.bx(bx0 + 3.0, by0 + 3.0, 0.0, cx - 2.0, by1 - 3.0, h, c, Texture::Facade, Kind::Building);
            } else {
                g.bx(bx0 + 3.0, by0 + 3.0, 0.0, bx1 - 3.0, cy - 2.0, h, c, Texture::Facade, Kind::Building);
            }
            let (ox0, oy0, ox1, oy1) = if split_x {
                (cx + 2.0, by0 + 3.0, bx1 - 3.0, by1 - 3.0)
            } else {
                (bx0 + 3.0, cy + 2.0, bx1 - 3.0, by1 - 3.0)
            };
            let n_tanks = rng.gen_range(1..4);
            for _ in 0..n_tanks {
                let r = rng.gen_range(4.0..8.0f32);
                if ox1 - ox0 > 2.0 * r + 2.0 && oy1 - oy0 > 2.0 * r + 2.0 {
                    let (x, y) = (rng.gen_range(ox0 + r..ox1 - r), rng.gen_range(oy0 + r..oy1 - r));
                    g.cyl(x, y, r, 0.0, rng.gen_range(8.0..16.0), [196, 196, 190], Texture::Stripes, Kind::Tank);
                }
            }
            if rng.gen_bool(0.6) {
                let (x, y) = (rng.gen_range(ox0 + 2.0..ox1 - 2.0), rng.gen_range(oy0 + 2.0..oy1 - 2.0));
                g.cyl(
                    x,
                    y,
                    rng.gen_range(1.5..2.5),
                    0.0,
                    rng.gen_range(30.0..65.0),
                    [160, 70, 60],
                    Texture::Stripes,
                    Kind::Pole,
                );
            }
            if rng.gen_bool(0.25) {
                // A crane: tower and a long jib at its top.
                let (x, y) = (rng.gen_range(bx0 + 4.0..bx1 - 4.0), rng.gen_range(by0 + 4.0..by1 - 4.0));
                let th = rng.gen_range(32.0..48.0);
                let yc = [230, 180, 30];
                g.bx(x - 0.8, y - 0.8, 0.0, x + 0.8, y + 0.8, th, yc, Texture::Stripes, Kind::Pole);
                let len = rng.gen_range(18.0..30.0);
                if rng.gen_bool(0.5) {
                    g.bx(x - 6.0, y - 0.7, th - 1.5, x + len, y + 0.7, th, yc, Texture::Stripes, Kind::Overhang);
                } else {
                    g.bx(x - 0.7, y - 6.0, th - 1.5, x + 0.7, y + len, th, yc, Texture::Stripes, Kind::Overhang);
                }
            }
            // Perimeter walls with a gate gap.
            let wc = [150, 150, 145];
            let gate = rng.gen_range(by0 + 10.0..by1 - 10.0);
            g.bx(bx0, by0, 0.0, bx0 + 0.4, gate - 4.0, 3.0, wc, Texture::Checker, Kind::Wall);
            g.bx(bx0, gate + 4.0, 0.0, bx0 + 0.4, by1, 3.0, wc, Texture::Checker, Kind::Wall);
            g.bx(bx1 - 0.4, by0, 0.0, bx1, by1, 3.0, wc, Texture::Checker, Kind::Wall);
        }
    }
    // Pipe bridges across streets.
    for &l in &lines {
        for v in lines.windows(2) {
            if rng.gen_bool(0.35) {
                let s = rng.gen_range(v[0] + width..v[1] - width);
                let z0 = rng.gen_range(5.0..10.0);
                let c = [120, 120, 130];
                if rng.gen_bool(0.5) {
                    g.bx(
                        l - width / 2.0 - 2.0,
                        s - 1.0,
                        z0,
                        l + width / 2.0 + 2.0,
                        s + 1.0,
                        z0 + 1.5,
                        c,
                        Texture::Stripes,
                        Kind::Overhang,
                    );
                } else {
                    g.bx(
                        s - 1.0,
                        l - width / 2.0 - 2.0,
                        z0,
                        s + 1.0,
                        l + width / 2.0 + 2.0,
                        z0 + 1.5,
                        c,
                        Texture::Stripes,
                        Kind::Overhang,
                    );
                }
            }
        }
    }
    street_poles(g, rng, &lines, width, 40.0, (0.2, 10.0, 14.0, 3.0), [90, 90, 96]);
    (
        Palette {
            sky_zenith: [120, 140, 170],
            sky_horizon: [200, 200, 196],
            ground: [128, 118, 100],
            road: [70, 70, 70],
            line: [240, 210, 60],
            fog_m: 220.0,
            sun: norm3([-0.3, 0.5, 0.81]),
        },
        Streets::Grid { pitch, width, origin: 0.0 },
    )
}

fn old_town(g: &mut Gen, rng: &mut ChaCha8Rng) -> (Palette, Streets) {
    let plaster: [[u8; 3]; 6] =
        [[200, 120, 80], [214, 170, 100], [190, 96, 70], [226, 196, 140], [170, 110, 90], [236, 214, 170]];
    let half = g.half;
    // Squares kept free of houses.
    let squares: Vec<(f32, f32, f32)> = (0..5)
        .map(|_| {
            (
                rng.gen_range(-half + 40.0..half - 40.0),
                rng.gen_range(-half + 40.0..half - 40.0),
                rng.gen_range(16.0..26.0),
            )
        })
        .collect();
    let mut houses: Vec<(f32, f32, f32, f32, f32)> = Vec::new();
    for _ in 0..2500 {
        let (w, l) = (rng.gen_range(8.0..22.0f32), rng.gen_range(8.0..22.0f32));
        let (x0, y0) = (rng.gen_range(-half + 4.0..half - 4.0 - w), rng.gen_range(-half + 4.0..half - 4.0 - l));
        let gap = rng.gen_range(4.0..8.0);
        let (x1, y1) = (x0 + w, y0 + l);
        let clash = houses.iter().any(|&(a, b, c, d, _)| x0 < c + gap && x1 > a - gap && y0 < d + gap && y1 > b - gap);
        let in_square = squares.iter().any(|&(sx, sy, sr)| {
            let dx = (sx - sx.clamp(x0, x1)).abs();
            let dy = (sy - sy.clamp(y0, y1)).abs();
            dx.hypot(dy) < sr
        });
        if clash || in_square {
            continue;
        }
        let h = rng.gen_range(9.0..26.0);
        houses.push((x0, y0, x1, y1, h));
    }
    for &(x0, y0, x1, y1, h) in &houses {
        let c = pick(rng, &plaster);
        g.bx(x0, y0, 0.0, x1, y1, h, c, Texture::Facade, Kind::Building);
    }
    // Bell towers on some houses.
    for _ in 0..8 {
        let &(x0, y0, x1, y1, h) = &houses[rng.gen_range(0..houses.len())];
        let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
        let top = rng.gen_range(36.0..55.0f32).max(h + 10.0);
        g.bx(cx - 2.5, cy - 2.5, h, cx + 2.5, cy + 2.5, top, [180, 150, 120], Texture::Checker, Kind::Pole);
    }
    // Arches between close neighbours (pass under them, or over).
    let mut arches = 0;
    for i in 0..houses.len() {
        for j in i + 1..houses.len() {
            let (a, b) = (houses[i], houses[j]);
            let top = a.4.min(b.4) - 2.0;
            if top < 9.0 || !rng.gen_bool(0.5) {
                continue;
            }
            let z0 = rng.gen_range(5.0..(top - 2.5).max(5.5));
            // Facing along x (a left of b) with overlapping y ranges.
            let (ylo, yhi) = (a.1.max(b.1), a.3.min(b.3));
            let (xlo, xhi) = (a.0.max(b.0), a.2.min(b.2));
            let c = [160, 120, 100];
            if b.0 > a.2 && b.0 - a.2 < 9.0 && yhi - ylo > 4.0 {
                let y = (ylo + yhi) / 2.0;
                g.bx(a.2, y - 1.5, z0, b.0, y + 1.5, z0 + 2.5, c, Texture::Checker, Kind::Overhang);
                arches += 1;
            } else if b.1 > a.3 && b.1 - a.3 < 9.0 && xhi - xlo > 4.0 {
                let x = (xlo + xhi) / 2.0;
                g.bx(x - 1.5, a.3, z0, x + 1.5, b.1, z0 + 2.5, c, Texture::Checker, Kind::Overhang);
                arches += 1;
            }
            if arches > 120 {
                break;
            }
        }
    }
    // Squares: dense trees around a statue column.
    for &(sx, sy, sr) in &squares {
        g.cyl(sx, sy, 1.0, 0.0, rng.gen_range(8.0..14.0), [200, 200, 190], Texture::Plain, Kind::Pole);
        for _ in 0..rng.gen_range(10..18) {
            let a = rng.gen_range(0.0..std::f32::consts::TAU);
            let r = rng.gen_range(5.0..sr - 2.0);
            g.tree(rng, sx + r * a.cos(), sy + r * a.sin(), 1.5, [40, 96, 36]);
        }
    }
    // Lamp posts in the alleys.
    for _ in 0..160 {
        let (x, y) = (rng.gen_range(-half + 5.0..half - 5.0), rng.gen_range(-half + 5.0..half - 5.0));
        let free = houses.iter().all(|&(a, b, c, d, _)| x < a - 1.5 || x > c + 1.5 || y < b - 1.5 || y > d + 1.5);
        if free {
            g.pole(x, y, 0.15, rng.gen_range(5.0..7.0), 0.0, 0.0, 0.0, [40, 40, 40]);
        }
    }
    (
        Palette {
            sky_zenith: [230, 150, 110],
            sky_horizon: [246, 214, 170],
            ground: [160, 140, 120],
            road: [130, 112, 96],
            line: [90, 80, 72],
            fog_m: 200.0,
            sun: norm3([0.2, -0.6, 0.6]),
        },
        Streets::Paved,
    )
}

fn norm3(v: [f32; 3]) -> [f32; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_are_deterministic_and_city_sized() {
        for family in MapFamily::ALL {
            let a = MapId { family, seed: 3 }.generate();
            let b = MapId { family, seed: 3 }.generate();
            assert_eq!(a.primitives(), b.primitives());
            let c = MapId { family, seed: 4 }.generate();
            assert_ne!(a.primitives(), c.primitives());
            assert!((300.0..=500.0).contains(&(2.0 * a.half_size())));
            assert!(a.primitives().len() > 200, "{family}: {}", a.primitives().len());
            let kinds: std::collections::HashSet<_> = a.primitives().iter().map(|p| p.kind).collect();
            for k in [Kind::Building, Kind::Pole, Kind::Overhang] {
                assert!(kinds.contains(&k), "{family} lacks {k:?}");
            }
            // Some buildings low enough to overfly, some not.
            let hs: Vec<f32> =
                a.primitives().iter().filter(|p| p.kind != Kind::Canopy).map(|p| p.shape.aabb().max.z).collect();
            assert!(hs.iter().any(|&h| h < 12.0) && hs.iter().any(|&h| h > 20.0), "{family}");
        }
    }

    #[test]
    fn family_names_round_trip() {
        for f in MapFamily::ALL {
            assert_eq!(f.name().parse::<MapFamily>().unwrap(), f);
        }
        let e = "mars".parse::<MapFamily>().unwrap_err().to_string();
        assert!(e.contains("old-town") && e.contains("mars"));
    }
}
