//! Controlled experiments: a synthetic performer nobody tuned to, its Simon-Says captures and
//! held-out takes (a range of motion and speech, with the same capture noise), and the rigs
//! a user could track them with, and two references:
//!
//! - `template`: the rig as shipped, with the template's neutral;
//! - `fitted`: the template's shapes on the captured neutral (what a user gets without
//!   facecal: `rig fit --neutral captures/neutral.obj`);
//! - `calibrated`: Simon-Says calibration (Eq. 32/33) of the template to the captures;
//! - `fine-tuned`: the calibrated rig with a tracking rig θ_T fine-tuned in four stages (Eq. 35);
//! - `true`: the performer's own linear rig (θ*, the true neutral), where it exists — the
//!   headroom; its errors come from what no rig of the framework can represent (response
//!   curves, correctives) and from the noise of the takes;
//! - `oracle`: [`synth::oracle_rig`], the performer's own geometry change for each control
//!   alone (its mixing included) as a linear rig on the true neutral — the best a linear
//!   tracking rig can do; a Simon-Says set whose expressions move several controls at once
//!   (both sides of a face, four brow controls) shows only their sums, so calibration cannot
//!   reach it in general.
//!
//! A [`Trial`] is one performer; [`sweep`] runs trials over rigs × noise levels × seeds and
//! [`summarise`] reduces them to means and ratios against the fitted rig. `facecal experiment`
//! prints, reports and writes them; `facecal demo` is one trial plus retargeting.

use crate::calibrate::{align_all, align_capture, calibrate, static_points, CalibrateOptions};
use crate::calibrate::{choose_tracker_seen, CalibrationReport, NoiseEstimate, TrackerChoice};
use crate::error::{Error, Result};
use crate::expressions::{ExpressionSet, ResolvedSet};
use crate::finetune::{finetune_with, FinetuneOptions, FinetuneReport, RunControl};
use crate::io::AnyRig;
use crate::metrics::{self, Classes, EvalReport};
use crate::rig::{OutputKind, Rig, RigExt};
use crate::synth::{self, Performer, SynthOptions};
use crate::track::{track_sequence, SequenceOptions};
use crate::tracker::bounded::{BoundedOptions, BoundedTracker};
use serde::Serialize;

/// The tracking rigs of a trial, in the order they are reported.
pub const RIGS: [&str; 6] = [
    "template",
    "fitted",
    "calibrated",
    "fine-tuned",
    "true",
    "oracle",
];
/// The held-out takes of a trial.
pub const TAKES: [&str; 3] = ["rom", "speech", "singles"];
/// Noise levels are given relative to a face of this size (cm): a level x on a rig whose face
/// is s units wide is a standard deviation of x · s / 15 rig units.
pub const REFERENCE_FACE_CM: f64 = 15.0;

/// The size of a rig's face: its width, the extent along x (left–right in ARKit, ICT,
/// FLAME and glTF faces) between the 1st and 99th percentile of the points its controls move
/// (the `face` region), in rig units; 1 for rigs without vertices. The ICT-FaceKit face is
/// 16.2 cm wide by this measure.
pub fn face_size(rig: &dyn Rig, set: &ResolvedSet) -> f64 {
    if rig.output_kind() != OutputKind::Vertices {
        return 1.0;
    }
    let rest = rig.rest(rig.params());
    let np = rig.n_points();
    let pts: Vec<usize> = match set.regions.get("face") {
        Some(f) if f.len() >= 3 => f.iter().map(|&p| p as usize).collect(),
        _ => (0..np).collect(),
    };
    let mut x: Vec<f64> = pts.iter().map(|&p| rest[3 * p]).collect();
    x.sort_by(f64::total_cmp);
    let k = x.len() / 100;
    (x[x.len() - 1 - k] - x[k]).max(1e-9)
}

/// One performer's settings.
#[derive(Clone, Debug)]
pub struct TrialOptions {
    /// Seed of the performer (and of its noise, mistakes and takes).
    pub seed: u64,
    /// Capture noise: standard deviation per coordinate in rig units, on the Simon-Says
    /// captures and on the takes.
    pub noise: f64,
    /// The generator's profile ([`synth::Profile`]: `hard` by default).
    pub profile: synth::Profile,
    /// The performer makes its profile's mistakes (default true).
    pub mistakes: bool,
    /// The performer's neutral (a person's mesh), else a smooth random change of the rig's.
    pub identity: Option<Vec<f64>>,
    /// Frames per ramp of the range of motion.
    pub rom_frames_per_ramp: usize,
    /// Frames of the speech take and of the single-controls take.
    pub speech_frames: usize,
    /// Calibration settings (None: the framework's defaults).
    pub calibrate: Option<CalibrateOptions>,
    /// Fine-tuning settings (None: the framework's defaults).
    pub finetune: Option<FinetuneOptions>,
    /// Skip fine-tuning (the `fine-tuned` rig is then not scored).
    pub skip_finetune: bool,
    /// Do not score the performer's true rig and the oracle rig (nor choose their trackers):
    /// for checks that compare only template, fitted, calibrated and fine-tuned rigs.
    pub skip_references: bool,
    /// The bounded tracker's options for fine-tuning and for scoring every rig (L1 weight at
    /// length scale 1, debiasing; the defaults: [`BoundedOptions::default`]).
    pub tracker: BoundedOptions,
    /// Track the calibrated and fine-tuned rigs with the tracker chosen on the captures
    /// ([`crate::calibrate::choose_tracker`], as `calibrate` does by default; default true);
    /// the other rigs keep `tracker`.
    pub select_tracker: bool,
    /// Keep the tracked controls of every run (for charts).
    pub keep_runs: bool,
    /// Track every rig from 2D landmarks instead of meshes: the takes seen through a
    /// webcam-like camera with [`synth::view::PIXEL_NOISE`] px noise
    /// ([`synth::view::default_view`]: the template's landmark set, or 68 spread over its
    /// moving points), each frame's head pose solved with its controls, fine-tuning through
    /// that landmark tracker. Controls the landmarks cannot see are left out of the scores.
    pub landmarks: Option<LandmarkOptions>,
}

