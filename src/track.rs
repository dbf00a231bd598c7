//! Tracking a performance: geometry frames → controls, with warm starts, parallel chunks
//! (identical results for any thread count: the chunking is fixed, not the threads), and
//! robustness to failed frames (Section 5.5: restart, then the average of the neighbours).
//!
//! Optional temporal smoothness (`smooth` = W): each frame's objective gets W‖c_t − c_{t−1}‖²,
//! with c_{t−1} the previous tracked frame's controls (the same vector as the warm start). So
//! that a chunk's first frame has a previous frame too while chunks still run independently,
//! each chunk after the first starts `lead_in` frames early: those frames are tracked (with the
//! same chain of priors) only to build the prior and are then discarded. The result is a
//! function of the frames, the chunk size and the lead-in only — never of the thread count.
//! The influence of the history before the lead-in decays geometrically (by W/(W + curvature)
//! per frame), so the chunk seams are invisible for a long enough lead-in.
//!
//! Frames with a NaN/Inf coordinate are reported ([`SequenceSummary::non_finite`]), never
//! tracked, never used as a warm start or prior, and replaced like failed frames.

use crate::calibrate::align_capture;
use crate::error::{Error, Result};
use crate::rig::units::Length;
use crate::rig::{LandmarkBasis, LandmarkRig, Pose, Rig, RigExt};
use crate::tracker::{PreparedTracker, Prior, TrackRequest, TrackResult, Tracker};
use rayon::prelude::*;
use serde::Serialize;
use std::sync::Arc;

/// Options of [`track_sequence`].
#[derive(Clone, Debug)]
pub struct SequenceOptions {
    /// Frames per chunk; each chunk is tracked in order with warm starts (default 32).
    pub chunk: usize,
    /// Align each frame rigidly to the rig's rest on these points first (None = no alignment).
    pub align_points: Option<Vec<usize>>,
    /// Align at all (default false).
    pub align: bool,
    /// Temporal smoothness weight W ≥ 0 of W‖c_t − c_{t−1}‖² at length scale 1 (a rig in cm;
    /// default 0: none, every frame on its own). It weighs against the mean squared error, so
    /// a rig of length scale s ([`crate::rig::units`]) is tracked with W·s². Needs a tracker
    /// that honours a prior (bounded, lbfgs).
    pub smooth: f64,
    /// With `smooth` > 0: frames tracked before each chunk (after the first) to build its
    /// first frame's prior, then discarded (default 16).
    pub lead_in: usize,
}

impl Default for SequenceOptions {
    fn default() -> Self {
        SequenceOptions {
            chunk: 32,
            align_points: None,
            align: false,
            smooth: 0.0,
            lead_in: 16,
        }
    }
}

/// Summary of a tracked sequence.
#[derive(Clone, Debug, Serialize)]
pub struct SequenceSummary {
    /// Frames tracked.
    pub frames: usize,
    /// Frames that failed twice (not converged, error, NaN) and were replaced by the average of
    /// their neighbours, with the reason.
    pub failed: Vec<(usize, String)>,
    /// Frames that needed a restart from zero.
    pub restarted: Vec<usize>,
    /// Frames with a NaN/Inf coordinate: skipped (also listed in `failed`).
    pub non_finite: Vec<usize>,
    /// Frames per second (wall clock).
    pub fps: f64,
    /// Mean and max of the mean squared per-point residual.
    pub mean_residual: f64,
    /// Max residual.
    pub max_residual: f64,
    /// Without `align`: whether the frames look rigidly moved off the rig ([`rigid_check`]).
    pub rigid_check: Option<RigidCheck>,
}

/// The largest temporal smoothness weight (at length scale 1): far beyond any useful one
/// (1e-3 … 10), below where the prior's terms overflow.
pub const MAX_SMOOTH: f64 = 1e6;

/// Frames sampled by [`rigid_check`].
pub const RIGID_CHECK_FRAMES: usize = 16;

