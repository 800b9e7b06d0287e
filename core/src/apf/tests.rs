//! The field and the filter on hand-built 4 × 4 front views (and a 10 × 10 down view
//! whose central window is its pixels 3..7), raw metres (no quantisation), each result
//! worked out by hand from the formulas in the module docs. With the benchmark's pixel
//! angles `h = (x − w/2)/w · 90°`, the columns (and rows) of a 4-px view sit at −45°,
//! −22.5°, 0° and +22.5°: means over all four are cos 0.888717 and sin −0.176777.

use super::*;

const FAR: f32 = 50.0;

fn raw() -> ApfConfig {
    ApfConfig { depth_levels: 0, ..ApfConfig::default() }
}

fn view(w: usize, h: usize, d: f32) -> Vec<f32> {
    vec![d; w * h]
}

fn set(v: &mut [f32], w: usize, x: usize, y: usize, d: f32) {
    v[y * w + x] = d;
}

fn apf(front: &[f32], down: &[f32], target: [f32; 3]) -> (ApfForces, Action) {
    let cfg = raw();
    let f = DepthView::new("front", 4, 4, front).unwrap();
    let d = DepthView::new("down", 10, 10, down).unwrap();
    let forces = cfg.forces(&f, &d, target).unwrap();
    let a = cfg.action(&forces);
    (forces, a)
}

fn close(got: f32, want: f32, what: &str) {
    assert!((got - want).abs() < 1e-4, "{what}: {got} vs {want}");
}

fn close_action(got: &Action, want: (f32, f32, f32), what: &str) {
    close(got.forward_m, want.0, &format!("{what} forward"));
    close(got.down_m, want.1, &format!("{what} down"));
    close(got.yaw_rad, want.2, &format!("{what} yaw"));
}

const CRUISE: Action = Action { forward_m: 5.0, down_m: 0.0, yaw_rad: 0.0 };

#[test]
fn a_wall_ahead() {
    // Every front pixel at 6 m: push 10·(12−6)/12 = 5 against the mean direction
    // (0.888717², 0.888717·(−0.176777), −0.176777) = (0.789818, −0.157105, −0.176777):
    // front (−3.949085, 0.785522, 0.883883); plus the pull (1, 0, 0) to a target ahead.
    let (f, a) = apf(&view(4, 4, 6.0), &view(10, 10, FAR), [40.0, 0.0, 0.0]);
    close(f.front[0], -3.949085, "front f");
    close(f.total[0], -2.949085, "total f");
    close(f.total[1], 0.785522, "total r");
    // yaw atan2(0.785522, max(−2.949, 0.5)) = 1.003956; down 0.883883 (the grid's
    // half-pixel offset makes a uniform wall look a little above and left); forward
    // |(−2.949, 0.786)| = 3.051908 at full speed (nearest 6 m ≥ 4 m): the benchmark
    // takes the norm, so the field flies towards the wall it pushes away from.
    close_action(&a, (3.051908, 0.883883, 1.003956), "apf");
    // Front warning: |Δdown|/5 = 0.176777 < |Δyaw|/1.1 = 0.912687, so yaw alone.
    let (plus, c) = decouple(&raw(), &CRUISE, &a, Some(DepthCamera::Front));
    close_action(&plus, (5.0, 0.0, 1.003956), "a+");
    assert_eq!(c, Corrected { yaw: true, ..Corrected::default() });
}

#[test]
fn the_ground_below() {
    // The down view's centre at 2 m: spring 10·(5−2)/5 = 6 up; nothing near ahead.
    let (f, a) = apf(&view(4, 4, FAR), &view(10, 10, 2.0), [30.0, 0.0, 0.0]);
    assert_eq!((f.near_pixels, f.front), (0, [0.0; 3]));
    close(f.down[2], -6.0, "spring");
    // total (1, 0, −6): yaw 0, down −6 → −5 (the grid's climb limit), forward 1.
    close_action(&a, (1.0, -5.0, 0.0), "apf");
    // Down warning: only down takes the APF's value; a⁻'s forward and turn stay.
    let minus = Action { forward_m: 5.0, down_m: 3.0, yaw_rad: 0.2 };
    let (plus, c) = decouple(&raw(), &minus, &a, Some(DepthCamera::Down));
    close_action(&plus, (5.0, -5.0, 0.2), "a+");
    assert_eq!(c.label(), "down");
    // Ground outside the central window does not count.
    let mut edge = view(10, 10, FAR);
    for x in 0..10 {
        set(&mut edge, 10, x, 0, 1.0);
        set(&mut edge, 10, x, 9, 1.0);
    }
    let (f, _) = apf(&view(4, 4, FAR), &edge, [30.0, 0.0, 0.0]);
    assert_eq!((f.down, f.nearest_down_m), ([0.0; 3], FAR));
}

