//! The privileged artificial potential field (APF) and its directional filter: the
//! preferred action a⁺ the data flywheel pairs with the policy's own action a⁻ at a
//! step before a crash, and the onboard safety filter of the "SFT w/ external APF" row.
//!
//! The semantics are those of the benchmark's public evaluation code (the AeroDPO
//! repository's `assist.py`, `get_expert_action`), with every constant in [`ApfConfig`]
//! beside the reason for its value. All vectors are in the body frame FRD (forward,
//! right, down, metres), like the benchmark's AirSim body frame:
//!
//! 1. **Attraction**: the unit vector to the target × [`ApfConfig::k_att`].
//! 2. **Front repulsion**: every front-view pixel nearer than
//!    [`ApfConfig::safe_front_m`] pushes away from its own direction with magnitude
//!    `k_rep · (safe − d) / safe`; the direction of pixel `(x, y)` of a `w × h` view is
//!    `(cos v cos h, cos v sin h, sin v)` with `h = (x − w/2)/w · fov` and
//!    `v = (y − h/2)/h · fov` (row 0 at the top, so an obstacle below the centre pushes
//!    up); the pushes are averaged over those pixels.
//! 3. **Down spring**: when the nearest depth in the central window of the down view
//!    is under [`ApfConfig::safe_down_m`], `k_rep_down · (safe − d)/safe` upwards.
//! 4. **Action**: yaw `atan2(F_r, max(F_f, 0.5))` within ±1.1 rad; down `F_d` within
//!    ±5 m; forward `|F_fr| · clip((nearest front − 1)/3, 0.1, 1)` within 0..5 m (the
//!    scale only when something is nearer than the safety distance).
//!
//! [`decouple`] then corrects a⁻ only on the axis the collision warning points at (the
//! paper's "decoupled privileged intervention"): the down camera → down; a side camera
//! → yaw; the front camera → whichever of down and yaw differs more from the APF's
//! (normalised by their ranges), and forward too when that is down and a⁻ flies more
//! than 2 m further than the APF would.
//!
//! The released code indexes the depth images by position; with its five-camera order
//! (front, left, right, rear, down) index 1 would be the left camera. The paper and its
//! description of the field say the down view, which is what is used here.

use crate::action::{Action, ActionBins, Decision};

/// The constants of the field, each with why it has its value. The defaults are the
/// benchmark's.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ApfConfig {
    /// Front pixels nearer than this repel, m. 12 m is a little over two full forward
    /// moves (5 m each) plus braking: anything the next two steps could reach.
    pub safe_front_m: f32,
    /// The down spring acts below this height over what is under the vehicle, m: one
    /// full descent (5 m) could reach it.
    pub safe_down_m: f32,
    /// Gain of the attraction (a unit vector): 1, so that the target's pull is
    /// comparable with a distant obstacle's push and loses against a near one.
    pub k_att: f32,
    /// Gain of the front repulsion: 10 (ten times the attraction at contact), so that
    /// an obstacle filling the near field overrides the pull to the target.
    pub k_rep: f32,
    /// Gain of the down spring, as the front's.
    pub k_rep_down: f32,
    /// The camera's field of view, horizontal and vertical, rad (90°, square views).
    pub fov_rad: f32,
    /// The action grid's limits: forward 0..5 m, yaw ±1.1 rad, down ±5 m (the codec's).
    pub max_forward_m: f32,
    /// See [`ApfConfig::max_forward_m`].
    pub max_yaw_rad: f32,
    /// See [`ApfConfig::max_forward_m`].
    pub max_down_m: f32,
    /// Floor of the forward force in the yaw's `atan2`, so a field pointing backwards
    /// turns by at most ±1.1 rad instead of flipping to ±π.
    pub yaw_forward_floor: f32,
    /// Forward speed scale: `clip((nearest − near_m) / span_m, min, 1)`: full speed
    /// with 4 m of room, a tenth at 1 m.
    pub slow_near_m: f32,
    /// See [`ApfConfig::slow_near_m`].
    pub slow_span_m: f32,
    /// See [`ApfConfig::slow_near_m`].
    pub slow_min: f32,
    /// Depths are clamped to at least this before they enter the field, m (a pixel at
    /// 0 m would otherwise have no defined push).
    pub min_depth_m: f32,
    /// The central window of the down view the spring looks at, as fractions of its
    /// side (30–70 %): what is under the vehicle, not beside it.
    pub down_window: (f32, f32),
    /// The benchmark's depth images: 0..`depth_max_m` in `depth_levels` steps (8 bits);
    /// depths are quantised so before the field sees them. `depth_levels` 0: raw metres.
    pub depth_max_m: f32,
    /// See [`ApfConfig::depth_max_m`].
    pub depth_levels: u32,
    /// With a front warning that corrects down, forward is corrected too when a⁻ flies
    /// more than this much further than the APF, m.
    pub forward_excess_m: f32,
}

