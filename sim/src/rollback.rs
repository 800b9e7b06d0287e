//! Kinematic-preserving rollback: at a crash, the states one and two steps before it
//! restored bit for bit, each with the pilot's own action there (the rejected a⁻) and
//! the privileged field's correction of it (the preferred a⁺) — the raw material of the
//! flywheel's preference pairs.
//!
//! For a collision at step `t` and each `K` of [`RollbackOptions::ks`]: the snapshot
//! taken before step `t − K + 1` (the ring keeps the last few) is restored; the phase
//! mask keeps it only when `t > min_step` and the vehicle is at least `min_target_m`
//! from the target there; the field ([`aerodpo_core::apf`]) runs on that state's front
//! and down depth and the target's body-frame offset; the warning camera is the one the
//! benchmark's depth check ([`crate::depth_check`]) finds at the crash pose, and the
//! filter corrects a⁻ on its axis only (or on every axis without decoupling).

use crate::depth_check::{DepthCheck, DepthVerdict};
use crate::episode::{EndReason, Episode, Snapshot, Status};
use crate::render::{render_depth, RenderError};
use crate::world::ContactKind;
use aerodpo_core::apf::{decouple, to_move, ApfConfig, ApfError, Corrected, DepthCamera, DepthView};
use aerodpo_core::Decision;

/// What a rollback is asked to do (the paper's recipe by default).
#[derive(Debug, Clone, PartialEq)]
pub struct RollbackOptions {
    /// Steps to rewind (1: the state before the crashing step).
    pub ks: Vec<u32>,
    /// The phase mask's first crash step: only crashes at `t > min_step` are mined (the
    /// first steps are take-off and the first turn, not avoidance).
    pub min_step: u32,
    /// The phase mask's distance: states nearer the target than this are not mined (the
    /// approach and the landing are another skill), m.
    pub min_target_m: f32,
    /// Side of the depth views the field and the check read, px.
    pub view_size: u32,
    /// The field.
    pub apf: ApfConfig,
    /// The depth check that names the warning camera.
    pub check: DepthCheck,
    /// Correct a⁻ only on the warning's axis (the paper's decoupling); `false`: a⁺ is
    /// the field's action on every axis (the "w/o action decoupling" ablation).
    pub decoupling: bool,
}

impl Default for RollbackOptions {
    fn default() -> Self {
        RollbackOptions {
            ks: vec![1, 2],
            min_step: 5,
            min_target_m: 15.0,
            view_size: 96,
            apf: ApfConfig::default(),
            check: DepthCheck::default(),
            decoupling: true,
        }
    }
}

/// A rewound state turned into a candidate pair.
#[derive(Debug, Clone, PartialEq)]
pub struct Rollback {
    /// Steps rewound.
    pub k: u32,
    /// The crash step.
    pub t: u32,
    /// The restored state (restore it to render the observation or fly a⁺).
    pub state: Snapshot,
    /// The pilot's own decision there (a⁻).
    pub rejected: Decision,
    /// The field's action there, on the grid.
    pub apf: Decision,
    /// a⁻ corrected by the filter (a⁺), on the grid.
    pub chosen: Decision,
    /// The axes the filter took from the field.
    pub corrected: Corrected,
    /// The depth check at the crash pose.
    pub verdict: DepthVerdict,
    /// What the body touched.
    pub contact: Option<ContactKind>,
    /// Distance to the target at the restored state, m.
    pub target_m: f32,
}

/// Why a rewind gave no candidate.
#[derive(Debug, Clone, PartialEq)]
pub enum Masked {
    /// The crash came at step `t ≤ min_step`.
    EarlyCrash {
        /// Steps rewound.
        k: u32,
        /// The crash step.
        t: u32,
    },
    /// The restored state is nearer the target than `min_target_m`.
    NearTarget {
        /// Steps rewound.
        k: u32,
        /// Its distance, m.
        target_m: f32,
    },
    /// The ring no longer holds that state (K larger than it keeps, or fewer steps).
    NotKept {
        /// Steps rewound.
        k: u32,
    },
}