#[test]
fn a_wall_to_the_left() {
    // Columns 0 and 1 (−45°, −22.5°) at 4 m, every row: push 10·8/12 = 6.666667 against
    // (0.888717·0.815493, 0.888717·(−0.544895), −0.176777): front (−4.831615, 3.228382,
    // 1.178511); total with the pull (−3.831615, 3.228382, 1.178511).
    let mut front = view(4, 4, FAR);
    for y in 0..4 {
        set(&mut front, 4, 0, y, 4.0);
        set(&mut front, 4, 1, y, 4.0);
    }
    let (f, a) = apf(&front, &view(10, 10, FAR), [40.0, 0.0, 0.0]);
    close(f.total[1], 3.228382, "total r");
    // yaw atan2(3.228, 0.5) = 1.417 → 1.1 (right, away from the wall); forward
    // |(−3.83, 3.23)| = 5.0103 → 5 (nearest 4 m: full speed).
    close_action(&a, (5.0, 1.178511, 1.1), "apf");
    // Left warning: only yaw.
    let minus = Action { forward_m: 5.0, down_m: 0.0, yaw_rad: -0.3 };
    let (plus, c) = decouple(&raw(), &minus, &a, Some(DepthCamera::Left));
    close_action(&plus, (5.0, 0.0, 1.1), "a+");
    assert_eq!(c.label(), "yaw");
}

#[test]
fn a_pole_off_centre() {
    // Column 3 (+22.5°, right of the centre), rows 1 and 2 (−22.5°, 0°), at 2 m: push
    // 10·10/12 = 8.333333 against the mean of (0.853553, 0.353553, −0.382683) and
    // (0.923880, 0.382683, 0): front (−7.405971, −3.067653, 1.594514).
    let mut front = view(4, 4, FAR);
    set(&mut front, 4, 3, 1, 2.0);
    set(&mut front, 4, 3, 2, 2.0);
    let (f, a) = apf(&front, &view(10, 10, FAR), [40.0, 0.0, 0.0]);
    assert_eq!(f.near_pixels, 2);
    close(f.front[1], -3.067653, "front r");
    // yaw atan2(−3.068, 0.5) = −1.409 → −1.1 (left, away from the pole); forward
    // |(−6.406, −3.068)| = 7.102604 × (2−1)/3 = 2.367534.
    close_action(&a, (2.367534, 1.594514, -1.1), "apf");
    // Front warning: Δdown 1.594514/5 = 0.319 < Δyaw 1.1/1.1 = 1: yaw.
    let (plus, c) = decouple(&raw(), &CRUISE, &a, Some(DepthCamera::Front));
    close_action(&plus, (5.0, 0.0, -1.1), "a+");
    assert_eq!(c.label(), "yaw");
}