/// A sign that tracked frames are not in the rig's rigid frame (head motion, another
/// placement) and need `--align`: on up to [`RIGID_CHECK_FRAMES`] evenly spaced finite frames,
/// the RMS distance of each frame to the rig at its tracked controls, R(c_f), before and after
/// the best rigid alignment of the frame onto R(c_f) (Kabsch over every point).
#[derive(Clone, Debug, Serialize)]
pub struct RigidCheck {
    /// Frames sampled.
    pub sampled: usize,
    /// Mean over the sampled frames of the RMS distance to R(c_f).
    pub rms: f64,
    /// The same after the best rigid alignment of each frame.
    pub rms_aligned: f64,
    /// Mean over the sampled frames of the rotation angle (degrees) of that alignment.
    pub rotation_deg: f64,
    /// Mean over the sampled frames of the length of its translation, as a share of the
    /// rig's size.
    pub translation_share: f64,
    /// `rms` above 1e-4 of the rig's size and a rigid motion explains much of the residual:
    /// `rms_aligned` < `rms` / 2, or `rms_aligned` < 0.8 `rms` with a mean rotation above
    /// [`MISALIGNED_DEG`] or a translation above [`MISALIGNED_SHARE`] of the rig's size (the
    /// tracker absorbs part of a head motion into the controls, so the residual alone
    /// understates it). `--align` would remove it.
    pub misaligned: bool,
}

/// Mean rotation (degrees) of the frames onto the tracked rig above which [`RigidCheck`] calls
/// a take misaligned (with `rms_aligned` < 0.8 `rms`).
pub const MISALIGNED_DEG: f64 = 0.25;
/// Mean translation, as a share of the rig's size, above which [`RigidCheck`] calls a take
/// misaligned (with `rms_aligned` < 0.8 `rms`).
pub const MISALIGNED_SHARE: f64 = 0.003;

/// [`RigidCheck`] of `frames` tracked as `controls` on `rig` under θ; `None` for a rig whose
/// outputs are not the frames' points.
pub fn rigid_check(
    rig: &dyn Rig,
    theta: &[f64],
    frames: &[Vec<f64>],
    controls: &[Vec<f64>],
) -> Option<RigidCheck> {
    let m = rig.n_outputs();
    if rig.output_kind() != crate::rig::OutputKind::Vertices || m % 3 != 0 || m < 9 {
        return None;
    }
    let ok: Vec<usize> = (0..frames.len().min(controls.len()))
        .filter(|&i| frames[i].len() == m && frames[i].iter().all(|x| x.is_finite()))
        .collect();
    if ok.is_empty() {
        return None;
    }
    let k = ok.len().min(RIGID_CHECK_FRAMES);
    let picks: Vec<usize> = (0..k).map(|j| ok[j * ok.len() / k]).collect();
    let pairs: Vec<(f64, f64, f64, f64)> = picks
        .par_iter()
        .map(|&i| {
            let r = rig.eval(&controls[i], theta);
            let (_, a) = align_capture(&frames[i], &r, None);
            let t = a.translation.iter().map(|x| x * x).sum::<f64>().sqrt();
            (a.rms_before, a.rms_after, a.rotation_deg, t)
        })
        .collect();
    let mean = |f: fn(&(f64, f64, f64, f64)) -> f64| pairs.iter().map(f).sum::<f64>() / k as f64;
    let (rms, rms_aligned) = (mean(|p| p.0), mean(|p| p.1));
    let rotation_deg = mean(|p| p.2);
    let rest = rig.rest(theta);
    let size = (0..3)
        .map(|d| {
            let it = rest.iter().skip(d).step_by(3);
            it.clone().cloned().fold(f64::NEG_INFINITY, f64::max)
                - it.cloned().fold(f64::INFINITY, f64::min)
        })
        .fold(0.0, f64::max);
    let translation_share = if size > 0.0 {
        mean(|p| p.3) / size
    } else {
        0.0
    };
    let moved = rotation_deg > MISALIGNED_DEG || translation_share > MISALIGNED_SHARE;
    Some(RigidCheck {
        sampled: k,
        rms,
        rms_aligned,
        rotation_deg,
        translation_share,
        misaligned: rms.is_finite()
            && rms > 1e-4 * size
            && (rms_aligned < 0.5 * rms || (moved && rms_aligned < 0.8 * rms)),
    })
}