/// The view of [`TrialOptions::landmarks`].
#[derive(Clone, Debug, Default)]
pub struct LandmarkOptions {
    /// The template's landmark set (None: [`synth::view::SPREAD_LANDMARKS`] spread).
    pub set: Option<crate::rig::LandmarkSet>,
}

/// A control the landmarks cannot see: at full strength it moves no landmark by this many
/// pixels (the synthetic camera's pixel noise).
pub const UNSEEN_PIXELS: f64 = synth::view::PIXEL_NOISE;

/// The controls of `view` (of a rig at θ) that move no landmark by [`UNSEEN_PIXELS`] at full
/// strength (from the rest): what 2D landmarks cannot see at all.
pub fn unseen_controls(view: &crate::rig::LandmarkRig, theta: &[f64]) -> Vec<usize> {
    let n = view.n_controls();
    let zero = vec![0.0; n];
    let rest = view.pixels_of(&view.eval(&zero, theta));
    (0..n)
        .filter(|&j| {
            let (lo, hi) = view.bounds()[j];
            let v = if hi.is_finite() && hi > 0.0 {
                hi.min(1.0)
            } else {
                -(lo.max(-1.0))
            };
            let mut c = zero.clone();
            c[j] = v;
            let px = view.pixels_of(&view.eval(&c, theta));
            let moved = px
                .chunks(2)
                .zip(rest.chunks(2))
                .map(|(a, b)| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt())
                .fold(0.0, f64::max);
            moved < UNSEEN_PIXELS
        })
        .collect()
}

impl Default for TrialOptions {
    fn default() -> Self {
        TrialOptions {
            seed: 1,
            noise: SynthOptions::default().noise,
            profile: synth::Profile::Hard,
            mistakes: true,
            identity: None,
            rom_frames_per_ramp: 10,
            speech_frames: 240,
            calibrate: None,
            finetune: None,
            skip_finetune: false,
            skip_references: false,
            tracker: BoundedOptions::default(),
            select_tracker: true,
            keep_runs: false,
            landmarks: None,
        }
    }
}

impl TrialOptions {
    /// The performer's generator settings: the profile's, at the trial's seed and noise.
    pub fn synth_options(&self) -> SynthOptions {
        let mut so = SynthOptions::of_profile(self.profile);
        so.seed = self.seed;
        so.noise = self.noise;
        if !self.mistakes {
            so.mistakes = synth::MistakeOptions::none();
        }
        so
    }
}

/// Errors of one tracking rig on one take.
#[derive(Clone, Debug, Serialize)]
pub struct RigScore {
    /// One of [`RIGS`].
    pub rig: String,
    /// One of [`TAKES`].
    pub take: String,
    /// Mean absolute control error against the ground truth (per control and frame).
    pub control_mae: f64,
    /// Mean absolute error of the controls whose truth is 0 (spurious activations).
    pub spurious_mae: f64,
    /// Mean over frames of the per-vertex RMS distance of R(T(v; θ_T); θ_R) to the frames.
    pub geometry_rms: f64,
    /// MAE per control (the rig's order).
    pub per_control_mae: Vec<f64>,
}

/// The tracked result of one rig on one take, with its full metrics.
#[derive(Clone, Debug)]
pub struct TrackedRun {
    /// One of [`RIGS`].
    pub rig: String,
    /// One of [`TAKES`].
    pub take: String,
    /// Tracked controls (frames × controls).
    pub controls: Vec<Vec<f64>>,
    /// Metrics against the truth (Section 6.5), with the per-vertex geometry error.
    pub eval: EvalReport,
}

/// How far a rig's expression shapes are from the performer's.
#[derive(Clone, Debug, Serialize)]
pub struct ShapeError {
    /// One of [`RIGS`].
    pub rig: String,
    /// ‖S − S*‖ / ‖S*‖ over the controls the expression set uses and the points of the face,
    /// with S_j = R(e_j) − R(0) the rig's shape of control j and S*_j the performer's true
    /// (noise-free) geometry change when asked for control j alone.
    pub relative: f64,
    /// The same per control: (name, ‖S_j − S*_j‖ / ‖S*_j‖).
    pub per_control: Vec<(String, f64)>,
}

/// One performer tracked with every rig.
#[derive(Clone, Debug, Serialize)]
pub struct TrialResult {
    /// Seed.
    pub seed: u64,
    /// Capture noise (rig units).
    pub noise: f64,
    /// Per rig and take.
    pub scores: Vec<RigScore>,
    /// Per rig.
    pub shape_errors: Vec<ShapeError>,
    /// The calibration's report (with its noise estimate).
    pub calibration: CalibrationReport,
    /// The fine-tuning report (None when skipped).
    pub finetune: Option<FinetuneReport>,
    /// The tracker chosen on the captures for the calibrated rig
    /// ([`TrialOptions::select_tracker`]).
    pub tracker_choice: Option<TrackerChoice>,
    /// The trackers chosen the same way for the reference rigs (`true`, `oracle`), so that
    /// the calibrated rig is compared with them at the same kind of tracker: (rig, spec).
    pub reference_trackers: Vec<(String, String)>,
    /// Seconds per step.
    pub seconds: Vec<(String, f64)>,
    /// The injected mistakes (expression, control, value).
    pub mistakes: Vec<synth::Mistake>,
    /// Every tracking run (when [`TrialOptions::keep_runs`]).
    #[serde(skip)]
    pub runs: Vec<TrackedRun>,
    /// With [`TrialOptions::landmarks`]: the controls the landmarks cannot see (left out of
    /// every score), by name.
    pub unseen_controls: Vec<String>,
    /// Ground truth per take (when [`TrialOptions::keep_runs`]).
    #[serde(skip)]
    pub truth: Vec<(String, Vec<Vec<f64>>)>,
    /// θ_T of the fine-tuned rig (on the calibrated rig's layout).
    #[serde(skip)]
    pub theta_t: Vec<f64>,
    /// The calibrated rig.
    #[serde(skip)]
    pub calibrated: Option<AnyRig>,
}

