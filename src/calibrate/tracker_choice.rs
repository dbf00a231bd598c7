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
//! control error |c − c*| among those *significantly* better than the given one: the
//! paired difference of the per-capture errors (given − candidate, one value per capture,
//! its strengths summed) must exceed [`SIGNIFICANCE`] standard errors. Otherwise the given
//! setting stays. Without this rule a setting that wins by chance on 22 noisy captures
//! replaces a sound default: on the small joint rig at noise 0.02 (150 vertices) the debiased
//! L1 wins on the captures at t = 0.4-1.5 and is worse on held-out takes (README, "The tracker
//! chosen on the captures"), while on the rigs where the choice pays (demo, PCA) the winners
//! have t = 2.0-5.4.

use super::{align_all, static_points};
use crate::error::Result;
use crate::expressions::ResolvedSet;
use crate::rig::{ParamSubset, Rig, RigExt};
use crate::tracker::bounded::{BoundedOptions, BoundedTracker};
use crate::tracker::spec::bounded_spec;
use crate::tracker::{TrackRequest, Tracker};
use rand::SeedableRng;
use serde::Serialize;

/// Strengths at which [`choose_tracker`] tracks each capture (blended with the neutral).
pub const STRENGTHS: [f64; 3] = [1.0, 0.5, 0.25];

/// How many standard errors a candidate's paired improvement over the given setting must
/// reach to replace it (see the module docs).
pub const SIGNIFICANCE: f64 = 2.0;

/// Points above which a rig that is not affine in its controls gets no tracker choice by
/// default ([`is_default_for`]).
pub const DEFAULT_MAX_POINTS: usize = 10_000;

/// Whether `calibrate` chooses the tracker without being asked: on every rig affine in its
/// controls (blendshape, PCA: tracking is one prepared linear solve) and on nonlinear rigs up
/// to [`DEFAULT_MAX_POINTS`] points. The choice tracks every capture 30 times, minutes on a
/// skinned 26,719-vertex joint rig.
pub fn is_default_for(rig: &dyn Rig) -> bool {
    rig.is_affine_in_c() || rig.n_points() <= DEFAULT_MAX_POINTS
}

/// The seed of the pixel noise of [`choose_tracker_seen`].
const PIXEL_NOISE_SEED: u64 = 0x1a2d;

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
    /// Paired t statistic of its improvement over the given setting (per-capture errors;
    /// 0 for the given one, negative where it is worse).
    pub t: f64,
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
    choose_tracker_seen(rig, theta, set, captures, given, None, 0.0)
}

