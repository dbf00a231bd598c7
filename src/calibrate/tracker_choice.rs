//! The bounded tracker's settings chosen on the Simon-Says captures.
//!
//! The tracker's L1 weight trades two errors that depend on the rig: shrinkage (every active
//! control is pulled towards 0 by about λ/(2e_j), e_j the mean squared per-point motion of
//! its shape; large on rigs of small, local shapes) against spurious controls (a weak L1
//! lets cheap shapes explain noise and identity mismatch; on rigs whose controls are not
//! identifiable from geometry the L1 is what picks the sparse, semantic answer). No single
//! weight suits every rig (`facecal experiment --l1 W`). The captures hold the answer: each
//! was asked for with known controls c*. [`choose_tracker`] tracks them with the calibrated
//! rig over a grid of weights (the given weight × {0.1, 0.3, 1, 3, 10}), with and without
//! debiasing ([`BoundedOptions::debias`]), and keeps the setting with the lowest mean
//! control error |c − c*|. The given setting wins ties.

use super::{align_all, static_points};
use crate::error::Result;
use crate::expressions::ResolvedSet;
use crate::rig::{ParamSubset, Rig, RigExt};
use crate::tracker::bounded::{BoundedOptions, BoundedTracker};
use crate::tracker::spec::bounded_spec;
use crate::tracker::{TrackRequest, Tracker};
use serde::Serialize;

/// Strengths at which [`choose_tracker`] tracks each capture (blended with the neutral).
pub const STRENGTHS: [f64; 3] = [1.0, 0.5, 0.25];

/// Factors on the given L1 weight that [`choose_tracker`] tries.
pub const L1_FACTORS: [f64; 5] = [0.1, 0.3, 1.0, 3.0, 10.0];

/// One setting tried.
#[derive(Clone, Debug, Serialize)]
pub struct TrackerCandidate {
    /// L1 weight (at length scale 1).
    pub l1: f64,
    /// Debiased L1.
    pub debias: bool,
    /// Mean |c − c*| over the captures and the controls.
    pub control_mae: f64,
}

/// What [`choose_tracker`] found.
#[derive(Clone, Debug, Serialize)]
pub struct TrackerChoice {
    /// The chosen options.
    pub chosen: BoundedOptions,
    /// The chosen tracker as a `--tracker` spec (what the rig file records).
    pub spec: String,
    /// The given options' error (the first candidate).
    pub given_mae: f64,
    /// Every setting tried, the given one first.
    pub candidates: Vec<TrackerCandidate>,
}

/// Chooses the bounded tracker's L1 weight and debiasing for the rig at `theta` on the
/// captures of `set` (raw: they are aligned to the rig's rest here). See the module docs.
pub fn choose_tracker(
    rig: &dyn Rig,
    theta: &[f64],
    set: &ResolvedSet,
    captures: &[Vec<f64>],
    given: &BoundedOptions,
) -> Result<TrackerChoice> {
    let rest = rig.rest(theta);
    let points = static_points(set, rig.n_points());
    let aligned = align_all(captures, &rest, points.as_deref());
    // Each capture at full, half and quarter strength (blended with the neutral capture),
    // so that the choice also sees weak expressions, as in a performance.
    let neutral = set
        .expressions
        .iter()
        .position(|e| e.controls.iter().all(|v| *v == 0.0));
    // Without a neutral capture (or for the neutral itself) only full strength.
    let mut targets: Vec<Vec<f64>> = Vec::new();
    let mut wanted: Vec<Vec<f64>> = Vec::new();
    for (i, (a, e)) in aligned.iter().zip(&set.expressions).enumerate() {
        let nv = neutral.filter(|&k| k != i).map(|k| &aligned[k]);
        let strengths = if nv.is_some() {
            &STRENGTHS[..]
        } else {
            &STRENGTHS[..1]
        };
        for &alpha in strengths {
            targets.push(match nv {
                Some(nv) => nv.iter().zip(a).map(|(n, x)| n + alpha * (x - n)).collect(),
                None => a.clone(),
            });
            wanted.push(e.controls.iter().map(|c| alpha * c).collect());
        }
    }
    let reqs: Vec<TrackRequest> = targets.iter().map(|a| TrackRequest::new(a)).collect();
    let mut settings = vec![(given.l1, given.debias)];
    for debias in [false, true] {
        for f in L1_FACTORS {
            // Three significant digits, so that the recorded spec reads as it was tried.
            let l1: f64 = format!("{:.2e}", given.l1 * f)
                .parse()
                .unwrap_or(given.l1 * f);
            let s = (l1, debias);
            if !settings.contains(&s) {
                settings.push(s);
            }
        }
    }
    let n = rig.n_controls().max(1) as f64;
    let mut candidates = Vec::with_capacity(settings.len());
    // The preparation (an affine rig's J and JᵀJ) does not depend on the L1 settings: every
    // candidate after the first reuses it, with no parameter changed.
    let mut reuse = None;
    let unchanged = ParamSubset::from_blocks(Vec::new());
    for (l1, debias) in settings {
        let opts = BoundedOptions {
            l1,
            debias,
            ..given.clone()
        };
        let tracker = BoundedTracker::new(opts);
        let prepared = tracker.prepare_reusing(rig, theta, reuse.take(), &unchanged)?;
        let results = prepared.track_many(&reqs)?;
        reuse = prepared.into_reusable();
        let total: f64 = results
            .iter()
            .zip(&wanted)
            .map(|(r, w)| {
                r.controls
                    .iter()
                    .zip(w)
                    .map(|(a, b)| (a - b).abs())
                    .sum::<f64>()
                    / n
            })
            .sum();
        candidates.push(TrackerCandidate {
            l1,
            debias,
            control_mae: total / results.len().max(1) as f64,
        });
    }
    let best = candidates.iter().enumerate().fold(0, |b, (i, c)| {
        if c.control_mae < candidates[b].control_mae {
            i
        } else {
            b
        }
    });
    let chosen = BoundedOptions {
        l1: candidates[best].l1,
        debias: candidates[best].debias,
        ..given.clone()
    };
    tracing::info!(
        "tracker choice: l1 {} debias {} (control MAE on the captures {:.5}, given {:.5})",
        chosen.l1,
        chosen.debias,
        candidates[best].control_mae,
        candidates[0].control_mae
    );
    Ok(TrackerChoice {
        spec: bounded_spec(&chosen),
        chosen,
        given_mae: candidates[0].control_mae,
        candidates,
    })
}