impl Default for ApfConfig {
    fn default() -> Self {
        ApfConfig {
            safe_front_m: 12.0,
            safe_down_m: 5.0,
            k_att: 1.0,
            k_rep: 10.0,
            k_rep_down: 10.0,
            fov_rad: std::f32::consts::FRAC_PI_2,
            max_forward_m: 5.0,
            max_yaw_rad: 1.1,
            max_down_m: 5.0,
            yaw_forward_floor: 0.5,
            slow_near_m: 1.0,
            slow_span_m: 3.0,
            slow_min: 0.1,
            min_depth_m: 0.1,
            down_window: (0.3, 0.7),
            depth_max_m: 100.0,
            depth_levels: 255,
            forward_excess_m: 2.0,
        }
    }
}

/// Why a configuration or a depth view cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ApfError {
    /// A depth view's size does not match its pixels.
    #[error("the {view} depth view is {width} × {height} but holds {len} values")]
    ViewSize {
        /// Which view.
        view: &'static str,
        /// Its width, px.
        width: usize,
        /// Its height, px.
        height: usize,
        /// The values given.
        len: usize,
    },
    /// A constant is outside its meaningful range.
    #[error("APF configuration: {0}")]
    Config(String),
    /// The target offset is not finite.
    #[error("the target offset {0:?} is not finite")]
    Target([f32; 3]),
}

/// One camera's depth, metres per pixel, row-major with row 0 at the top.
#[derive(Debug, Clone, Copy)]
pub struct DepthView<'a> {
    width: usize,
    height: usize,
    metres: &'a [f32],
}

impl<'a> DepthView<'a> {
    /// A `width × height` view; `view` names it in errors.
    pub fn new(view: &'static str, width: usize, height: usize, metres: &'a [f32]) -> Result<Self, ApfError> {
        if width == 0 || height == 0 || width.checked_mul(height) != Some(metres.len()) {
            return Err(ApfError::ViewSize { view, width, height, len: metres.len() });
        }
        Ok(DepthView { width, height, metres })
    }

    /// Width, px.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height, px.
    pub fn height(&self) -> usize {
        self.height
    }

    /// The depth at `(x, y)`, m.
    pub fn at(&self, x: usize, y: usize) -> f32 {
        self.metres[y * self.width + x]
    }
}

/// What the field computed (body FRD, the units of the forces are the gains').
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ApfForces {
    /// The attraction.
    pub attraction: [f32; 3],
    /// The front repulsion (mean over the pixels nearer than the safety distance).
    pub front: [f32; 3],
    /// The down spring.
    pub down: [f32; 3],
    /// Their sum.
    pub total: [f32; 3],
    /// Front pixels nearer than the safety distance.
    pub near_pixels: usize,
    /// The nearest front depth (after quantisation), m.
    pub nearest_front_m: f32,
    /// The nearest depth in the down view's central window, m.
    pub nearest_down_m: f32,
}