impl TrialResult {
    /// The score of `rig` on `take`.
    pub fn score(&self, rig: &str, take: &str) -> Option<&RigScore> {
        self.scores.iter().find(|s| s.rig == rig && s.take == take)
    }
    /// Mean over the takes of a score field, for `rig` (None when it was not scored).
    pub fn mean(&self, rig: &str, f: fn(&RigScore) -> f64) -> Option<f64> {
        let v: Vec<f64> = self.scores.iter().filter(|s| s.rig == rig).map(f).collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    }
    /// The relative shape error of `rig`.
    pub fn shape_error(&self, rig: &str) -> Option<f64> {
        self.shape_errors
            .iter()
            .find(|s| s.rig == rig)
            .map(|s| s.relative)
    }
    /// The calibration's noise estimate.
    pub fn noise_estimate(&self) -> Option<&NoiseEstimate> {
        self.calibration.noise.as_ref()
    }
}

/// The performer's takes: geometry and truth.
struct Takes {
    frames: Vec<Vec<Vec<f64>>>,
    truth: Vec<Vec<Vec<f64>>>,
    /// With [`TrialOptions::landmarks`]: the takes as pixels (F × 2K) and the view.
    seen: Option<Seen>,
}

/// `rig` (at its θ) as `seen`'s camera sees it (None without landmarks).
fn view_of<'r>(
    seen: Option<&Seen>,
    rig: &'r dyn Rig,
) -> Result<Option<crate::rig::LandmarkRig<'r>>> {
    seen.map(|s| {
        crate::rig::LandmarkRig::new(rig, rig.params(), s.set.clone(), Some(s.camera.clone()))
    })
    .transpose()
}

/// The takes seen through the synthetic camera.
struct Seen {
    set: crate::rig::LandmarkSet,
    camera: crate::rig::Camera,
    pixels: Vec<Vec<Vec<f64>>>,
    /// The controls left out of the scores ([`unseen_controls`] of the template).
    unseen: Vec<usize>,
}