/// Per-frame head poses of 2D landmark frames ([`track_landmark_sequence`]): each frame
/// takes up to [`ROUNDS`](PoseJob::ROUNDS) rounds of the pose for the current controls
/// ([`LandmarkRig::solve_pose`]) and then the controls for that pose with the pose's own
/// first-order directions taken out of the view ([`LandmarkRig::without`]: variable
/// projection), so the controls are what the landmarks show after the best pose for them,
/// not what is left after the last pose.
struct PoseJob<'a> {
    view: &'a LandmarkRig<'a>,
    basis: Option<Arc<LandmarkBasis>>,
    tracker: &'a dyn Tracker,
    theta: &'a [f64],
}

impl PoseJob<'_> {
    const ROUNDS: usize = 3;
    fn track(
        &self,
        target: &[f64],
        warm: Option<(&[f64], Pose)>,
        prior: Option<Prior>,
    ) -> Result<(TrackResult, Pose)> {
        let n = self.view.n_controls();
        let (mut c, mut pose) = match warm {
            Some((c, p)) => (c.to_vec(), p),
            None => (vec![0.0; n], Pose::IDENTITY),
        };
        let mut last = None;
        let basis = self.basis.as_deref();
        for round in 0..Self::ROUNDS {
            let (p, steps) = self
                .view
                .solve_pose_counted(&c, self.theta, basis, target, &pose);
            // The pose did not move for the last controls: they are the answer.
            if steps == 0 && round > 0 {
                break;
            }
            pose = p;
            // The controls are solved on the view blind to the pose's own directions here
            // (variable projection): what a change of pose would explain is not asked of
            // the expression, so pose and controls settle together in a few rounds instead
            // of trading a jaw drop for a nod one round at a time.
            let posed = self.view.posed(&pose, self.basis.as_ref());
            let (posed, target) = match self.view.pose_directions(&c, self.theta, basis, &pose) {
                Some(dirs) => {
                    let blind = posed.without(&dirs);
                    let t = blind.remove(target.to_vec());
                    (blind, t)
                }
                None => (posed, target.to_vec()),
            };
            let prep = self.tracker.prepare(&posed, self.theta)?;
            let r = prep.track(&TrackRequest {
                target: &target,
                warm: Some(&c),
                free: None,
                prior,
                carry: None,
            })?;
            c = r.controls.clone();
            last = Some(r);
        }
        Ok((last.expect("at least one round"), pose))
    }
}

/// Tracks 2D landmark frames with a per-frame head pose: [`track_sequence`]'s chunks, warm
/// starts, smoothing and failure handling, each frame solving the pose and the controls in
/// turn ([`PoseJob`]). Returns the controls, the poses (the head in the rig's frame before
/// the view's camera; the identity for failed frames) and the summary.
pub fn track_landmark_sequence(
    view: &LandmarkRig,
    theta: &[f64],
    tracker: &dyn Tracker,
    frames: &[Vec<f64>],
    o: &SequenceOptions,
    on_frame: &(dyn Fn() + Sync),
) -> Result<(Vec<Vec<f64>>, Vec<Pose>, SequenceSummary)> {
    if view.camera().is_none() {
        return Err(Error::invalid(
            "per-frame head poses are for 2D landmarks; align 3D frames instead",
        ));
    }
    // The landmark rows are formed once: the sequence's own preparation (on `base`) and every
    // frame's posed view share them.
    let basis = view.basis(theta);
    let base = view.posed(&Pose::IDENTITY, basis.as_ref());
    let job = PoseJob {
        view: &base,
        basis,
        tracker,
        theta,
    };
    let poses = std::sync::Mutex::new(vec![Pose::IDENTITY; frames.len()]);
    let o = SequenceOptions {
        align: false,
        ..o.clone()
    };
    let (controls, mut summary) = run_sequence(
        &base,
        theta,
        tracker,
        frames,
        &o,
        on_frame,
        Some((&job, &poses)),
    )?;
    summary.rigid_check = None;
    let poses = poses.into_inner().unwrap_or_else(|e| e.into_inner());
    Ok((controls, poses, summary))
}

