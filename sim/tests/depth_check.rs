//! The benchmark's depth collision check on hand-built scenes: which of the five depth
//! cameras trips first (front, left, right, rear, down), and how near is near.

use aerodpo_core::apf::DepthCamera;
use aerodpo_core::{Ned, Pose};
use aerodpo_sim::depth_check::DepthCheck;
use aerodpo_sim::geometry::{Kind, Primitive, Shape};
use aerodpo_sim::render::render_depth;
use scene::{prim, world};

mod scene;

fn wall(north: (f32, f32), east: (f32, f32)) -> Primitive {
    prim(Shape::boxed(north.0, east.0, 0.0, north.1, east.1, 40.0), Kind::Building)
}

/// Facing north at `altitude_m` over the origin.
fn pose(altitude_m: f32) -> Pose {
    Pose { position: Ned::new(0.0, 0.0, -altitude_m), yaw_rad: 0.0 }
}

fn judge(prims: Vec<Primitive>, altitude_m: f32) -> Option<DepthCamera> {
    DepthCheck::default().judge(&world(prims), &[], &pose(altitude_m)).unwrap().source
}

#[test]
fn open_air_trips_nothing() {
    let v = DepthCheck::default().judge(&world(vec![]), &[], &pose(20.0)).unwrap();
    assert_eq!((v.source, v.shares), (None, [0.0; 5]));
}

#[test]
fn each_side_trips_its_own_camera() {
    // 0.7 m away: the facing camera sees it everywhere nearer than 0.78 m; the front
    // camera only in its outer 5 % of columns (0.7 / 0.784 = 0.89 of the half-width).
    assert_eq!(judge(vec![wall((-50.0, 50.0), (-3.0, -0.7))], 20.0), Some(DepthCamera::Left));
    assert_eq!(judge(vec![wall((-50.0, 50.0), (0.7, 3.0))], 20.0), Some(DepthCamera::Right));
    assert_eq!(judge(vec![wall((-3.0, -0.7), (-50.0, 50.0))], 20.0), Some(DepthCamera::Rear));
    assert_eq!(judge(vec![wall((0.7, 3.0), (-50.0, 50.0))], 20.0), Some(DepthCamera::Front));
    // The ground 0.7 m below.
    assert_eq!(judge(vec![], 0.7), Some(DepthCamera::Down));
}

#[test]
fn the_front_camera_comes_first_when_a_side_is_nearer_still() {
    // 0.5 m to the left, the wall fills 18 % of the front view's columns below 0.78 m,
    // and the front camera is checked first: the warning is the front's.
    assert_eq!(judge(vec![wall((-50.0, 50.0), (-3.0, -0.5))], 20.0), Some(DepthCamera::Front));
    // So with the ground 0.5 m below.
    assert_eq!(judge(vec![], 0.5), Some(DepthCamera::Front));
    // And nothing trips a metre from a wall.
    assert_eq!(judge(vec![wall((-50.0, 50.0), (-3.0, -1.0))], 20.0), None);
}

#[test]
fn side_views_look_where_they_should() {
    // A wall 5 m to the right: planar depth 5 m across the right view, sky or ground
    // elsewhere in the left view.
    let w = world(vec![wall((-50.0, 50.0), (5.0, 8.0))]);
    let mut d = vec![0f32; 16 * 16];
    render_depth(&w, &[], &pose(20.0), DepthCamera::Right, 16, &mut d).unwrap();
    assert!(d.iter().all(|&x| (x - 5.0).abs() < 1e-3), "{d:?}");
    render_depth(&w, &[], &pose(20.0), DepthCamera::Left, 16, &mut d).unwrap();
    assert!(d.iter().all(|&x| x > 19.0), "{d:?}");
    // Row 0 is the top: the down view's top rows look ahead (north), the left view's top
    // rows up at the sky.
    assert!(d[..16].iter().all(|&x| x == aerodpo_sim::FAR_M));
    assert!(render_depth(&w, &[], &pose(20.0), DepthCamera::Down, 16, &mut d[..10]).is_err());
}