impl ApfConfig {
    /// Checks that every constant is usable (positive gains and ranges, a window
    /// inside the view).
    pub fn validate(&self) -> Result<(), ApfError> {
        let positive = [
            ("safe_front_m", self.safe_front_m),
            ("safe_down_m", self.safe_down_m),
            ("fov_rad", self.fov_rad),
            ("max_forward_m", self.max_forward_m),
            ("max_yaw_rad", self.max_yaw_rad),
            ("max_down_m", self.max_down_m),
            ("yaw_forward_floor", self.yaw_forward_floor),
            ("slow_span_m", self.slow_span_m),
            ("min_depth_m", self.min_depth_m),
            ("depth_max_m", self.depth_max_m),
        ];
        for (name, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(ApfError::Config(format!("{name} must be a finite number above 0, got {v}")));
            }
        }
        let non_negative = [
            ("k_att", self.k_att),
            ("k_rep", self.k_rep),
            ("k_rep_down", self.k_rep_down),
            ("slow_near_m", self.slow_near_m),
            ("forward_excess_m", self.forward_excess_m),
        ];
        for (name, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(ApfError::Config(format!("{name} must be a finite number ≥ 0, got {v}")));
            }
        }
        if !(self.slow_min > 0.0 && self.slow_min <= 1.0) {
            return Err(ApfError::Config(format!("slow_min must be in (0, 1], got {}", self.slow_min)));
        }
        let (a, b) = self.down_window;
        if !(0.0 <= a && a < b && b <= 1.0) {
            return Err(ApfError::Config(format!("down_window must satisfy 0 ≤ a < b ≤ 1, got ({a}, {b})")));
        }
        if self.max_forward_m > 5.0 || self.max_down_m > 5.0 || self.max_yaw_rad > 1.1 {
            return Err(ApfError::Config("the limits cannot exceed the action grid's (5 m, 5 m, 1.1 rad)".into()));
        }
        Ok(())
    }

    /// `d` as the benchmark's 8-bit depth images hold it, m.
    pub fn quantise(&self, d: f32) -> f32 {
        let d = if d.is_nan() { self.depth_max_m } else { d.clamp(0.0, self.depth_max_m) };
        if self.depth_levels == 0 {
            return d;
        }
        let levels = self.depth_levels as f32;
        (d / self.depth_max_m * levels).floor() / levels * self.depth_max_m
    }

    /// The field at a state: `front` and `down` the two views' depth, `target_frd` where
    /// the target is from the vehicle (body FRD, m).
    pub fn forces(
        &self,
        front: &DepthView<'_>,
        down: &DepthView<'_>,
        target_frd: [f32; 3],
    ) -> Result<ApfForces, ApfError> {
        self.validate()?;
        if !target_frd.iter().all(|v| v.is_finite()) {
            return Err(ApfError::Target(target_frd));
        }
        let dist = norm(target_frd);
        let attraction = if dist > 1e-3 { target_frd.map(|v| v / dist * self.k_att) } else { [0.0; 3] };
        // Front: the mean push of the near pixels (sums in f64: hundreds of thousands of terms).
        let (w, h) = (front.width as f32, front.height as f32);
        let mut sum = [0f64; 3];
        let mut near = 0usize;
        let mut nearest_front = f32::INFINITY;
        for y in 0..front.height {
            let v = (y as f32 - h / 2.0) / h * self.fov_rad;
            let (sv, cv) = v.sin_cos();
            for x in 0..front.width {
                let d = self.quantise(front.at(x, y));
                nearest_front = nearest_front.min(d);
                if d >= self.safe_front_m {
                    continue;
                }
                let d = d.clamp(self.min_depth_m, self.safe_front_m);
                let mag = self.k_rep * (self.safe_front_m - d) / self.safe_front_m;
                let hz = (x as f32 - w / 2.0) / w * self.fov_rad;
                let (sh, ch) = hz.sin_cos();
                sum[0] -= (mag * cv * ch) as f64;
                sum[1] -= (mag * cv * sh) as f64;
                sum[2] -= (mag * sv) as f64;
                near += 1;
            }
        }
        let front_f = if near > 0 { sum.map(|s| (s / near as f64) as f32) } else { [0.0; 3] };
        // Down: the nearest surface under the vehicle.
        let (a, b) = self.down_window;
        let rows = (down.height as f32 * a) as usize..(down.height as f32 * b) as usize;
        let cols = (down.width as f32 * a) as usize..(down.width as f32 * b) as usize;
        let mut nearest_down = f32::INFINITY;
        for y in rows.clone() {
            for x in cols.clone() {
                nearest_down = nearest_down.min(self.quantise(down.at(x, y)));
            }
        }
        if rows.is_empty() || cols.is_empty() {
            nearest_down = self.depth_max_m;
        }
        let nearest_down = nearest_down.max(self.min_depth_m);
        let down_f = if nearest_down < self.safe_down_m {
            [0.0, 0.0, -self.k_rep_down * (self.safe_down_m - nearest_down) / self.safe_down_m]
        } else {
            [0.0; 3]
        };
        let total = [0, 1, 2].map(|i| attraction[i] + front_f[i] + down_f[i]);
        Ok(ApfForces {
            attraction,
            front: front_f,
            down: down_f,
            total,
            near_pixels: near,
            nearest_front_m: nearest_front,
            nearest_down_m: nearest_down,
        })
    }

    /// The APF's action for forces `f` (continuous, within the grid's limits).
    pub fn action(&self, f: &ApfForces) -> Action {
        let [ff, fr, fd] = f.total;
        let yaw = fr.atan2(ff.max(self.yaw_forward_floor)).clamp(-self.max_yaw_rad, self.max_yaw_rad);
        let down = fd.clamp(-self.max_down_m, self.max_down_m);
        let scale = if f.near_pixels > 0 {
            ((f.nearest_front_m - self.slow_near_m) / self.slow_span_m).clamp(self.slow_min, 1.0)
        } else {
            1.0
        };
        let forward = ((ff * ff + fr * fr).sqrt() * scale).clamp(0.0, self.max_forward_m);
        Action { forward_m: forward, down_m: down, yaw_rad: yaw }
    }
}