/// Tracks every frame with `tracker` on `rig` under θ.
pub fn track_sequence(
    rig: &dyn Rig,
    theta: &[f64],
    tracker: &dyn Tracker,
    frames: &[Vec<f64>],
    o: &SequenceOptions,
) -> Result<(Vec<Vec<f64>>, SequenceSummary)> {
    track_sequence_observed(rig, theta, tracker, frames, o, &|| {})
}

/// [`track_sequence`], calling `on_frame` once per tracked frame (from the worker threads,
/// in no particular order), e.g. for a progress bar.
pub fn track_sequence_observed(
    rig: &dyn Rig,
    theta: &[f64],
    tracker: &dyn Tracker,
    frames: &[Vec<f64>],
    o: &SequenceOptions,
    on_frame: &(dyn Fn() + Sync),
) -> Result<(Vec<Vec<f64>>, SequenceSummary)> {
    run_sequence(rig, theta, tracker, frames, o, on_frame, None)
}

/// The poses of a [`PoseJob`] and where they go, by frame.
type PoseSink<'a> = (&'a PoseJob<'a>, &'a std::sync::Mutex<Vec<Pose>>);

/// [`track_sequence_observed`], with per-frame head poses when `pose` is given.
fn run_sequence(
    rig: &dyn Rig,
    theta: &[f64],
    tracker: &dyn Tracker,
    frames: &[Vec<f64>],
    o: &SequenceOptions,
    on_frame: &(dyn Fn() + Sync),
    pose: Option<PoseSink>,
) -> Result<(Vec<Vec<f64>>, SequenceSummary)> {
    let t0 = std::time::Instant::now();
    if !(0.0..=MAX_SMOOTH).contains(&o.smooth) {
        return Err(Error::invalid(format!(
            "smoothness weight {}: expected a value from 0 to {MAX_SMOOTH:e} (larger ones freeze every frame at the first)",
            crate::error::shown(o.smooth)
        )));
    }
    if o.smooth > 0.0 && !tracker.supports_prior() {
        return Err(Error::invalid(format!(
            "the `{}` tracker does not support temporal smoothness; use bounded or lbfgs, or no --smooth",
            tracker.name()
        )));
    }
    let prep = tracker.prepare(rig, theta)?;
    let rest = rig.rest(theta);
    let n = rig.n_controls();
    let chunk = o.chunk.max(1);
    let non_finite: Vec<Option<usize>> = frames
        .iter()
        .map(|f| f.iter().position(|x| !x.is_finite()))
        .collect();
    let job = ChunkJob {
        prep: prep.as_ref(),
        frames,
        non_finite: &non_finite,
        rest: &rest,
        o,
        smooth: Length {
            scale: rig.length_scale(),
        }
        .apply(o.smooth, 2),
        n,
        chunk,
        on_frame,
        pose,
    };
    let starts: Vec<usize> = (0..frames.len()).step_by(chunk).collect();
    let chunks: Vec<Vec<FrameOut>> = starts.par_iter().map(|&start| job.run(start)).collect();
    let flat: Vec<FrameOut> = chunks.into_iter().flatten().collect();
    let mut controls: Vec<Option<Vec<f64>>> = flat.iter().map(|x| x.0.clone()).collect();
    let mut failed = Vec::new();
    let mut restarted = Vec::new();
    for (i, x) in flat.iter().enumerate() {
        if x.3 {
            restarted.push(i);
        }
        if let Some(e) = &x.2 {
            failed.push((i, e.clone()));
        }
    }
    if let Some(m) = prep.given_up() {
        return Err(Error::numerical(
            format!(
                "tracking stopped after {} of {} frames: {m}",
                flat.iter().filter(|x| x.0.is_some()).count(),
                frames.len()
            ),
            "nothing was written; fix the tracker and run again",
        ));
    }
    // A tracker that failed on every frame (crashed, hung, never converged) leaves nothing to
    // interpolate from: that is an error, not a sequence of zeros.
    if !frames.is_empty() && failed.len() == frames.len() {
        return Err(Error::numerical(
            format!(
                "the tracker failed on every one of the {} frames (frame 0: {})",
                frames.len(),
                failed[0].1
            ),
            "check the tracker (spec, program, timeout) and that the frames belong to this rig",
        ));
    }
    fill_failed(&mut controls, &failed, n);
    let res: Vec<f64> = flat.iter().map(|x| x.1).filter(|x| x.is_finite()).collect();
    let summary = SequenceSummary {
        frames: frames.len(),
        failed,
        restarted,
        non_finite: (0..frames.len())
            .filter(|&i| non_finite[i].is_some())
            .collect(),
        fps: frames.len() as f64 / t0.elapsed().as_secs_f64().max(1e-9),
        mean_residual: if res.is_empty() {
            f64::NAN
        } else {
            res.iter().sum::<f64>() / res.len() as f64
        },
        max_residual: res.iter().cloned().fold(0.0, f64::max),
        rigid_check: None,
    };
    let controls: Vec<Vec<f64>> = controls
        .into_iter()
        .map(|c| c.unwrap_or_else(|| vec![0.0; n]))
        .collect();
    let mut summary = summary;
    if !o.align {
        summary.rigid_check = rigid_check(rig, theta, frames, &controls);
        if let Some(c) = summary.rigid_check.as_ref().filter(|c| c.misaligned) {
            tracing::warn!(
                "the frames do not look like they are in the rig's rigid frame: on {} sampled frames the RMS distance to the tracked rig is {:.3e}, {:.3e} after the best rigid alignment (a mean rotation of {:.2}° and a shift of {:.1}% of the rig's size); the controls are then wrong; track with --align",
                c.sampled,
                c.rms,
                c.rms_aligned,
                c.rotation_deg,
                100.0 * c.translation_share
            );
        }
    }
    Ok((controls, summary))
}