/// Runs one trial: the performer of `o` for `template` (a rig with vertex outputs) performs
/// `set`; every rig of [`RIGS`] tracks the held-out takes.
pub fn run_trial(
    template: &AnyRig,
    set: &ExpressionSet,
    o: &TrialOptions,
    progress: &dyn Fn(&str),
) -> Result<TrialResult> {
    let t_rig = template.as_rig();
    if t_rig.output_kind() != OutputKind::Vertices {
        return Err(Error::invalid(format!(
            "a {} rig without vertices cannot make mesh captures",
            t_rig.framework()
        )));
    }
    let mut seconds = Vec::new();
    let mut t = std::time::Instant::now();
    let mut lap = |name: &str, seconds: &mut Vec<(String, f64)>| {
        seconds.push((name.to_string(), t.elapsed().as_secs_f64()));
        t = std::time::Instant::now();
    };
    progress("synthetic performer");
    let resolved = set.resolve(t_rig)?;
    let so = o.synth_options();
    let perf = Performer::new(t_rig, o.identity.as_deref(), &so)?;
    let (caps, mistakes) = synth::captures(t_rig, &perf, &resolved, &so);
    let takes = held_out_takes(t_rig, &perf, &resolved, o);
    lap("synthetic performer", &mut seconds);

    // The fitted rig: the template's shapes on the captured neutral (aligned to the
    // template's frame on the static points).
    let fixed_t = static_points(&resolved, t_rig.n_points());
    let fitted = fitted_rig(template, &resolved, &caps, &fixed_t)?;

    progress("calibration");
    let mut cal = template.clone();
    let copts = o
        .calibrate
        .clone()
        .unwrap_or_else(|| CalibrateOptions::for_framework(t_rig.framework()));
    let calibration = calibrate(cal.as_rig_mut(), &resolved, &caps, &copts)?;
    lap("calibration", &mut seconds);
    let cal_rig = cal.as_rig();
    let set_cal = set.resolve(cal_rig)?;
    let theta_r = cal_rig.params().to_vec();
    let fixed_c = static_points(&set_cal, cal_rig.n_points());
    let tracker = BoundedTracker::new(o.tracker.clone());
    // With landmarks, trackers are chosen on the captures as the camera sees them.
    let tracker_choice = match o.select_tracker {
        true => Some(choose_tracker_seen(
            cal_rig,
            &theta_r,
            &set_cal,
            &caps,
            &o.tracker,
            view_of(takes.seen.as_ref(), cal_rig)?.as_ref(),
            synth::view::PIXEL_NOISE,
        )?),
        false => None,
    };
    let cal_tracker = tracker_choice.as_ref().map_or_else(
        || tracker.clone(),
        |c| BoundedTracker::new(c.chosen.clone()),
    );
    let mut theta_t = theta_r.clone();
    let mut ft_report = None;
    if !o.skip_finetune {
        progress("fine-tuning");
        let view = view_of(takes.seen.as_ref(), cal_rig)?;
        let (th, rep) = finetune_calibrated(
            cal_rig,
            &theta_r,
            &cal_tracker,
            &set_cal,
            &caps,
            &fixed_c,
            o,
            view.as_ref(),
        )?;
        theta_t = th;
        ft_report = Some(rep);
        lap("fine-tuning", &mut seconds);
    }
    let t_params = t_rig.params().to_vec();
    let f_params = fitted.as_rig().params().to_vec();
    let mut rigs: Vec<Scored> = vec![
        ("template", t_rig, &t_params, &fixed_t, &tracker),
        ("fitted", fitted.as_rig(), &f_params, &fixed_t, &tracker),
        ("calibrated", cal_rig, &theta_r, &fixed_c, &cal_tracker),
    ];
    if !o.skip_finetune {
        rigs.push(("fine-tuned", cal_rig, &theta_t, &fixed_c, &cal_tracker));
    }
    // The reference rigs get their own choice on the same captures: "the best a linear rig
    // can do" is with the tracker that suits it.
    let mut reference_trackers = Vec::new();
    let references = match o.skip_references {
        true => None,
        false => {
            let mut truth_rig = template.clone();
            synth::true_rig(truth_rig.as_rig_mut(), &perf)?;
            let oracle: AnyRig = synth::oracle_rig(t_rig, &perf)?.into();
            let mut choose = |name: &str, rig: &dyn Rig| -> Result<BoundedTracker> {
                if !o.select_tracker {
                    return Ok(tracker.clone());
                }
                let c = choose_tracker_seen(
                    rig,
                    rig.params(),
                    &resolved,
                    &caps,
                    &o.tracker,
                    view_of(takes.seen.as_ref(), rig)?.as_ref(),
                    synth::view::PIXEL_NOISE,
                )?;
                reference_trackers.push((name.to_string(), c.spec.clone()));
                Ok(BoundedTracker::new(c.chosen))
            };
            let trackers = [
                choose("true", truth_rig.as_rig())?,
                choose("oracle", oracle.as_rig())?,
            ];
            let params = [
                truth_rig.as_rig().params().to_vec(),
                oracle.as_rig().params().to_vec(),
            ];
            Some(([truth_rig, oracle], trackers, params))
        }
    };
    progress("tracking");
    if let Some((refs, trackers, params)) = &references {
        for (i, name) in ["true", "oracle"].into_iter().enumerate() {
            rigs.push((name, refs[i].as_rig(), &params[i], &fixed_t, &trackers[i]));
        }
    }
    let (scores, runs) = score_rigs(&rigs, &takes, o.keep_runs)?;
    lap("tracking", &mut seconds);
    let shape_errors = shape_errors(t_rig, &perf, &resolved, &rigs);
    Ok(TrialResult {
        seed: o.seed,
        noise: o.noise,
        scores,
        shape_errors,
        calibration,
        finetune: ft_report,
        tracker_choice,
        reference_trackers,
        seconds,
        mistakes,
        runs,
        unseen_controls: takes.seen.as_ref().map_or_else(Vec::new, |s| {
            s.unseen
                .iter()
                .map(|&j| t_rig.control_names()[j].clone())
                .collect()
        }),
        truth: if o.keep_runs {
            TAKES
                .iter()
                .map(|t| t.to_string())
                .zip(takes.truth)
                .collect()
        } else {
            Vec::new()
        },
        theta_t,
        calibrated: Some(cal),
    })
}

/// A rig to score: (name, rig, θ_T, the static points its frames are aligned on, its
/// tracker).
type Scored<'r> = (
    &'r str,
    &'r dyn Rig,
    &'r [f64],
    &'r Option<Vec<usize>>,
    &'r BoundedTracker,
);

/// The held-out takes of the performer ([`TAKES`]): a range of motion, speech and single
/// controls one to four at a time, with their truth.
fn held_out_takes(
    t_rig: &dyn Rig,
    perf: &Performer,
    resolved: &ResolvedSet,
    o: &TrialOptions,
) -> Takes {
    let rom_truth = synth::range_of_motion(resolved, o.seed, o.rom_frames_per_ramp);
    let speech_truth = synth::speech(t_rig, o.seed, o.speech_frames);
    let singles_truth = synth::single_controls(resolved, o.seed, o.speech_frames);
    Takes {
        frames: vec![
            synth::perform(t_rig, perf, &rom_truth, o.noise, o.seed.wrapping_add(4000)),
            synth::perform(
                t_rig,
                perf,
                &speech_truth,
                o.noise,
                o.seed.wrapping_add(5000),
            ),
            synth::perform(
                t_rig,
                perf,
                &singles_truth,
                o.noise,
                o.seed.wrapping_add(5500),
            ),
        ],
        seen: o.landmarks.as_ref().map(|l| {
            let (set, camera) = synth::view::default_view(t_rig, t_rig.params(), l.set.clone());
            let view = crate::rig::LandmarkRig::new(
                t_rig,
                t_rig.params(),
                set.clone(),
                Some(camera.clone()),
            )
            .expect("the synthetic camera sees the template");
            let pixels = [&rom_truth, &speech_truth, &singles_truth]
                .iter()
                .enumerate()
                .map(|(t, take)| {
                    let clean = synth::perform(t_rig, perf, take, 0.0, 0);
                    synth::view::observe(
                        &view,
                        &clean,
                        synth::view::PIXEL_NOISE,
                        o.seed.wrapping_add(6000 + t as u64),
                    )
                })
                .collect();
            let unseen = unseen_controls(&view, t_rig.params());
            Seen {
                set,
                camera,
                pixels,
                unseen,
            }
        }),
        truth: vec![rom_truth, speech_truth, singles_truth],
    }
}