/// One of the benchmark's five depth cameras (the front and down ones are also the
/// policy's two views); the one whose depth raised a collision warning says which axis
/// [`decouple`] corrects.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DepthCamera {
    /// Forward-looking.
    Front,
    /// Downward-looking.
    Down,
    /// Left-looking.
    Left,
    /// Right-looking.
    Right,
    /// Rear-looking (the benchmark checks it; the filter corrects nothing for it).
    Rear,
}

impl DepthCamera {
    /// The benchmark's order (its `DEPTH_FOLDER`): the first camera that trips the
    /// collision check is the warning's.
    pub const ALL: [DepthCamera; 5] =
        [DepthCamera::Front, DepthCamera::Left, DepthCamera::Right, DepthCamera::Rear, DepthCamera::Down];

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            DepthCamera::Front => "front",
            DepthCamera::Down => "down",
            DepthCamera::Left => "left",
            DepthCamera::Right => "right",
            DepthCamera::Rear => "rear",
        }
    }
}

/// Which axes of a⁻ the filter replaced by the APF's.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Corrected {
    /// Forward.
    pub forward: bool,
    /// Down.
    pub down: bool,
    /// Yaw.
    pub yaw: bool,
}

impl Corrected {
    /// Every axis (the "w/o action decoupling" ablation).
    pub const ALL: Corrected = Corrected { forward: true, down: true, yaw: true };

    /// A short label: `down`, `yaw`, `down+forward`, `all`, `none`, ….
    pub fn label(&self) -> String {
        let names: Vec<&str> = [(self.forward, "forward"), (self.down, "down"), (self.yaw, "yaw")]
            .into_iter()
            .filter_map(|(on, n)| on.then_some(n))
            .collect();
        match names.len() {
            0 => "none".into(),
            3 => "all".into(),
            _ => {
                // Down first: the vertical correction is the decision, forward its consequence.
                let mut v = names;
                v.sort_by_key(|n| match *n {
                    "down" => 0,
                    "yaw" => 1,
                    _ => 2,
                });
                v.join("+")
            }
        }
    }
}

/// a⁻ corrected on the warning's axis by `apf` (the directional dimension filter);
/// no warning camera (or the rear one): a⁻ unchanged.
pub fn decouple(cfg: &ApfConfig, rejected: &Action, apf: &Action, warning: Option<DepthCamera>) -> (Action, Corrected) {
    let mut chosen = *rejected;
    let mut c = Corrected::default();
    match warning {
        Some(DepthCamera::Down) => {
            chosen.down_m = apf.down_m;
            c.down = true;
        }
        Some(DepthCamera::Left | DepthCamera::Right) => {
            chosen.yaw_rad = apf.yaw_rad;
            c.yaw = true;
        }
        Some(DepthCamera::Front) => {
            let dd = (apf.down_m - rejected.down_m).abs() / cfg.max_down_m;
            let dy = (apf.yaw_rad - rejected.yaw_rad).abs() / cfg.max_yaw_rad;
            if dd > dy {
                chosen.down_m = apf.down_m;
                c.down = true;
                if rejected.forward_m - apf.forward_m > cfg.forward_excess_m {
                    chosen.forward_m = apf.forward_m;
                    c.forward = true;
                }
            } else {
                chosen.yaw_rad = apf.yaw_rad;
                c.yaw = true;
            }
        }
        Some(DepthCamera::Rear) | None => {}
    }
    (chosen, c)
}

/// A continuous action on the 99-bin grid as a move: the nearest bins, and never the
/// stop `00 49 49` (a preferred action that stops would teach landing; the smallest
/// right turn stands in for it, as the world's hover does).
pub fn to_move(a: &Action) -> Result<Decision, crate::action::CodecError> {
    let d = Decision::from_action(a, false)?;
    if d.bins == ActionBins::STOP {
        return Ok(Decision { bins: ActionBins { yaw: ActionBins::STOP.yaw + 1, ..ActionBins::STOP }, land: false });
    }
    Ok(d)
}

fn norm(v: [f32; 3]) -> f32 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

#[cfg(test)]
mod tests;