/// One frame's outcome: (controls, residual, why it failed, whether it was restarted cold).
type FrameOut = (Option<Vec<f64>>, f64, Option<String>, bool);

/// What tracking one chunk of a sequence reads.
struct ChunkJob<'a> {
    prep: &'a dyn PreparedTracker,
    frames: &'a [Vec<f64>],
    /// Per frame, its first non-finite coordinate.
    non_finite: &'a [Option<usize>],
    rest: &'a [f64],
    o: &'a SequenceOptions,
    /// The smoothness weight on this rig: `o.smooth`·s².
    smooth: f64,
    n: usize,
    chunk: usize,
    on_frame: &'a (dyn Fn() + Sync),
    pose: Option<PoseSink<'a>>,
}

impl ChunkJob<'_> {
    /// Tracks the chunk of frames from `start` in order (each warm-started from the previous
    /// one, retried cold once on failure); with smoothing, the lead-in frames before it build
    /// the prior first.
    fn run(&self, start: usize) -> Vec<FrameOut> {
        let (frames, o) = (self.frames, self.o);
        let end = (start + self.chunk).min(frames.len());
        let first = if o.smooth > 0.0 {
            start.saturating_sub(o.lead_in)
        } else {
            start
        };
        let mut out: Vec<FrameOut> = Vec::with_capacity(end - start);
        // The chunk's frames (aligned when asked), read by the tracker together.
        let aligned: Vec<Option<Vec<f64>>> = (first..end)
            .map(|i| {
                (o.align && self.non_finite[i].is_none())
                    .then(|| align_capture(&frames[i], self.rest, o.align_points.clone()).0)
            })
            .collect();
        let targets: Vec<&[f64]> = (first..end)
            .map(|i| aligned[i - first].as_deref().unwrap_or(&frames[i]))
            .collect();
        let batch = if self.pose.is_some() {
            None
        } else {
            self.prep.batch(&targets)
        };
        // With head poses: the previous tracked frame's pose, the warm start of the next.
        let mut warm_pose: Option<Pose> = None;
        // The previous tracked frame's controls: warm start and (with smoothing) prior.
        let mut warm: Option<Vec<f64>> = None;
        for i in first..end {
            if i > start {
                (self.on_frame)();
            }
            let f = targets[i - first];
            if let Some(m) = self.prep.given_up() {
                out.push((None, f64::NAN, Some(m), false));
                continue;
            }
            if let Some(k) = self.non_finite[i] {
                // Never tracked, never a warm start or prior.
                out.push((
                    None,
                    f64::NAN,
                    Some(format!(
                        "vertex {} has a non-finite coordinate; frame skipped",
                        k / 3
                    )),
                    false,
                ));
                continue;
            }
            let prev = warm.clone();
            let prior = prev.as_deref().filter(|_| o.smooth > 0.0).map(|p| Prior {
                controls: p,
                weight: self.smooth,
            });
            type Attempt = std::result::Result<(Vec<f64>, f64, Option<Pose>), String>;
            let attempt = |w: Option<&[f64]>| -> Attempt {
                let (r, pose) = match (&batch, self.pose) {
                    (_, Some((job, _))) => job
                        .track(f, w.zip(warm_pose), prior)
                        .map(|(r, p)| (r, Some(p))),
                    (Some(b), None) => b.track(i - first, w, prior).map(|r| (r, None)),
                    (None, None) => self
                        .prep
                        .track(&TrackRequest {
                            target: f,
                            warm: w,
                            free: None,
                            prior,
                            carry: None,
                        })
                        .map(|r| (r, None)),
                }
                .map_err(|e| e.to_string())?;
                if !r.converged {
                    return Err("did not converge".into());
                }
                if let Some(why) = r.unusable(self.n) {
                    return Err(why);
                }
                Ok((r.controls, r.residual, pose))
            };
            let outcome = match attempt(prev.as_deref()) {
                Ok(x) => Ok((x, false)),
                Err(_) => attempt(None).map(|x| (x, true)),
            };
            match outcome {
                Ok(((c, res, pose), cold)) => {
                    warm = Some(c.clone());
                    warm_pose = pose;
                    // Only this chunk's own frames (not its lead-in) report their pose.
                    if let (Some(p), Some((_, sink)), true) = (pose, self.pose, i >= start) {
                        if let Ok(mut s) = sink.lock() {
                            s[i] = p;
                        }
                    }
                    out.push((Some(c), res, None, cold));
                }
                Err(e) => out.push((None, f64::NAN, Some(e), true)),
            }
        }
        if end > start {
            (self.on_frame)();
        }
        // The lead-in frames only built the prior.
        out.split_off(start - first)
    }
}