#[test]
fn an_overhang() {
    // Rows 0 and 1 (above the centre) at 3 m, every column: push 7.5 against
    // (0.815493·0.888717, 0.815493·(−0.176777), −0.544895): front (−5.435566, 1.081201,
    // 4.086713). The target 40 m ahead, 4 m up: pull (0.995037, 0, −0.099504).
    let mut front = view(4, 4, FAR);
    for x in 0..4 {
        set(&mut front, 4, x, 0, 3.0);
        set(&mut front, 4, x, 1, 3.0);
    }
    let (f, a) = apf(&front, &view(10, 10, FAR), [40.0, 0.0, -4.0]);
    close(f.front[2], 4.086713, "front d");
    close(f.total[2], 3.98721, "total d");
    // Down 3.98721 (under it); yaw atan2(1.081, 0.5) → 1.1; forward |(−4.441, 1.081)|
    // = 4.570262 × (3−1)/3 = 3.046841.
    close_action(&a, (3.046841, 3.98721, 1.1), "apf");
    // a⁻ climbs into it: Δdown |3.987 + 2|/5 = 1.197 > Δyaw 1: down; a⁻ flies
    // 5 − 3.047 = 1.953 m further, not more than 2: forward stays.
    let minus = Action { forward_m: 5.0, down_m: -2.0, yaw_rad: 0.0 };
    let (plus, c) = decouple(&raw(), &minus, &a, Some(DepthCamera::Front));
    close_action(&plus, (5.0, 3.98721, 0.0), "a+");
    assert_eq!(c.label(), "down");
}

#[test]
fn the_front_filter_corrects_forward_with_down_beyond_two_metres() {
    let apf = Action { forward_m: 2.0, down_m: 4.0, yaw_rad: 0.1 };
    let minus = Action { forward_m: 5.0, down_m: -2.0, yaw_rad: 0.0 };
    let (plus, c) = decouple(&raw(), &minus, &apf, Some(DepthCamera::Front));
    close_action(&plus, (2.0, 4.0, 0.0), "a+");
    assert_eq!(c.label(), "down+forward");
    // No warning, or the rear camera: a⁻ as it is.
    for w in [None, Some(DepthCamera::Rear)] {
        let (same, c) = decouple(&raw(), &minus, &apf, w);
        assert_eq!((same, c.label()), (minus, "none".to_string()));
    }
    assert_eq!(Corrected::ALL.label(), "all");
}

#[test]
fn depth_is_quantised_as_the_benchmark_stores_it() {
    let cfg = ApfConfig::default();
    assert_eq!(cfg.quantise(0.0), 0.0);
    assert_eq!(cfg.quantise(100.0), 100.0);
    assert_eq!(cfg.quantise(300.0), 100.0, "sky");
    assert_eq!(cfg.quantise(f32::NAN), 100.0);
    // 1 m is 2.55 steps: the image holds 2, 0.784 m.
    close(cfg.quantise(1.0), 200.0 / 255.0, "1 m");
    assert_eq!(raw().quantise(1.0), 1.0);
}

#[test]
fn bad_views_and_constants_are_named() {
    let d = vec![1.0; 5];
    let e = DepthView::new("front", 2, 2, &d).unwrap_err();
    assert_eq!(e.to_string(), "the front depth view is 2 × 2 but holds 5 values");
    assert!(DepthView::new("down", 0, 0, &[]).is_err());
    let bad = ApfConfig { safe_front_m: -1.0, ..ApfConfig::default() };
    assert!(bad.validate().unwrap_err().to_string().contains("safe_front_m"));
    let bad = ApfConfig { down_window: (0.7, 0.3), ..ApfConfig::default() };
    assert!(bad.validate().unwrap_err().to_string().contains("down_window"));
    let v = view(4, 4, FAR);
    let f = DepthView::new("front", 4, 4, &v).unwrap();
    let e = ApfConfig::default().forces(&f, &f, [f32::NAN, 0.0, 0.0]).unwrap_err();
    assert!(matches!(e, ApfError::Target(_)));
    let c: ApfConfig = serde_json::from_str(r#"{"safe_front_m": 10.0, "k_rep": 5.0}"#).unwrap();
    assert_eq!((c.safe_front_m, c.k_rep, c.k_att), (10.0, 5.0, 1.0));
    assert!(serde_json::from_str::<ApfConfig>(r#"{"k_rpe": 5.0}"#).is_err(), "a misspelt key is refused");
}

#[test]
fn a_preferred_action_is_never_the_stop() {
    let d = to_move(&Action::HOVER).unwrap();
    assert!(!d.is_stop());
    assert_eq!((d.bins.forward, d.bins.down, d.bins.yaw), (0, 49, 50));
    let d = to_move(&Action { forward_m: 5.0, down_m: -5.0, yaw_rad: 1.1 }).unwrap();
    assert_eq!((d.bins.forward, d.bins.down, d.bins.yaw), (98, 0, 98));
}