/// The fitted rig: the template's shapes on the captured neutral (aligned to the template's
/// frame on the static points `fixed_t`).
fn fitted_rig(
    template: &AnyRig,
    resolved: &ResolvedSet,
    caps: &[Vec<f64>],
    fixed_t: &Option<Vec<usize>>,
) -> Result<AnyRig> {
    let t_rig = template.as_rig();
    let neutral_idx = resolved
        .expressions
        .iter()
        .position(|e| e.controls.iter().all(|v| *v == 0.0))
        .ok_or_else(|| Error::invalid("the expression set has no neutral expression"))?;
    let rest_t = t_rig.rest(t_rig.params());
    let mut fitted = template.clone();
    let neutral = align_capture(&caps[neutral_idx], &rest_t, fixed_t.clone()).0;
    crate::fit::fit_neutral(&mut fitted, &neutral, crate::fit::Warp::None)?;
    Ok(fitted)
}

/// Fine-tunes the tracker of the calibrated rig (θ_R = `theta_r`) on the captures aligned
/// to its frame on `fixed_c`: (θ_T, the report).
fn finetune_calibrated(
    cal_rig: &dyn Rig,
    theta_r: &[f64],
    tracker: &BoundedTracker,
    set_cal: &ResolvedSet,
    caps: &[Vec<f64>],
    fixed_c: &Option<Vec<usize>>,
    o: &TrialOptions,
    view: Option<&crate::rig::LandmarkRig>,
) -> Result<(Vec<f64>, FinetuneReport)> {
    let rest_r = cal_rig.rest(theta_r);
    let aligned = align_all(caps, &rest_r, fixed_c.as_deref());
    let fo = o
        .finetune
        .clone()
        .unwrap_or_else(|| FinetuneOptions::for_framework(cal_rig.framework()));
    finetune_with(
        cal_rig,
        theta_r,
        tracker,
        set_cal,
        &aligned,
        &fo,
        &RunControl {
            view,
            ..Default::default()
        },
    )
}

/// Every rig tracks every take: the scores, and the runs when `keep_runs`.
fn score_rigs(
    rigs: &[Scored],
    takes: &Takes,
    keep_runs: bool,
) -> Result<(Vec<RigScore>, Vec<TrackedRun>)> {
    let mut scores = Vec::new();
    let mut runs = Vec::new();
    for (name, rig, th_t, points, tracker) in rigs {
        for (ti, take) in TAKES.iter().enumerate() {
            let run = track_take(
                name,
                take,
                *rig,
                th_t,
                tracker,
                &takes.frames[ti],
                &takes.truth[ti],
                points,
                takes.seen.as_ref().map(|s| (s, ti)),
            )?;
            scores.push(RigScore {
                rig: name.to_string(),
                take: take.to_string(),
                control_mae: run.eval.mae,
                spurious_mae: run.eval.spurious.mae,
                geometry_rms: run.eval.geometry.as_ref().map_or(f64::NAN, |g| g.rms_mean),
                per_control_mae: run.eval.per_control.iter().map(|c| c.mae).collect(),
            });
            if keep_runs {
                runs.push(run);
            }
        }
    }
    Ok((scores, runs))
}

/// The expression shapes of the rigs (but the fine-tuned and oracle ones) against the
/// performer's, over the controls the set uses and the face region.
fn shape_errors(
    t_rig: &dyn Rig,
    perf: &Performer,
    resolved: &ResolvedSet,
    rigs: &[Scored],
) -> Vec<ShapeError> {
    let used: Vec<usize> = (0..t_rig.n_controls())
        .filter(|&j| resolved.expressions.iter().any(|e| e.controls[j] != 0.0))
        .collect();
    let face: Vec<usize> = match resolved.regions.get("face") {
        Some(f) if !f.is_empty() => f.iter().map(|&p| p as usize).collect(),
        _ => (0..t_rig.n_points()).collect(),
    };
    let true_shapes = performer_shapes(t_rig, perf, &used);
    rigs.iter()
        .filter(|(name, ..)| !matches!(*name, "fine-tuned" | "oracle"))
        .map(|(name, rig, th, ..)| {
            let (relative, per) = shape_error(*rig, th, &used, &true_shapes, &face);
            ShapeError {
                rig: name.to_string(),
                relative,
                per_control: used
                    .iter()
                    .zip(per)
                    .map(|(&j, e)| (t_rig.control_names()[j].clone(), e))
                    .collect(),
            }
        })
        .collect()
}

/// Tracks one take with one rig (frames aligned to the rig's rigid frame on `points`) and
/// evaluates it against the truth.
fn track_take(
    name: &str,
    take: &str,
    rig: &dyn Rig,
    theta_t: &[f64],
    tracker: &BoundedTracker,
    frames: &[Vec<f64>],
    truth: &[Vec<f64>],
    points: &Option<Vec<usize>>,
    seen: Option<(&Seen, usize)>,
) -> Result<TrackedRun> {
    let so = SequenceOptions {
        align: true,
        align_points: points.clone(),
        ..Default::default()
    };
    let controls = match seen {
        None => track_sequence(rig, theta_t, tracker, frames, &so)?.0,
        Some((s, ti)) => {
            let view =
                crate::rig::LandmarkRig::new(rig, theta_t, s.set.clone(), Some(s.camera.clone()))?;
            let targets: Vec<Vec<f64>> = s.pixels[ti]
                .iter()
                .map(|p| view.target_from_pixels(p))
                .collect();
            crate::track::track_landmark_sequence(&view, theta_t, tracker, &targets, &so, &|| {})?.0
        }
    };
    let rest = rig.rest(rig.params());
    let aligned: Vec<Vec<f64>> = frames
        .iter()
        .map(|f| align_capture(f, &rest, points.clone()).0)
        .collect();
    let all = rig.control_names();
    // With landmarks, the controls they cannot see are left out.
    let unseen: &[usize] = seen.map_or(&[], |(s, _)| &s.unseen);
    let keep: Vec<usize> = (0..all.len()).filter(|j| !unseen.contains(j)).collect();
    let pick = |rows: &[Vec<f64>]| -> Vec<Vec<f64>> {
        rows.iter()
            .map(|r| keep.iter().map(|&j| r[j]).collect())
            .collect()
    };
    let names: Vec<String> = keep.iter().map(|&j| all[j].clone()).collect();
    let mut eval = metrics::evaluate(
        &names,
        &pick(&controls),
        &pick(truth),
        &Classes::by_prefix(&names),
    )?;
    eval.geometry = Some(metrics::geometry_error(rig, &controls, &aligned)?);
    Ok(TrackedRun {
        rig: name.into(),
        take: take.into(),
        controls,
        eval,
    })
}