/// Replaces failed frames by the average of their nearest good neighbours.
fn fill_failed(controls: &mut [Option<Vec<f64>>], failed: &[(usize, String)], n: usize) {
    let good: Vec<Option<Vec<f64>>> = controls.to_vec();
    for (i, _) in failed {
        let prev = (0..*i).rev().find_map(|j| good[j].clone());
        let next = (*i + 1..good.len()).find_map(|j| good[j].clone());
        controls[*i] = Some(match (prev, next) {
            (Some(a), Some(b)) => a.iter().zip(&b).map(|(x, y)| 0.5 * (x + y)).collect(),
            (Some(a), None) | (None, Some(a)) => a,
            (None, None) => vec![0.0; n],
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::{LandmarkRig, RigExt};
    use crate::tracker::bounded::BoundedTracker;

    /// Frames of the demo rig seen through the synthetic camera under a nod and a turn, with
    /// expressions that move the landmarks much as a nod would (a jaw drop, raised brows):
    /// the head pose and the controls come back together, noise-free (a pose that took up
    /// part of the expression would leave it short and the landmarks unexplained).
    #[test]
    fn a_head_pose_and_the_controls_are_solved_together() {
        let rig = crate::rig::demo::demo_rig();
        let theta = rig.params().to_vec();
        let (set, cam) = crate::synth::view::default_view(&rig, &theta, None);
        let view = LandmarkRig::new(&rig, &theta, set, Some(cam)).unwrap();
        let n = rig.n_controls();
        let idx = |name: &str| rig.control_index(name).unwrap();
        let expressions: [&[(&str, f64)]; 3] = [
            &[("jawOpen", 0.8)],
            &[
                ("browInnerUp_L", 0.7),
                ("browInnerUp_R", 0.7),
                ("jawOpen", 0.4),
            ],
            &[
                ("mouthSmile_L", 0.6),
                ("mouthSmile_R", 0.6),
                ("jawOpen", 0.3),
            ],
        ];
        let poses = [
            Pose::IDENTITY.updated([0.12, 0.0, 0.0], [0.0, 0.5, 0.0]),
            Pose::IDENTITY.updated([-0.08, 0.15, 0.02], [0.3, -0.2, 1.0]),
            Pose::IDENTITY.updated([0.1, -0.1, -0.03], [-0.4, 0.0, -0.5]),
        ];
        let truth: Vec<Vec<f64>> = expressions
            .iter()
            .map(|e| {
                let mut c = vec![0.0; n];
                e.iter().for_each(|(name, v)| c[idx(name)] = *v);
                c
            })
            .collect();
        let basis = view.basis(&theta);
        let frames: Vec<Vec<f64>> = truth
            .iter()
            .zip(&poses)
            .map(|(c, p)| view.posed(p, basis.as_ref()).eval(c, &theta))
            .collect();
        let tracker = BoundedTracker::new(Default::default());
        let (got, got_poses, summary) = track_landmark_sequence(
            &view,
            &theta,
            &tracker,
            &frames,
            &SequenceOptions {
                chunk: 1,
                ..Default::default()
            },
            &|| {},
        )
        .unwrap();
        assert!(summary.failed.is_empty(), "{summary:?}");
        for (f, (c, want)) in got.iter().zip(&truth).enumerate() {
            // What is left is the L1 weight's pull in a direction the landmarks barely see
            // (raised brows against a nod: 0.04 px rms); alternating pose and controls three
            // times instead left 0.5-1.3 px and the controls wrong by up to 1.
            let seen = view.posed(&got_poses[f], basis.as_ref()).eval(c, &theta);
            let r = crate::linalg::sub(&seen, &frames[f]);
            let px = crate::linalg::norm(&r) / view.unit() / (r.len() as f64).sqrt();
            assert!(px < 0.1, "frame {f}: {px} px rms left");
            let err = c
                .iter()
                .zip(want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(err < 0.1, "frame {f}: worst control error {err}: {c:?}");
            let turn = (0..3)
                .flat_map(|i| (0..3).map(move |j| (i, j)))
                .map(|(i, j)| (got_poses[f].r[i][j] - poses[f].r[i][j]).abs())
                .fold(0.0, f64::max);
            assert!(turn < 2e-3, "frame {f}: rotation off by {turn}");
        }
    }
}