/// [`choose_tracker`] for a tracker that sees the captures through `view` (landmarks, a
/// camera: a [`crate::rig::LandmarkRig`] of `rig`): the blended captures are observed through
/// it with Gaussian noise of `pixel_noise` px (2D: the detector's noise) and tracked on it.
/// The noise matters: from clean landmarks a debiased tracker at the default L1 weight looks
/// best and then lets confusable controls wander on a noisy performance (demo rig, seed 7,
/// `facecal experiment --rigs demo --seeds 7 --noise 0.005 --landmarks`: calibrated control
/// MAE 0.041 chosen on clean landmarks, 0.017 chosen with the takes' 0.5 px).
pub fn choose_tracker_seen(
    rig: &dyn Rig,
    theta: &[f64],
    set: &ResolvedSet,
    captures: &[Vec<f64>],
    given: &BoundedOptions,
    view: Option<&crate::rig::LandmarkRig>,
    pixel_noise: f64,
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
    // The capture each target comes from: the significance test pairs per-capture errors.
    let mut owner: Vec<usize> = Vec::new();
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
            owner.push(i);
        }
    }
    if let Some(v) = view {
        // As the camera sees them, with its detector's noise (seeded: the choice is
        // reproducible).
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(PIXEL_NOISE_SEED);
        targets = targets
            .iter()
            .map(|t| {
                let mut o = v.observe(t);
                if v.camera().is_some() {
                    for x in o.iter_mut() {
                        *x += v.unit() * pixel_noise * crate::synth::gaussian(&mut rng);
                    }
                }
                o
            })
            .collect();
    }
    let rig: &dyn Rig = match view {
        Some(v) => v,
        None => rig,
    };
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
    let mut candidates: Vec<TrackerCandidate> = Vec::with_capacity(settings.len());
    let mut given_per_capture: Vec<f64> = Vec::new();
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
        let mut per_capture = vec![0.0; captures.len()];
        for ((r, w), &k) in results.iter().zip(&wanted).zip(&owner) {
            per_capture[k] += r
                .controls
                .iter()
                .zip(w)
                .map(|(a, b)| (a - b).abs())
                .sum::<f64>()
                / n;
        }
        let total: f64 = per_capture.iter().sum();
        if candidates.is_empty() {
            given_per_capture = per_capture.clone();
        }
        candidates.push(TrackerCandidate {
            l1,
            debias,
            control_mae: total / results.len().max(1) as f64,
            t: paired_t(&given_per_capture, &per_capture),
        });
    }
    let best = candidates.iter().enumerate().fold(0, |b, (i, c)| {
        if c.t > SIGNIFICANCE && c.control_mae < candidates[b].control_mae {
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
        "tracker choice: l1 {} debias {} (control MAE on the captures {:.5}, given {:.5}, t {:.2})",
        chosen.l1,
        chosen.debias,
        candidates[best].control_mae,
        candidates[0].control_mae,
        candidates[best].t
    );
    Ok(TrackerChoice {
        spec: bounded_spec(&chosen),
        chosen,
        given_mae: candidates[0].control_mae,
        candidates,
    })
}

/// Paired t statistic of the improvement `given − candidate` (one pair per capture): the mean
/// difference over its standard error. 0 when the two agree everywhere; +∞ when the candidate
/// is better by the same amount on every capture.
fn paired_t(given: &[f64], candidate: &[f64]) -> f64 {
    let k = given.len();
    if k < 2 {
        return 0.0;
    }
    let d: Vec<f64> = given.iter().zip(candidate).map(|(a, b)| a - b).collect();
    let mean = d.iter().sum::<f64>() / k as f64;
    let var = d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (k - 1) as f64;
    let se = (var / k as f64).sqrt();
    if se > 0.0 {
        mean / se
    } else if mean > 0.0 {
        f64::INFINITY
    } else if mean < 0.0 {
        f64::NEG_INFINITY
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::{is_default_for, paired_t, DEFAULT_MAX_POINTS};
    use crate::rig::joint::JointOutput;
    use crate::synth::joint::{synth_joint_rig, SynthJointOptions};

    #[test]
    fn the_choice_is_the_default_except_on_large_nonlinear_rigs() {
        assert!(is_default_for(&crate::rig::demo::demo_rig()));
        let skinned = |n_vertices| {
            let mut r = synth_joint_rig(SynthJointOptions {
                n_vertices,
                ..SynthJointOptions::small(1)
            })
            .unwrap();
            r.set_output(JointOutput::Vertices).unwrap();
            r
        };
        assert!(is_default_for(&skinned(150)));
        assert!(!is_default_for(&skinned(DEFAULT_MAX_POINTS + 1)));
    }

    #[test]
    fn the_paired_t_statistic_is_the_mean_improvement_over_its_standard_error() {
        // Differences 1, 2, 3: mean 2, sd 1, se 1/√3.
        let t = paired_t(&[2.0, 4.0, 6.0], &[1.0, 2.0, 3.0]);
        assert!((t - 2.0 * 3f64.sqrt()).abs() < 1e-12, "{t}");
        // A candidate worse on average has t < 0; identical errors give 0.
        assert!(paired_t(&[1.0, 2.0, 3.0], &[2.0, 4.0, 6.0]) < 0.0);
        assert_eq!(paired_t(&[1.0, 2.0], &[1.0, 2.0]), 0.0);
        // A uniform improvement is infinitely significant; one capture proves nothing.
        assert_eq!(paired_t(&[2.0, 3.0], &[1.0, 2.0]), f64::INFINITY);
        assert_eq!(paired_t(&[2.0], &[1.0]), 0.0);
    }
}