/// The performer's true geometry change for each control in `used` alone (noise-free).
fn performer_shapes(rig: &dyn Rig, perf: &Performer, used: &[usize]) -> Vec<Vec<f64>> {
    let n = rig.n_controls();
    let zero = vec![0.0; n];
    let base = perf.geometry(rig, &zero);
    used.iter()
        .map(|&j| {
            let mut e = zero.clone();
            e[j] = 1.0;
            crate::linalg::sub(&perf.geometry(rig, &e), &base)
        })
        .collect()
}

fn shape_error(
    rig: &dyn Rig,
    theta: &[f64],
    used: &[usize],
    truth: &[Vec<f64>],
    face: &[usize],
) -> (f64, Vec<f64>) {
    let n = rig.n_controls();
    let zero = vec![0.0; n];
    let base = rig.eval(&zero, theta);
    let (mut num, mut den) = (0.0, 0.0);
    let mut per = Vec::with_capacity(used.len());
    for (&j, t) in used.iter().zip(truth) {
        let mut e = zero.clone();
        e[j] = 1.0;
        let s = rig.eval(&e, theta);
        let (mut a, mut b) = (0.0, 0.0);
        for &p in face {
            for d in 0..3 {
                let q = 3 * p + d;
                a += (s[q] - base[q] - t[q]).powi(2);
                b += t[q].powi(2);
            }
        }
        per.push((a / b.max(1e-300)).sqrt());
        num += a;
        den += b;
    }
    ((num / den.max(1e-300)).sqrt(), per)
}

/// Where the rig of a sweep comes from.
#[derive(Clone, Debug)]
pub struct SweepRig {
    /// Name in tables ("demo", "ict", a file stem…).
    pub name: String,
    /// The template rig.
    pub rig: AnyRig,
    /// The expression set.
    pub set: ExpressionSet,
    /// Person neutrals to use as performers' identities, by seed (seed s takes
    /// `identities[s % len]`); empty: a smooth random change of the rig's neutral.
    pub identities: Vec<Vec<f64>>,
    /// The landmark set the rig ships (ICT-FaceKit: its 68), for [`SweepOptions::landmarks`].
    pub landmarks: Option<crate::rig::LandmarkSet>,
}

/// Sweep settings.
#[derive(Clone, Debug)]
pub struct SweepOptions {
    /// Seeds.
    pub seeds: Vec<u64>,
    /// Noise levels relative to a 15 cm face ([`REFERENCE_FACE_CM`]).
    pub noise_levels: Vec<f64>,
    /// The generator's profile.
    pub profile: synth::Profile,
    /// Performers make their profile's mistakes.
    pub mistakes: bool,
    /// Fine-tuning iterations per stage (None: the defaults, 50 / 50 / 50 / 20).
    pub iterations: Option<usize>,
    /// Skip fine-tuning.
    pub skip_finetune: bool,
    /// Calibrate with the Eq. 32 augmentation (`calibrate`'s default; false:
    /// `calibrate --no-augment`).
    pub augment: bool,
    /// Calibrate with the spurious controls' regions masked out (`calibrate --mask-mistakes`).
    pub mask_mistakes: bool,
    /// Calibrate with the captured neutral smoothed (`calibrate --smooth-neutral`).
    pub smooth_neutral: bool,
    /// Calibrate with the neutral capture alone as the neutral (`calibrate --no-pool-neutral`).
    pub no_pool_neutral: bool,
    /// Calibrate without the robust weights of captures that disagree (config
    /// `prior.robust = false`).
    pub no_robust_weights: bool,
    /// Track from 2D landmarks ([`TrialOptions::landmarks`]).
    pub landmarks: bool,
    /// The tracker's options ([`TrialOptions::tracker`]).
    pub tracker: BoundedOptions,
    /// [`TrialOptions::select_tracker`].
    pub select_tracker: bool,
}

/// One cell of a sweep.
#[derive(Clone, Debug, Serialize)]
pub struct Cell {
    /// Rig name.
    pub rig: String,
    /// Noise level (relative to a 15 cm face).
    pub noise_level: f64,
    /// The trial.
    pub trial: TrialResult,
}