/// Why a rollback could not be made at all.
#[derive(Debug, thiserror::Error)]
pub enum RollbackError {
    /// The episode did not end in a collision.
    #[error("route {route}: the episode did not end in a collision ({status:?})")]
    NotACrash {
        /// The route.
        route: u32,
        /// How it stands.
        status: Status,
    },
    /// `ks` holds a 0.
    #[error("rollback steps must be at least 1, got {0:?}")]
    BadK(Vec<u32>),
    /// Rendering the depth views failed.
    #[error("rendering depth: {0}")]
    Render(#[from] RenderError),
    /// The field refused its inputs.
    #[error("the field: {0}")]
    Apf(#[from] ApfError),
    /// A restored snapshot did not fit the episode.
    #[error("restoring: {0}")]
    Restore(String),
    /// An action could not be put on the grid.
    #[error("the grid: {0}")]
    Codec(String),
}

/// The candidates of a crashed episode, one entry per `K` (a candidate or why it was masked).
pub fn rollbacks(ep: &Episode, opts: &RollbackOptions) -> Result<Vec<Result<Rollback, Masked>>, RollbackError> {
    if !matches!(ep.status(), Status::Ended(EndReason::Collision)) {
        return Err(RollbackError::NotACrash { route: ep.route().id, status: ep.status() });
    }
    if opts.ks.contains(&0) {
        return Err(RollbackError::BadK(opts.ks.clone()));
    }
    let t = ep.steps();
    let verdict = opts.check.judge(ep.world(), ep.objects(), &ep.pose())?;
    let n = (opts.view_size as usize).pow(2);
    let (mut front, mut down) = (vec![0f32; n], vec![0f32; n]);
    let mut out = Vec::with_capacity(opts.ks.len());
    for &k in &opts.ks {
        let Some(rec) = ep.recent(k as usize - 1) else {
            out.push(Err(Masked::NotKept { k }));
            continue;
        };
        if t <= opts.min_step {
            out.push(Err(Masked::EarlyCrash { k, t }));
            continue;
        }
        let mut at = Episode::with_params(ep.world().clone(), ep.route().clone(), *ep.params());
        at.restore(&rec.snapshot).map_err(|e| RollbackError::Restore(e.to_string()))?;
        let target_m = at.distance_to_target();
        if target_m < opts.min_target_m {
            out.push(Err(Masked::NearTarget { k, target_m }));
            continue;
        }
        let pose = at.pose();
        render_depth(at.world(), at.objects(), &pose, DepthCamera::Front, opts.view_size, &mut front)?;
        render_depth(at.world(), at.objects(), &pose, DepthCamera::Down, opts.view_size, &mut down)?;
        let s = opts.view_size as usize;
        let fv = DepthView::new("front", s, s, &front)?;
        let dv = DepthView::new("down", s, s, &down)?;
        let d = at.route().target - pose.position;
        let (fwd, right) = pose.ned_to_body(d.north, d.east);
        let forces = opts.apf.forces(&fv, &dv, [fwd, right, d.down])?;
        let a_apf = opts.apf.action(&forces);
        let rejected = rec.decision;
        let (chosen, corrected) = if opts.decoupling {
            decouple(&opts.apf, &rejected.action(), &a_apf, verdict.source)
        } else {
            (a_apf, Corrected::ALL)
        };
        let grid = |a| to_move(a).map_err(|e| RollbackError::Codec(e.to_string()));
        out.push(Ok(Rollback {
            k,
            t,
            state: rec.snapshot.clone(),
            rejected,
            apf: grid(&a_apf)?,
            chosen: grid(&chosen)?,
            corrected,
            verdict,
            contact: ep.contact_kind(),
            target_m,
        }));
    }
    Ok(out)
}