/// Runs every rig × noise level × seed; `progress(done, total, label)` after each cell.
pub fn sweep(
    rigs: &[SweepRig],
    o: &SweepOptions,
    progress: &dyn Fn(usize, usize, &str),
) -> Result<Vec<Cell>> {
    let total = rigs.len() * o.noise_levels.len() * o.seeds.len();
    let mut cells = Vec::with_capacity(total);
    for r in rigs {
        let resolved = r.set.resolve(r.rig.as_rig())?;
        let size = face_size(r.rig.as_rig(), &resolved);
        for &level in &o.noise_levels {
            for &seed in &o.seeds {
                let label = format!("{} noise {level} seed {seed}", r.name);
                progress(cells.len(), total, &label);
                let identity = (!r.identities.is_empty())
                    .then(|| r.identities[(seed as usize) % r.identities.len()].clone());
                let mut finetune = FinetuneOptions::for_framework(r.rig.framework());
                if let Some(it) = o.iterations {
                    finetune = finetune.with_iterations(it);
                }
                let mut calibrate = CalibrateOptions::for_framework(r.rig.framework());
                calibrate.augment = o.augment;
                calibrate.mask_mistakes = o.mask_mistakes;
                calibrate.prior.neutral = o.smooth_neutral;
                calibrate.pool_neutral = !o.no_pool_neutral;
                calibrate.prior.robust = !o.no_robust_weights;
                let to = TrialOptions {
                    seed,
                    noise: level * size / REFERENCE_FACE_CM,
                    profile: o.profile,
                    mistakes: o.mistakes,
                    identity,
                    calibrate: Some(calibrate),
                    finetune: Some(finetune),
                    skip_finetune: o.skip_finetune,
                    tracker: o.tracker.clone(),
                    select_tracker: o.select_tracker,
                    landmarks: o.landmarks.then(|| LandmarkOptions {
                        set: r.landmarks.clone(),
                    }),
                    ..Default::default()
                };
                let trial = run_trial(&r.rig, &r.set, &to, &|_| {})?;
                cells.push(Cell {
                    rig: r.name.clone(),
                    noise_level: level,
                    trial,
                });
            }
        }
    }
    progress(total, total, "done");
    Ok(cells)
}

/// Means over the seeds of one rig and noise level.
#[derive(Clone, Debug, Serialize)]
pub struct SummaryRow {
    /// Rig name.
    pub rig: String,
    /// Noise level (relative to a 15 cm face).
    pub noise_level: f64,
    /// Number of seeds.
    pub seeds: usize,
    /// Per tracking rig of [`RIGS`] (absent when not run): mean control MAE over seeds and takes.
    pub control_mae: Vec<(String, f64)>,
    /// Mean spurious MAE.
    pub spurious_mae: Vec<(String, f64)>,
    /// Mean geometry RMS.
    pub geometry_rms: Vec<(String, f64)>,
    /// Mean relative shape error.
    pub shape_error: Vec<(String, f64)>,
    /// Mean over seeds of the per-seed ratio control MAE / the fitted rig's.
    pub mae_ratio_to_fitted: Vec<(String, f64)>,
    /// Mean over seeds of the shape error / the fitted rig's.
    pub shape_ratio_to_fitted: Vec<(String, f64)>,
    /// Seeds on which the rig's control MAE is below the fitted rig's.
    pub beats_fitted: Vec<(String, usize)>,
    /// Seeds on which the rig's control MAE is below the fitted rig's on every take.
    pub beats_fitted_every_take: Vec<(String, usize)>,
    /// The largest ratio of the calibrated rig's control MAE to the fitted rig's over the
    /// seeds and takes (below 1: calibration helped on every take of every performer).
    pub worst_take_ratio: f64,
    /// The share of the gap between the calibrated rig and the oracle (the performer's own
    /// linear rig) that fine-tuning closes, (cal − ft) / (cal − oracle) of the row's mean
    /// control MAE (NaN: the calibrated rig is not above the oracle, or no fine-tuning).
    pub gap_closed: f64,
    /// Seeds × takes on which fine-tuning did not make the control MAE worse, of all.
    pub finetune_no_worse: (usize, usize),
    /// Mean estimated capture noise / the true noise (calibration's estimate; NaN at noise 0).
    pub noise_estimate_ratio: f64,
}

/// Reduces a sweep to one row per rig and noise level.
pub fn summarise(cells: &[Cell]) -> Vec<SummaryRow> {
    let mut keys: Vec<(String, f64)> = Vec::new();
    for c in cells {
        let k = (c.rig.clone(), c.noise_level);
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    keys.into_iter()
        .map(|(rig, level)| {
            let group: Vec<&TrialResult> = cells
                .iter()
                .filter(|c| c.rig == rig && c.noise_level == level)
                .map(|c| &c.trial)
                .collect();
            let mean = |xs: Vec<f64>| -> Option<f64> {
                (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64)
            };
            let per_rig = |f: &dyn Fn(&TrialResult, &str) -> Option<f64>| -> Vec<(String, f64)> {
                RIGS.iter()
                    .filter_map(|r| {
                        mean(group.iter().filter_map(|t| f(t, r)).collect())
                            .map(|m| (r.to_string(), m))
                    })
                    .collect()
            };
            let ratio = |t: &TrialResult, r: &str, g: fn(&TrialResult, &str) -> Option<f64>| {
                Some(g(t, r)? / g(t, "fitted")?)
            };
            let mae = |t: &TrialResult, r: &str| t.mean(r, |s| s.control_mae);
            let shape = |t: &TrialResult, r: &str| t.shape_error(r);
            // Per scored rig, the trials on which `wins(trial, rig)`.
            let count = |wins: &dyn Fn(&TrialResult, &str) -> bool| -> Vec<(String, usize)> {
                RIGS.iter()
                    .filter(|r| group.iter().any(|t| mae(t, r).is_some()))
                    .map(|r| (r.to_string(), group.iter().filter(|t| wins(t, r)).count()))
                    .collect()
            };
            let below =
                |a: Option<f64>, b: Option<f64>| matches!((a, b), (Some(a), Some(b)) if a < b);
            let take = |t: &TrialResult, r: &str, k: &str| t.score(r, k).map(|s| s.control_mae);
            let beats = count(&|t, r| below(mae(t, r), mae(t, "fitted")));
            let every_take = count(&|t, r| {
                TAKES
                    .iter()
                    .all(|k| below(take(t, r, k), take(t, "fitted", k)))
            });
            let worst_take_ratio = group
                .iter()
                .flat_map(|t| {
                    TAKES.iter().filter_map(move |k| {
                        Some(take(t, "calibrated", k)? / take(t, "fitted", k)?)
                    })
                })
                .fold(f64::NAN, f64::max);
            // Of the row's mean control MAE (the printed columns), where the calibrated rig is
            // above the oracle.
            let mean_of = |r: &str| mean(group.iter().filter_map(|t| mae(t, r)).collect());
            let gap_closed = match (
                mean_of("calibrated"),
                mean_of("fine-tuned"),
                mean_of("oracle"),
            ) {
                (Some(c), Some(f), Some(o)) if c > o => (c - f) / (c - o),
                _ => f64::NAN,
            };
            let pairs: Vec<(f64, f64)> = group
                .iter()
                .flat_map(|t| {
                    TAKES.iter().filter_map(move |k| {
                        Some((take(t, "calibrated", k)?, take(t, "fine-tuned", k)?))
                    })
                })
                .collect();
            SummaryRow {
                beats_fitted_every_take: every_take,
                worst_take_ratio,
                gap_closed,
                finetune_no_worse: (pairs.iter().filter(|(c, f)| f <= c).count(), pairs.len()),
                rig,
                noise_level: level,
                seeds: group.len(),
                control_mae: per_rig(&mae),
                spurious_mae: per_rig(&|t, r| t.mean(r, |s| s.spurious_mae)),
                geometry_rms: per_rig(&|t, r| t.mean(r, |s| s.geometry_rms)),
                shape_error: per_rig(&shape),
                mae_ratio_to_fitted: per_rig(&|t, r| ratio(t, r, mae)),
                shape_ratio_to_fitted: per_rig(&|t, r| ratio(t, r, shape)),
                beats_fitted: beats,
                noise_estimate_ratio: mean(
                    group
                        .iter()
                        .filter(|t| t.noise > 0.0)
                        .filter_map(|t| t.noise_estimate().map(|n| n.sigma / t.noise))
                        .collect(),
                )
                .unwrap_or(f64::NAN),
            }
        })
        .collect()
}

/// The value for `rig` in a row's list.
pub fn lookup(list: &[(String, f64)], rig: &str) -> Option<f64> {
    list.iter().find(|(r, _)| r == rig).map(|(_, v)| *v)
}

/// The ICT-FaceKit folder: `$FACECAL_ICT_DIR`, else `../shared/data/ict-facekit` (the
/// project's data checkout next to the repository).
pub fn default_ict_dir() -> std::path::PathBuf {
    std::env::var_os("FACECAL_ICT_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::PathBuf::from("../shared/data/ict-facekit"))
}

/// A built-in rig of the sweep: `demo` (the embedded demo rig), `ict` (the ICT-FaceKit folder
/// `ict_dir`, performers on its shipped identity meshes), `joint` (the small synthetic
/// MetaHuman-style joint rig, skinned vertices, 15 cm face) or `pca` (a synthetic semantic
/// FLAME-structured rig: 2,000 vertices, 50 expression directions, 97 MetaHuman-style
/// controls); else a `.rig` file.
pub fn builtin_rig(name: &str, ict_dir: &std::path::Path) -> Result<SweepRig> {
    use crate::rig::{JointOutput, PcaParams, PcaRig};
    use crate::synth::flame::{synth_flame, synth_semantic_map};
    use crate::synth::joint::{synth_joint_rig, SynthJointOptions};
    let mut landmarks = None;
    let (rig, identities): (AnyRig, Vec<Vec<f64>>) = match name {
        "demo" => (crate::rig::demo::demo_rig().into(), Vec::new()),
        "ict" => {
            let (rig, report) = crate::io::import::import_rig(ict_dir, &Default::default())?;
            landmarks = report.landmarks;
            let mut ids = Vec::new();
            for i in 0..100 {
                let p = ict_dir.join(format!("identity{i:03}.obj"));
                if !p.is_file() {
                    break;
                }
                let m = crate::io::read_mesh(&p)?;
                if m.positions.len() != rig.n_outputs() {
                    return Err(Error::shape(
                        p.display().to_string(),
                        format!("{} vertices (the rig's)", rig.n_points()),
                        m.positions.len() / 3,
                    ));
                }
                ids.push(m.positions);
            }
            (rig.into(), ids)
        }
        "joint" => {
            let mut r = synth_joint_rig(SynthJointOptions::small(2026))?;
            r.set_output(JointOutput::Vertices)?;
            r.scale_units(10.0)?;
            (r.into(), Vec::new())
        }
        "pca" => {
            use crate::synth::joint::{METAHUMAN_CONTROLS, METAHUMAN_N_PRIMARY};
            let names: Vec<String> = METAHUMAN_CONTROLS[..METAHUMAN_N_PRIMARY]
                .iter()
                .map(|s| s.to_string())
                .collect();
            let mut model = synth_flame(1, 2000, 20, 50);
            // The generator's model is in metres, like FLAME; the rig in cm.
            for x in model
                .v_template
                .iter_mut()
                .chain(model.shapedirs.iter_mut())
                .chain(model.posedirs.iter_mut())
            {
                *x *= 100.0;
            }
            let map = synth_semantic_map(&names, 50, 2);
            let r = PcaRig::from_flame(&model, &map, None, names, &[], PcaParams::Expr)?;
            (r.into(), Vec::new())
        }
        path => {
            let f = crate::io::RigFile::load(std::path::Path::new(path))?;
            landmarks = crate::io::landmarks::default_set(&f.meta, std::path::Path::new(path))?;
            (f.rig, Vec::new())
        }
    };
    let set = synth::default_expression_set(rig.as_rig())?;
    let name = match name {
        "demo" | "ict" | "joint" | "pca" => name.to_string(),
        path => std::path::Path::new(path)
            .file_stem()
            .map_or(path.to_string(), |s| s.to_string_lossy().into_owned()),
    };
    Ok(SweepRig {
        name,
        rig,
        set,
        identities,
        landmarks,
    })
}
