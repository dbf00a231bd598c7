//! Semantic tracker fine-tuning (Section 5, Eq. 34-36): change the tracking rig θ_T so the
//! tracker returns the right controls on the Simon-Says captures, differentiating through the
//! tracker implicitly (Eq. 36b), in the four stages of Section 5.2:
//!
//! 1. the decimated tracker T_D (only the expression's controls exist): γ1^D + γ2^D;
//! 2. the full tracker filtered by H = H(|c⁺|) (T_H): γ1^T + γ2^T;
//! 3. as 2, with extra γ1 terms holding the worst spurious controls at c⁺ (still only the
//!    primary columns are optimised);
//! 4. for each of the worst spurious controls (30 by default), its own γ1 term, optimising that
//!    control's columns with the primary columns frozen.
//!
//! Loss (Eq. 35): Σ_k γ1‖T(v_k; θ_T) − c_k⁺‖² + γ2 mean‖R(T(v_k; θ_T); θ_R) − v_k⁺‖² +
//! γε‖θ_T − θ_R‖² with v⁺ = R(c⁺; θ_R); the geometry term is a *mean* over points like the
//! tracker's. Each expression only touches the parameters of its active columns
//! (Section 5.1), so the cost scales with the active controls, not with P. Each stage keeps
//! its best θ_T (the optimiser's best-so-far).
//!
//! Long runs can be interrupted and resumed ([`finetune_with`], [`RunControl`]): a
//! cancellation flag is checked by the optimiser's observer after every step; the run then
//! stops with the best θ_T so far (the stage's best-so-far, kept only if it does not raise the
//! Simon-Says control error, like a finished stage). Checkpoints (θ_T + [`CheckpointInfo`]) are
//! handed to the caller after every stage, every stage-4 sub-stage and on interruption; a
//! resumed run skips the completed stages and starts the current one from the checkpoint θ_T
//! (with its full step budget).
//!
//! Tracker failures do not end a run (as in `track`, Section 5.5): an expression whose
//! tracking fails (an error, e.g. a crashed black box, or non-finite controls) is tracked once
//! more on its own; failing again, it is left out of that step (its loss term and gradient)
//! with a `tracing` warning, and named in the stage's [`StageReport::left_out`]. A stage's
//! control errors are compared over the expressions tracked both before and after. Only when
//! the tracker fails on every expression does the run stop, and then the best θ_T so far is
//! handed to the checkpoint sink first.

pub mod validation;

use crate::error::{Error, Result};
use crate::expressions::ResolvedSet;
use crate::implicit::broyden::{self, Directions};
use crate::implicit::{implicit_adjoint, implicit_gradient, Dvhat, ImplicitOptions};
use crate::linalg;
use crate::optim::lm::CurvatureCarry;
use crate::optim::{self, IterInfo, Method, SgdOptions, StopReason, StopRule};
use crate::rig::{FixedRig, FrameModel, PairTerm, ParamSubset, Rig, RigExt};
use crate::tracker::{
    filter, Differentiability, PreparedTracker, Reusable, TrackRequest, TrackResult, Tracker,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

/// Settings of one stage.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageOptions {
    /// γ1 (control term).
    pub gamma1: f64,
    /// γ2 (geometry term through θ_R, a mean squared error) at length scale 1 (a rig in cm);
    /// γ2/s² on a rig of length scale s ([`crate::rig::units`]), so the term is unitless.
    pub gamma2: f64,
    /// γε (stay close to θ_R: γε‖(θ − θ_R)/u‖², u = s on the entries of θ that are lengths,
    /// [`Rig::length_params`], 1 on the others), so it means the same in any unit.
    pub gamma_eps: f64,
    /// SGD steps.
    pub iters: usize,
}

/// Fine-tuning settings (defaults: Section 5.5).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FinetuneOptions {
    /// SGD learning rate (1e-2 game character / blendshape, 1e-1 MetaHuman / joint). SGD runs
    /// in the coordinates θ/u (u = s, the rig's length scale, on the entries of θ that are
    /// lengths, 1 on angles and maps; [`crate::rig::units`]), so the same rate serves a rig in
    /// any unit.
    pub lr: f64,
    /// Stages to run (default 1, 2, 3, 4).
    pub stages: Vec<u8>,
    /// Stage 1.
    pub stage1: StageOptions,
    /// Stages 2 and 3.
    pub stage23: StageOptions,
    /// Stage 4 (per spurious control).
    pub stage4: StageOptions,
    /// Number of spurious controls of stages 3-4 (default 30).
    pub n_spurious: usize,
    /// Form c⁺ by Eq. 32 with the tracker on θ_R (default true).
    pub augment: bool,
    /// A tracked control above this may count as spurious in c⁺ (default 0.05; it must also
    /// pass [`crate::calibrate::mistakes::check_captures`]' tests).
    pub spurious_threshold: f64,
    /// The capture noise σ for that test and for denoising (default: estimated from the
    /// captures).
    pub noise: Option<f64>,
    /// Fine-tune on the captures with their noise removed by calibration's prior
    /// ([`crate::calibrate::denoise_captures`]; default true): a tracking rig fine-tuned on
    /// noisy captures learns their noise.
    pub denoise: bool,
    /// Keep a stage only when it also lowers the control error on frames like a performance
    /// made of the captures ([`validation`]: half-strength blends and sums of two captures;
    /// default true): a stage that fits the captures it trains on and tracks everything else
    /// worse is undone.
    pub validate: bool,
    /// Judge the stages on frames of held-out captures instead ([`validation`]): every
    /// `hold_out`-th capture that moves the face is kept out of the stages' training (the
    /// controls only those captures ask for are not trained) and the validation frames are
    /// made of those captures alone. None: automatic, 4 for a landmark tracker
    /// ([`RunControl::view`]), off for meshes. A landmark view sees a few dozen points of
    /// each shape, which θ_T can bend to fit every capture it trains on: frames made of those
    /// same captures then cannot tell a stage that learnt something from one that memorised
    /// them. 0 turns it off.
    pub hold_out: Option<usize>,
    /// Source of ∂v̂/∂θ (`exact`, `exact-inverse`, `broyden`: Broyden estimates along the
    /// steepest-descent direction, s chosen by L_Δ once per stage, or `broyden-random-K`):
    /// None = automatic (exact for exact trackers, steepest-descent Broyden for black boxes,
    /// the exact-inverse assumption for other inexact trackers).
    pub dvhat: Option<Dvhat>,
}

impl Default for FinetuneOptions {
    fn default() -> Self {
        FinetuneOptions::for_framework(crate::rig::Framework::Blendshape)
    }
}

impl FinetuneOptions {
    /// Section 5.5's settings: MetaHuman for joint rigs, the game character for the others.
    pub fn for_framework(framework: crate::rig::Framework) -> Self {
        let joint = framework == crate::rig::Framework::Joint;
        FinetuneOptions {
            lr: if joint { 1e-1 } else { 1e-2 },
            stages: vec![1, 2, 3, 4],
            stage1: StageOptions {
                gamma1: 1e4,
                gamma2: 1.0,
                gamma_eps: if joint { 1.0 } else { 1e-2 },
                iters: 50,
            },
            stage23: StageOptions {
                gamma1: 1e3,
                gamma2: 1e-1,
                gamma_eps: if joint { 1e-1 } else { 1e-3 },
                iters: 50,
            },
            stage4: StageOptions {
                gamma1: 1e3,
                gamma2: 1e-1,
                gamma_eps: if joint { 1e-1 } else { 1e-3 },
                iters: if joint { 10 } else { 20 },
            },
            n_spurious: 30,
            augment: true,
            spurious_threshold: 0.05,
            noise: None,
            denoise: true,
            validate: true,
            hold_out: None,
            dvhat: None,
        }
    }
    /// Checks every value's range; the error names the field (e.g. `stage1.gamma_eps`).
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &str, v: f64, want: &str| {
            Err(Error::invalid(format!(
                "fine-tuning option `{field}` = {v}: expected {want}"
            )))
        };
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return bad("lr", self.lr, "a finite learning rate > 0");
        }
        for (name, st) in [
            ("stage1", &self.stage1),
            ("stage23", &self.stage23),
            ("stage4", &self.stage4),
        ] {
            for (f, v) in [
                ("gamma1", st.gamma1),
                ("gamma2", st.gamma2),
                ("gamma_eps", st.gamma_eps),
            ] {
                if !(v.is_finite() && v >= 0.0) {
                    return bad(&format!("{name}.{f}"), v, "a finite weight ≥ 0");
                }
            }
        }
        if let Some(&s) = self.stages.iter().find(|s| !(1..=4).contains(*s)) {
            return bad("stages", s as f64, "stages among 1, 2, 3, 4");
        }
        if self.stages.is_empty() {
            return Err(Error::invalid(
                "fine-tuning option `stages` is empty: expected at least one of 1, 2, 3, 4",
            ));
        }
        if let Some(w) = self.stages.windows(2).find(|w| w[0] >= w[1]) {
            return Err(Error::invalid(format!(
                "fine-tuning option `stages` = {:?}: stage {} {} stage {}; expected each stage at most once, in increasing order (e.g. [1, 2, 3, 4])",
                self.stages,
                w[1],
                if w[0] == w[1] { "repeats" } else { "comes after" },
                w[0]
            )));
        }
        if self.hold_out == Some(1) {
            return bad(
                "hold_out",
                1.0,
                "0 (off) or n ≥ 2 (every n-th capture held out)",
            );
        }
        if !(self.spurious_threshold.is_finite() && self.spurious_threshold >= 0.0) {
            return bad(
                "spurious_threshold",
                self.spurious_threshold,
                "a finite control value ≥ 0",
            );
        }
        if let Some(x) = self.noise.filter(|x| !(x.is_finite() && *x >= 0.0)) {
            return bad("noise", x, "a finite standard deviation ≥ 0");
        }
        Ok(())
    }
    /// The options on a rig of length scale `s` ([`crate::rig::units`]; the one place
    /// fine-tuning scales its length defaults): γ2/s² in every stage. The learning rate and γε
    /// act per entry of θ through its length scale in the descent itself; the tracker scales
    /// its own L1 weight; `noise` is in rig units already.
    pub fn at_length_scale(&self, s: f64) -> FinetuneOptions {
        let l = crate::rig::units::Length { scale: s };
        let mut o = self.clone();
        for st in [&mut o.stage1, &mut o.stage23, &mut o.stage4] {
            st.gamma2 = l.apply(st.gamma2, -2);
        }
        o
    }
    /// Overrides every stage's iteration count.
    pub fn with_iterations(mut self, n: usize) -> Self {
        self.stage1.iters = n;
        self.stage23.iters = n;
        self.stage4.iters = n;
        self
    }
}

/// Per-expression control errors (L2), primary and spurious, as in Figures 8-15.
#[derive(Clone, Debug, Serialize)]
pub struct ControlErrors {
    /// Expression names.
    pub names: Vec<String>,
    /// ‖(T(v) − c)_primary‖ per expression.
    pub primary: Vec<f64>,
    /// ‖(T(v) − c)_spurious‖ per expression.
    pub spurious: Vec<f64>,
    /// Expressions (indices) the tracker failed on twice: their entries are 0 and count in no
    /// total.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub failed: Vec<usize>,
}

impl ControlErrors {
    /// √ of the sum of the squared primary and spurious errors, over the expressions tracked.
    pub fn total(&self) -> f64 {
        self.total_except(&self.failed)
    }

    /// [`total`](Self::total) over the expressions tracked both here and in `other`: the
    /// comparable part when the tracker failed on an expression in only one of them.
    pub fn total_common(&self, other: &ControlErrors) -> f64 {
        let mut skip = self.failed.clone();
        skip.extend(&other.failed);
        self.total_except(&skip)
    }

    fn total_except(&self, skip: &[usize]) -> f64 {
        (0..self.primary.len())
            .filter(|k| !skip.contains(k))
            .map(|k| self.primary[k].powi(2) + self.spurious[k].powi(2))
            .sum::<f64>()
            .sqrt()
    }
}

/// Report of one stage.
#[derive(Clone, Debug, Serialize)]
pub struct StageReport {
    /// Stage number (1-4).
    pub stage: u8,
    /// Errors with the full tracker before the stage.
    pub before: ControlErrors,
    /// … after (at the stage's best θ_T).
    pub after: ControlErrors,
    /// Loss history (one value per step, all sub-stages of stage 4 concatenated).
    pub loss: Vec<f64>,
    /// Spurious controls of stages 3-4.
    pub spurious_controls: Vec<String>,
    /// True when the stage did not lower the control error (on the captures, or on the
    /// validation frames) and its θ_T was discarded.
    pub reverted: bool,
    /// Mean absolute control error on the validation frames ([`validation`]) before the
    /// stage and after it (at its best θ_T, before any revert); None without validation.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub validation: Option<(f64, f64)>,
    /// Expressions left out of at least one step of the stage because the tracker failed on
    /// them twice (an error or non-finite controls; each such step warned).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub left_out: Vec<String>,
}

impl StageReport {
    /// "before → after" of the Simon-Says control error, with "(no gain: …)" when reverted.
    pub fn change(&self) -> String {
        let val = self.validation.map_or(String::new(), |(a, b)| {
            format!(", on performance-like frames {a:.5} → {b:.5}")
        });
        format!(
            "{:.4} → {:.4}{val}{}",
            self.before.total(),
            self.after.total(),
            if self.reverted {
                " (no gain: kept the previous θ_T)"
            } else {
                ""
            }
        )
    }
}

/// Where a fine-tuning run stands (stored with a checkpoint's θ_T).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CheckpointInfo {
    /// Stages completed (in the order run); a resumed run skips them.
    pub completed_stages: Vec<u8>,
    /// The stage in progress when the checkpoint was taken (None: between stages).
    pub stage: Option<u8>,
    /// Optimiser steps done in the stage in progress (all its sub-stages so far).
    pub iteration: usize,
    /// True when the run was interrupted.
    pub interrupted: bool,
}

/// A checkpoint: the best θ_T so far and where the run stands.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    /// θ_T (full parameter vector).
    pub theta_t: Vec<f64>,
    /// Progress.
    pub info: CheckpointInfo,
}

/// One optimiser step of a stage, for progress reports.
#[derive(Clone, Copy, Debug)]
pub struct Progress {
    /// Stage (1-4).
    pub stage: u8,
    /// Step within the (sub)stage (0 = its starting point, after the stage's setup).
    pub iteration: usize,
    /// The stage's loss at this step.
    pub loss: f64,
}

/// Receives a checkpoint (e.g. writes it to a file); an error stops the run.
pub type CheckpointSink<'a> = &'a dyn Fn(&Checkpoint) -> Result<()>;

/// Interruption, checkpoints, resumption and progress of [`finetune_with`].
#[derive(Default)]
pub struct RunControl<'a> {
    /// When this becomes true (e.g. on SIGINT), the run stops after the current step.
    pub cancel: Option<&'a AtomicBool>,
    /// Receives every checkpoint; an error stops the run.
    pub checkpoint: Option<CheckpointSink<'a>>,
    /// Called after the start and every step of every (sub)stage.
    pub progress: Option<&'a dyn Fn(&Progress)>,
    /// Called with the [`Headroom`] before the stages run, so that a caller can say what they
    /// can gain before they spend the time.
    pub headroom: Option<&'a dyn Fn(&Headroom)>,
    /// Resume from this checkpoint: its completed stages are skipped, θ_T starts at its θ_T.
    pub resume: Option<Checkpoint>,
    /// What the tracker sees (landmarks, through a camera): the rig seen as a
    /// [`LandmarkRig`](crate::rig::LandmarkRig) of the fine-tuned rig. The captures are
    /// checked (c⁺) and denoised on the meshes, then the tracker tracks them as this view
    /// sees them, and Eq. 36b differentiates through that landmark tracker. None: meshes.
    pub view: Option<&'a crate::rig::LandmarkRig<'a>>,
}

impl RunControl<'_> {
    fn cancelled(&self) -> bool {
        self.cancel.is_some_and(|c| c.load(Ordering::SeqCst))
    }
}

/// Fine-tuning outcome.
#[derive(Clone, Debug, Serialize)]
pub struct FinetuneReport {
    /// Per stage.
    pub stages: Vec<StageReport>,
    /// Stages skipped because a resumed checkpoint had completed them.
    pub resumed_stages: Vec<u8>,
    /// Set when the run was interrupted: where it stopped (the θ_T returned is the best so far).
    pub interrupted: Option<CheckpointInfo>,
    /// The c⁺ used per expression (name → nonzero controls).
    pub c_plus: Vec<(String, Vec<(String, f64)>)>,
    /// What fine-tuning has to correct, measured before the stages ([`Headroom`]).
    pub headroom: Option<Headroom>,
    /// The captures kept out of training to judge the stages ([`FinetuneOptions::hold_out`]).
    pub held_out: Vec<String>,
    /// Settings.
    pub options: FinetuneOptions,
}

/// What fine-tuning has to correct, measured at θ_T = θ_R before the stages run, on the
/// validation frames ([`validation`]). Fine-tuning changes the tracking rig so that the tracker
/// returns the right controls. `capture_error` is the tracker's error on frames made of the
/// captures; `tracker_error` on the same frames made of the animation rig itself (R(c⁺; θ_R),
/// blended and summed like the captures: the right answer is exact), the part the tracker adds
/// by itself (its L1 shrinkage, bounds, controls it confuses). When the tracker's part is a
/// small share ([`Headroom::LITTLE`]), what the stages can correct is where the animation rig
/// does not explain the captures: they fit the tracking rig to the captures' expressions, which
/// pays on takes of those expressions (a range of motion) more than on takes that move the
/// same controls in other combinations (README, "Quality on performers nobody tuned to").
#[derive(Clone, Debug, Serialize)]
pub struct Headroom {
    /// Mean absolute control error of the tracker on frames of the animation rig.
    pub tracker_error: f64,
    /// … on frames of the captures.
    pub capture_error: f64,
}

impl Headroom {
    /// `tracker_error / capture_error` below which the tracker's own part is small.
    pub const LITTLE: f64 = 0.25;
    /// Whether the tracker's own part of the error is small.
    pub fn little(&self) -> bool {
        self.tracker_error < Self::LITTLE * self.capture_error
    }
    /// The measurement and what it means, in words.
    pub fn describe(&self) -> String {
        let share = 100.0 * self.tracker_error / self.capture_error.max(1e-300);
        let head = format!(
            "on performance-like frames made of the captures the tracker is off by {:.5} (mean |c − c⁺|), on the same frames made of the animation rig by {:.5} ({share:.0}%)",
            self.capture_error, self.tracker_error
        );
        if self.little() {
            format!(
                "{head}: the stages can only fit the tracking rig to the captures' expressions where the animation rig does not explain them; \
                 that pays on takes of those expressions (a range of motion) more than on takes that combine the controls otherwise"
            )
        } else {
            format!("{head}: the stages also correct the tracker's own errors (L1 shrinkage, bounds, controls it confuses)")
        }
    }
}

struct Problem<'a> {
    dvhat: Dvhat,
    rig: &'a dyn Rig,
    theta_r: &'a [f64],
    tracker: &'a dyn Tracker,
    captures: &'a [Vec<f64>],
    c_plus: Vec<Vec<f64>>,
    v_plus: Vec<Vec<f64>>,
    primary: Vec<Vec<bool>>,
    asked: Vec<Vec<f64>>,
    /// The animation rig at θ_R with its precomputations ([`RigExt::fix_theta`]), for the γ2
    /// term evaluated every step.
    fixed_r: Option<&'a dyn FixedRig>,
    /// ‖R(c; θ_R) − v⁺_k‖² reduced to the controls per expression, when the rig has such a
    /// form ([`FixedRig::frame_models`]): γ2 then costs O(n²) per step, not a pass over M.
    frames_r: Option<Vec<Box<dyn FrameModel + 'a>>>,
    /// Expression names, for warnings.
    names: &'a [String],
    /// Per entry of θ its length unit u: the rig's length scale on [`Rig::length_params`], 1
    /// elsewhere. SGD descends in θ/u.
    unit: Vec<f64>,
    /// Expressions left out of a step since the set was last drained (one stage).
    left_out: std::sync::Mutex<std::collections::BTreeSet<usize>>,
    /// Performance-like frames for the stages' acceptance ([`FinetuneOptions::validate`]).
    validation: validation::Validation,
    /// Per capture: kept out of the stages' training ([`FinetuneOptions::hold_out`]).
    held_out: Vec<bool>,
}

/// Which tracker variant and terms a (sub)stage uses.
struct Variant {
    decimated: bool,
    /// Per expression, the controls filtered in (T_H) / kept (T_D) / counted by γ1.
    keep: Vec<Vec<bool>>,
    /// Controls whose columns are trained.
    trainable: Vec<bool>,
    opts: StageOptions,
}

/// One expression's gradient: packed on its subset, or the pieces of the tracker's exact
/// adjoint whose θ-product is formed with the other expressions' ([`RigExt::vjp_theta_pair_sum`]).
enum Grad {
    Packed(ParamSubset, Vec<f64>),
    Adjoint(ParamSubset, Vec<f64>, crate::tracker::Adjoint),
}

/// `tracker.prepare`, tried a second time when it fails (a black box that crashed while
/// receiving the rig is restarted by its next request).
fn prepare_retrying<'a>(
    tracker: &'a dyn Tracker,
    rig: &'a dyn Rig,
    theta: &'a [f64],
) -> Result<Box<dyn PreparedTracker + 'a>> {
    tracker.prepare(rig, theta).or_else(|e| {
        tracing::warn!("fine-tuning: preparing the tracker failed ({e}); retrying once");
        tracker.prepare(rig, theta)
    })
}

/// Tracks every request, surviving tracker failures as `track` does (Section 5.5): the batch
/// first; each request whose answer failed (the batch's error, wrong-length or non-finite
/// controls) is tracked once more on its own; one failing again is left out (`None`) with a
/// warning naming its expression and `when`. An error only when every request failed.
fn track_retrying(
    prep: &dyn PreparedTracker,
    reqs: &[TrackRequest],
    names: &[String],
    when: &str,
) -> Result<Vec<Option<TrackResult>>> {
    let n = prep.rig().n_controls();
    let usable = |r: &Result<TrackResult>| -> Option<String> {
        match r {
            Err(e) => Some(e.to_string()),
            Ok(r) => r.unusable(n),
        }
    };
    let first: Vec<Result<TrackResult>> = match prep.track_many(reqs) {
        Ok(v) if v.len() == reqs.len() => v.into_iter().map(Ok).collect(),
        Ok(v) => {
            let msg = format!("{} answers to {} requests", v.len(), reqs.len());
            reqs.iter()
                .map(|_| Err(Error::invalid(msg.clone())))
                .collect()
        }
        Err(e) => {
            if let Some(m) = prep.given_up() {
                return Err(Error::invalid(format!("fine-tuning ({when}): {m}")));
            }
            tracing::warn!(
                "fine-tuning ({when}): the tracker failed ({e}); retrying each expression once"
            );
            reqs.iter()
                .map(|_| Err(Error::invalid(e.to_string())))
                .collect()
        }
    };
    // The retries, in parallel, collected in order (the same for any thread count).
    let out: Vec<(Option<TrackResult>, Option<String>)> = first
        .into_par_iter()
        .zip(reqs.par_iter())
        .map(|(r, req)| {
            if usable(&r).is_none() {
                return (r.ok(), None);
            }
            let again = prep.track(req);
            match usable(&again) {
                None => (again.ok(), None),
                Some(msg) => (None, Some(msg)),
            }
        })
        .collect();
    if let Some(m) = prep.given_up() {
        return Err(Error::invalid(format!("fine-tuning ({when}): {m}")));
    }
    let mut failed = 0;
    let mut results = Vec::with_capacity(out.len());
    for (k, (r, msg)) in out.into_iter().enumerate() {
        if let Some(msg) = msg {
            failed += 1;
            tracing::warn!(
                "fine-tuning ({when}): the tracker failed twice on expression `{}` ({msg}); left out",
                names.get(k).map_or("?", |s| s.as_str())
            );
        }
        results.push(r);
    }
    if !reqs.is_empty() && failed == reqs.len() {
        return Err(Error::invalid(format!(
            "fine-tuning ({when}): the tracker failed on every one of the {} expressions, twice",
            reqs.len()
        )));
    }
    Ok(results)
}

impl Problem<'_> {
    /// [`track_retrying`] on the captures; the expressions left out are remembered for the
    /// stage's report.
    fn track_captures(
        &self,
        prep: &dyn PreparedTracker,
        reqs: &[TrackRequest],
        when: &str,
    ) -> Result<Vec<Option<TrackResult>>> {
        let res = track_retrying(prep, reqs, self.names, when)?;
        self.leave_out(
            res.iter()
                .enumerate()
                .filter(|r| r.1.is_none())
                .map(|r| r.0),
        );
        Ok(res)
    }

    fn leave_out(&self, ks: impl IntoIterator<Item = usize>) {
        if let Ok(mut s) = self.left_out.lock() {
            s.extend(ks);
        }
    }

    /// The expressions left out since the last call (names, in expression order).
    fn drain_left_out(&self) -> Vec<String> {
        self.left_out
            .lock()
            .map(|mut s| std::mem::take(&mut *s))
            .unwrap_or_default()
            .into_iter()
            .map(|k| self.names[k].clone())
            .collect()
    }

    fn errors(&self, theta_t: &[f64], names: &[String], when: &str) -> Result<ControlErrors> {
        let prep = prepare_retrying(self.tracker, self.rig, theta_t)?;
        let reqs: Vec<TrackRequest> = self.captures.iter().map(|v| TrackRequest::new(v)).collect();
        let res = self.track_captures(prep.as_ref(), &reqs, when)?;
        let mut primary = Vec::new();
        let mut spurious = Vec::new();
        let mut failed = Vec::new();
        for (k, r) in res.iter().enumerate() {
            let Some(r) = r else {
                failed.push(k);
                primary.push(0.0);
                spurious.push(0.0);
                continue;
            };
            let (mut p, mut s) = (0.0, 0.0);
            for j in 0..r.controls.len() {
                let e = (r.controls[j] - self.asked[k][j]).powi(2);
                if self.asked[k][j] != 0.0 {
                    p += e;
                } else {
                    s += e;
                }
            }
            primary.push(p.sqrt());
            spurious.push(s.sqrt());
        }
        Ok(ControlErrors {
            names: names.to_vec(),
            primary,
            spurious,
            failed,
        })
    }

    /// The validation error at θ_T (None without validation frames).
    fn validation_error(&self, theta_t: &[f64], when: &str) -> Result<Option<f64>> {
        if self.validation.is_empty() {
            return Ok(None);
        }
        let prep = prepare_retrying(self.tracker, self.rig, theta_t)?;
        let reqs: Vec<TrackRequest> = self
            .validation
            .frames
            .iter()
            .map(|v| TrackRequest::new(v))
            .collect();
        let names: Vec<String> = (0..reqs.len())
            .map(|i| format!("validation frame {i}"))
            .collect();
        let res = track_retrying(prep.as_ref(), &reqs, &names, when)?;
        let tracked: Vec<Option<Vec<f64>>> =
            res.into_iter().map(|r| r.map(|r| r.controls)).collect();
        Ok(Some(self.validation.error(&tracked)))
    }

    /// Runs one (sub)stage from θ_T; returns the best θ_T, the loss history and whether the
    /// run was interrupted.
    fn run(
        &self,
        theta_t0: &[f64],
        v: &Variant,
        lr: f64,
        stage: u8,
        ctl: &RunControl,
    ) -> Result<(Vec<f64>, Vec<f64>, bool)> {
        let train = self.trained_columns(&v.trainable);
        if train.is_empty() {
            tracing::warn!("fine-tuning stage {stage}: the trained controls have no parameters");
            return Ok((theta_t0.to_vec(), Vec::new(), false));
        }
        let mut obj = StageObjective::new(self, v, stage, train, theta_t0);
        // SGD in the unitless coordinates y = x/u (u: the entries' length units).
        let y0: Vec<f64> = obj
            .train
            .gather(theta_t0)
            .iter()
            .zip(&obj.unit)
            .map(|(x, u)| x / u)
            .collect();
        let unit = obj.unit.clone();
        let mut x = vec![0.0; y0.len()];
        let mut unitless = |y: &[f64], g: &mut [f64]| -> Result<f64> {
            for ((xi, yi), u) in x.iter_mut().zip(y).zip(&unit) {
                *xi = yi * u;
            }
            let f = optim::Objective::value_grad(&mut obj, &x, g)?;
            g.iter_mut().zip(&unit).for_each(|(gi, u)| *gi *= u);
            Ok(f)
        };
        let stop = StopRule {
            max_iters: v.opts.iters,
            grad_tol: 0.0,
            max_x_norm: f64::INFINITY,
            ..Default::default()
        };
        // The one loop's observer: progress, and the cancellation flag after every step.
        let mut observer = |info: &IterInfo| {
            if let Some(p) = ctl.progress {
                p(&Progress {
                    stage,
                    iteration: info.iter,
                    loss: info.value,
                });
            }
            !ctl.cancelled()
        };
        let r = optim::minimize(
            &mut unitless,
            &y0,
            &Method::Sgd(SgdOptions {
                lr,
                momentum: 0.0,
                backtrack: true,
            }),
            &stop,
            &mut observer,
        )?;
        let best: Vec<f64> = r.best_x.iter().zip(&unit).map(|(y, u)| y * u).collect();
        let mut theta = theta_t0.to_vec();
        obj.train.scatter(&best, &mut theta);
        Ok((theta, r.history, r.reason == StopReason::Interrupted))
    }

    /// The columns a (sub)stage trains: those of the `trainable` controls, less the columns of
    /// every other control (a combination column of a trainable and a frozen control stays
    /// frozen). When that leaves nothing although the trainable controls have columns, θ is
    /// a basis every control shares (a PCA rig's expression basis S_expr: each control is a
    /// direction B_j in it): then the shared columns train, as in the paper's per-expression
    /// subsets (Section 5.1), and γε‖θ_T − θ_R‖² alone holds the other controls' shapes.
    /// Without that, fine-tuning such a rig would silently change nothing.
    fn trained_columns(&self, trainable: &[bool]) -> ParamSubset {
        let mut train = ParamSubset::default();
        let mut frozen = ParamSubset::default();
        for (j, &t) in trainable.iter().enumerate() {
            let b = self.rig.control_param_blocks(j);
            if t {
                train = train.union(&b);
            } else {
                frozen = frozen.union(&b);
            }
        }
        let own = train.minus(&frozen);
        if own.is_empty() && !train.is_empty() {
            tracing::info!(
                "fine-tuning: every column of the trained controls is shared with other \
                 controls; training the {} shared entries",
                train.len()
            );
            return train;
        }
        own
    }

    /// v̂(θ + s·d) for the request of one expression: θ moved by s·d on `sub` (Broyden's
    /// finite differences, Eq. 3), the tracker prepared afresh there.
    fn perturbed_vhat(
        &self,
        theta: &[f64],
        sub: &ParamSubset,
        d: &[f64],
        s: f64,
        req: &TrackRequest,
    ) -> Result<Vec<f64>> {
        let mut th = theta.to_vec();
        sub.scatter_add(d, s, &mut th);
        let p2 = self.tracker.prepare(self.rig, &th)?;
        let r2 = p2.track(req)?;
        if r2.controls.iter().any(|x| !x.is_finite()) {
            return Err(Error::invalid("non-finite controls"));
        }
        Ok(self.rig.eval(&r2.controls, &th))
    }
}

/// One expression's Broyden estimate of ∂v̂_k/∂θ (Section 2), kept across the steps of a
/// (sub)stage on a fixed subset: the trainable columns active in c⁺_k.
struct BroydenTerm {
    sub: ParamSubset,
    /// In the length units of `sub`'s entries ([`broyden::Estimator::in_units`]): its
    /// directions and step grid live in the unitless θ/u of the descent.
    est: broyden::Estimator,
    stream: broyden::DirectionStream,
}

/// The loss of Eq. 35 of one (sub)stage as a function of x = θ_T on the trained columns: the
/// mean over the expressions of their terms ([`StageObjective::term`]: γ1 and γ2, with their
/// gradients through the tracker by Eq. 36b) plus γε‖x − x_R‖².
struct StageObjective<'p, 'a> {
    p: &'p Problem<'a>,
    v: &'p Variant,
    stage: u8,
    /// The trained columns (the coordinates of x).
    train: ParamSubset,
    /// θ_R on `train`.
    x_r: Vec<f64>,
    /// The length unit of each trained entry ([`Problem::unit`] on `train`).
    unit: Vec<f64>,
    /// Per expression, with [`Dvhat::Broyden`] (empty otherwise).
    broyden: Vec<Mutex<BroydenTerm>>,
    /// θ_T: outside `train` it stays at the stage's start, only the trained entries are
    /// rewritten.
    theta: Vec<f64>,
    /// θ changes only in `train` between evaluations: the tracker may reuse its last
    /// preparation for the rest (stage 4: all but one control's columns).
    reuse: Option<Reusable>,
    evaluation: usize,
    /// Per expression, the tracker's solver state from its last solve
    /// ([`TrackRequest::carry`]): θ_T moves little per step, so a costly solve starts where
    /// the last one ended, with its quasi-Newton matrix.
    carries: Vec<Mutex<CurvatureCarry>>,
}

impl<'p, 'a> StageObjective<'p, 'a> {
    fn new(
        p: &'p Problem<'a>,
        v: &'p Variant,
        stage: u8,
        train: ParamSubset,
        theta_t0: &[f64],
    ) -> Self {
        let broyden = match p.dvhat {
            Dvhat::Broyden(_) => p
                .c_plus
                .iter()
                .enumerate()
                .map(|(k, c)| {
                    let sub = p.rig.active_param_blocks(c).intersect(&train);
                    let unit = sub.gather(&p.unit);
                    Mutex::new(BroydenTerm {
                        sub,
                        est: broyden::Estimator::new(broyden::default_steps(), true, 16)
                            .in_units(unit),
                        stream: broyden::DirectionStream::new(k as u64),
                    })
                })
                .collect(),
            _ => Vec::new(),
        };
        StageObjective {
            p,
            v,
            stage,
            x_r: train.gather(p.theta_r),
            unit: train.gather(&p.unit),
            train,
            broyden,
            theta: theta_t0.to_vec(),
            reuse: None,
            evaluation: 0,
            carries: (0..p.captures.len()).map(|_| Mutex::default()).collect(),
        }
    }

    /// Expression k's term of Eq. 35 at the tracked `res` and its gradient on its parameter
    /// subset; None when the expression is left out of this evaluation (the tracker failed on
    /// it twice).
    fn term(
        &self,
        k: usize,
        prep: &dyn PreparedTracker,
        req: &TrackRequest,
        res: Option<&TrackResult>,
        when: &str,
    ) -> Result<Option<(f64, Grad)>> {
        let Some(res) = res else {
            return Ok(None);
        };
        if self.p.held_out[k] {
            return Ok(None);
        }
        let (loss, dl_dc) = self.control_loss(k, res);
        let grad = self.gradient(k, prep, req, res, &dl_dc, when)?;
        Ok(grad.map(|g| (loss, g)))
    }

    /// γ1‖c − c⁺_k‖² + γ2 mean‖R(c; θ_R) − v⁺_k‖² over the controls c the variant keeps, and
    /// its derivative ∂ℓ/∂c.
    fn control_loss(&self, k: usize, res: &TrackResult) -> (f64, Vec<f64>) {
        let (p, opts, keep) = (self.p, &self.v.opts, &self.v.keep[k]);
        let n = p.rig.n_controls();
        let np = p.rig.n_points() as f64;
        let c = filter(&res.controls, keep);
        let e1: Vec<f64> = (0..n)
            .map(|j| if keep[j] { c[j] - p.c_plus[k][j] } else { 0.0 })
            .collect();
        // ‖R(c; θ_R) − v⁺‖² and (∂R/∂c)ᵀ(R − v⁺) (only `keep` is used).
        let (rr, jr) = match (&p.frames_r, p.fixed_r) {
            (Some(fr), _) => fr[k].value_grad(&c),
            (None, Some(f)) => {
                let rv = linalg::sub(&f.eval(&c), &p.v_plus[k]);
                (linalg::norm2(&rv), f.vjp_c(&c, &rv))
            }
            (None, None) => {
                let rv = linalg::sub(&p.rig.eval(&c, p.theta_r), &p.v_plus[k]);
                let jr = p.rig.vjp_c_masked(&c, p.theta_r, &rv, keep);
                (linalg::norm2(&rv), jr)
            }
        };
        let loss = opts.gamma1 * linalg::norm2(&e1) + opts.gamma2 * rr.max(0.0) / np;
        let mut dl_dc: Vec<f64> = e1.iter().map(|x| 2.0 * opts.gamma1 * x).collect();
        for j in 0..n {
            if keep[j] {
                dl_dc[j] += 2.0 * opts.gamma2 / np * jr[j];
            }
        }
        (loss, dl_dc)
    }

    /// (∂T/∂θ)ᵀ∂ℓ/∂c for expression k (Eq. 36b) with the problem's source of ∂v̂/∂θ.
    fn gradient(
        &self,
        k: usize,
        prep: &dyn PreparedTracker,
        req: &TrackRequest,
        res: &TrackResult,
        dl_dc: &[f64],
        when: &str,
    ) -> Result<Option<Grad>> {
        let keep = (!self.v.decimated).then_some(self.v.keep[k].as_slice());
        if let Dvhat::Broyden(directions) = &self.p.dvhat {
            return self.broyden_gradient(k, directions, prep, req, res, dl_dc, keep, when);
        }
        // Section 5.1: only the trainable columns active at the tracked controls.
        let sub = (self.p.rig)
            .active_param_blocks(&res.controls)
            .intersect(&self.train);
        if self.p.dvhat == Dvhat::Exact && !sub.is_empty() {
            // The θ-products of all expressions are formed together ([`Self::sum_terms`]).
            if let Some(a) = implicit_adjoint(prep, req, res, dl_dc, keep) {
                return Ok(Some(Grad::Adjoint(sub, res.controls.clone(), a?)));
            }
        }
        let io = ImplicitOptions::default();
        let gk = implicit_gradient(
            prep,
            req,
            res,
            dl_dc,
            keep,
            &self.p.dvhat,
            None,
            Some(&sub),
            &io,
        )?;
        Ok(Some(Grad::Packed(sub, gk)))
    }

    /// [`Self::gradient`] with a Broyden estimate (Section 2): one update of ∂v̂_k/∂θ per
    /// step along `directions`, warm-started across steps, on the expression's fixed subset.
    fn broyden_gradient(
        &self,
        k: usize,
        directions: &broyden::Directions,
        prep: &dyn PreparedTracker,
        req: &TrackRequest,
        res: &TrackResult,
        dl_dc: &[f64],
        keep: Option<&[bool]>,
        when: &str,
    ) -> Result<Option<Grad>> {
        let mut guard = self.broyden[k]
            .lock()
            .map_err(|_| Error::invalid("Broyden state poisoned"))?;
        let BroydenTerm { sub, est, stream } = &mut *guard;
        let sub: &ParamSubset = sub;
        let theta: &[f64] = &self.theta;
        let vhat0 = self.p.rig.eval(&res.controls, theta);
        let io = ImplicitOptions::default();
        let gradient = |b: &broyden::LowRank| {
            implicit_gradient(
                prep,
                req,
                res,
                dl_dc,
                keep,
                &self.p.dvhat,
                Some(b),
                Some(sub),
                &io,
            )
        };
        let dirs = if sub.is_empty() {
            Vec::new()
        } else {
            // Unit directions in the estimator's unitless coordinates (∂ℓ/∂y = u ⊙ ∂ℓ/∂θ).
            directions.pick(stream, sub.len(), || {
                gradient(&est.b).map(|g| est.times_units(g))
            })?
        };
        if !dirs.is_empty() {
            let moves: Vec<Vec<f64>> = dirs.iter().map(|d| est.times_units(d.clone())).collect();
            let vhat = |i: usize, s: f64| self.p.perturbed_vhat(theta, sub, &moves[i], s, req);
            // A failed perturbed track is retried once, like the others; failing again, the
            // expression is left out of this step.
            if let Err(e) = est
                .update(&dirs, &vhat0, vhat)
                .or_else(|_| est.update(&dirs, &vhat0, vhat))
            {
                if let Some(m) = prep.given_up() {
                    return Err(Error::invalid(format!("fine-tuning ({when}): {m}")));
                }
                tracing::warn!(
                    "fine-tuning ({when}): the tracker failed twice on expression `{}` ({e}); left out",
                    self.p.names[k]
                );
                self.p.leave_out([k]);
                return Ok(None);
            }
        }
        Ok(Some(Grad::Packed(sub.clone(), gradient(&est.b)?)))
    }

    /// The mean over expressions of their terms (PyTorch's default reduction, so the learning
    /// rate does not depend on the size of the expression set), their gradients summed into
    /// `g` on `train` in expression order (the same for any thread count).
    fn sum_terms(
        &self,
        parts: Vec<Result<Option<(f64, Grad)>>>,
        when: &str,
        g: &mut [f64],
    ) -> Result<f64> {
        g.iter_mut().for_each(|x| *x = 0.0);
        let mut loss = 0.0;
        let inv_k = 1.0 / self.p.captures.len() as f64;
        let mut adjoints = Vec::new();
        let mut used = 0;
        for part in parts {
            // Into the coordinates of `train`, touching only the expression's subset.
            let Some((l, grad)) = part? else {
                continue;
            };
            used += 1;
            loss += inv_k * l;
            match grad {
                Grad::Packed(sub, gk) => sub.add_packed_into(&gk, inv_k, &self.train, g),
                Grad::Adjoint(sub, c, a) => {
                    if !a.is_zero() {
                        adjoints.push((sub, c, a));
                    }
                }
            }
        }
        if used == 0 {
            return Err(Error::invalid(format!(
                "fine-tuning ({when}): the tracker failed on every expression"
            )));
        }
        // (∂T/∂θ)ᵀ∂ℓ/∂c = −vjp_theta_pair(c, θ, Jy, y, r) per expression: all at once.
        let terms: Vec<PairTerm> = adjoints
            .iter()
            .map(|(sub, c, a)| PairTerm {
                c,
                lambda: &a.jy,
                y: &a.y,
                r: &a.r,
                subset: sub,
                alpha: -inv_k,
            })
            .collect();
        (self.p.rig).vjp_theta_pair_sum(&self.theta, &terms, &self.train, g);
        Ok(loss)
    }
}

impl optim::Objective for StageObjective<'_, '_> {
    /// Eq. 35 and its gradient at x: every capture tracked in one batch (trackers batch their
    /// per-frame products), the expressions' terms in parallel, then γε‖x − x_R‖².
    fn value_grad(&mut self, x: &[f64], g: &mut [f64]) -> Result<f64> {
        self.train.scatter(x, &mut self.theta);
        self.evaluation += 1;
        let when = format!("stage {}, evaluation {}", self.stage, self.evaluation);
        let (p, v) = (self.p, self.v);
        let prep =
            match (p.tracker).prepare_reusing(p.rig, &self.theta, self.reuse.take(), &self.train) {
                Ok(prep) => prep,
                Err(e) => {
                    tracing::warn!(
                        "fine-tuning ({when}): preparing the tracker failed ({e}); retrying once"
                    );
                    p.tracker.prepare(p.rig, &self.theta)?
                }
            };
        let reqs: Vec<TrackRequest> = (0..p.captures.len())
            .map(|k| TrackRequest {
                target: &p.captures[k],
                warm: None,
                free: if v.decimated { Some(&v.keep[k]) } else { None },
                prior: None,
                carry: Some(&self.carries[k]),
            })
            .collect();
        let tracked = p.track_captures(prep.as_ref(), &reqs, &when)?;
        let this = &*self;
        let parts: Vec<Result<Option<(f64, Grad)>>> = (0..p.captures.len())
            .into_par_iter()
            .map(|k| this.term(k, prep.as_ref(), &reqs[k], tracked[k].as_ref(), &when))
            .collect();
        let loss = this.sum_terms(parts, &when, g);
        self.reuse = prep.into_reusable();
        let mut loss = loss?;
        for i in 0..x.len() {
            let d = (x[i] - self.x_r[i]) / self.unit[i];
            loss += v.opts.gamma_eps * d * d;
            g[i] += 2.0 * v.opts.gamma_eps * d / self.unit[i];
        }
        Ok(loss)
    }
}

/// Fine-tunes a tracking rig for `tracker`. `captures` are the Simon-Says captures in the rig
/// frame (one per expression of `set`). Returns θ_T and the report.
pub fn finetune(
    rig: &dyn Rig,
    theta_r: &[f64],
    tracker: &dyn Tracker,
    set: &ResolvedSet,
    captures: &[Vec<f64>],
    opts: &FinetuneOptions,
) -> Result<(Vec<f64>, FinetuneReport)> {
    finetune_with(
        rig,
        theta_r,
        tracker,
        set,
        captures,
        opts,
        &RunControl::default(),
    )
}

/// [`finetune`] with interruption, checkpoints, resumption and progress ([`RunControl`]).
pub fn finetune_with(
    rig: &dyn Rig,
    theta_r: &[f64],
    tracker: &dyn Tracker,
    set: &ResolvedSet,
    captures: &[Vec<f64>],
    opts: &FinetuneOptions,
    ctl: &RunControl,
) -> Result<(Vec<f64>, FinetuneReport)> {
    opts.validate()?;
    check_inputs(rig, theta_r, set, captures, ctl)?;
    let scaled = opts.at_length_scale(rig.length_scale());
    let opts = &scaled;
    let names: Vec<String> = set.expressions.iter().map(|e| e.name.clone()).collect();
    let Targets { c_plus, denoised } = targets(rig, theta_r, set, captures, opts)?;
    let meshes: &[Vec<f64>] = denoised.as_deref().unwrap_or(captures);
    if let Some(v) = ctl.view {
        if v.n_controls() != rig.n_controls() || v.n_params() != rig.n_params() {
            return Err(Error::invalid(
                "the landmark view of fine-tuning must wrap the fine-tuned rig",
            ));
        }
    }
    // From here on the tracker's rig: the view (landmarks) or the mesh rig itself.
    let seen: Option<Vec<Vec<f64>>> = ctl
        .view
        .map(|v| meshes.iter().map(|m| v.observe(m)).collect());
    let captures: &[Vec<f64>] = seen.as_deref().unwrap_or(meshes);
    let rig: &dyn Rig = match ctl.view {
        Some(v) => v,
        None => rig,
    };
    let v_plus: Vec<Vec<f64>> = c_plus.iter().map(|c| rig.eval(c, theta_r)).collect();
    let primary: Vec<Vec<bool>> = c_plus
        .iter()
        .map(|c| c.iter().map(|x| *x != 0.0).collect())
        .collect();
    let dvhat = dvhat_source(tracker, opts)?;
    let held_out = held_out_captures(&c_plus, opts, ctl.view.is_some());
    if let Some(k) = held_out.iter().position(|h| *h) {
        tracing::info!(
            "fine-tuning: {} of the captures (`{}`, …) kept out of training to judge the stages",
            held_out.iter().filter(|h| **h).count(),
            names[k]
        );
    }
    let fixed_r = rig.fix_theta(theta_r);
    let frames_r = fixed_r.as_deref().and_then(|f| {
        let targets: Vec<&[f64]> = v_plus.iter().map(|v| v.as_slice()).collect();
        f.frame_models(&targets)
    });
    let p = Problem {
        dvhat,
        rig,
        theta_r,
        tracker,
        captures,
        c_plus: c_plus.clone(),
        v_plus,
        primary,
        asked: set.expressions.iter().map(|e| e.controls.clone()).collect(),
        fixed_r: fixed_r.as_deref(),
        frames_r,
        names: &names,
        unit: crate::rig::units::param_units(rig, rig.length_scale()),
        left_out: Default::default(),
        held_out: held_out.clone(),
        validation: if opts.validate {
            let neutral = set
                .expressions
                .iter()
                .position(|e| e.controls.iter().all(|c| *c == 0.0));
            let mut v = validation_of(meshes, &c_plus, neutral, &held_out);
            if let Some(view) = ctl.view {
                v.frames = v.frames.iter().map(|f| view.observe(f)).collect();
            }
            v
        } else {
            Default::default()
        },
    };
    let headroom = headroom(&p, set)?;
    if let Some(h) = &headroom {
        tracing::info!("fine-tuning: {}", h.describe());
        if let Some(f) = ctl.headroom {
            f(h);
        }
    }
    let mut run = Stages::new(&p, opts, ctl);
    run.all()?;
    let Stages {
        theta,
        stages,
        resumed_stages,
        interrupted,
        ..
    } = run;
    if theta.iter().any(|x| !x.is_finite()) {
        return Err(Error::numerical(
            "fine-tuning produced a non-finite θ_T",
            "lower the learning rate",
        ));
    }
    let c_plus_report = names
        .iter()
        .zip(&c_plus)
        .map(|(nm, c)| {
            (
                nm.clone(),
                c.iter()
                    .enumerate()
                    .filter(|(_, v)| **v != 0.0)
                    .map(|(j, v)| (rig.control_names()[j].clone(), *v))
                    .collect(),
            )
        })
        .collect();
    Ok((
        theta,
        FinetuneReport {
            stages,
            resumed_stages,
            interrupted,
            c_plus: c_plus_report,
            headroom,
            held_out: (names.iter().zip(&held_out))
                .filter(|(_, h)| **h)
                .map(|(n, _)| n.clone())
                .collect(),
            options: opts.clone(),
        },
    ))
}

/// The validation frames of `frames` (one per capture) with their `c_plus`: of every capture,
/// or with held-out captures of those alone (and the neutral).
fn validation_of(
    frames: &[Vec<f64>],
    c_plus: &[Vec<f64>],
    neutral: Option<usize>,
    held_out: &[bool],
) -> validation::Validation {
    if !held_out.iter().any(|h| *h) {
        return validation::Validation::new(frames, c_plus, neutral);
    }
    let judged: Vec<usize> = (0..frames.len())
        .filter(|&k| held_out[k] || Some(k) == neutral)
        .collect();
    let pick =
        |rows: &[Vec<f64>]| -> Vec<Vec<f64>> { judged.iter().map(|&k| rows[k].clone()).collect() };
    let n0 = neutral.and_then(|n| judged.iter().position(|&k| k == n));
    validation::Validation::new(&pick(frames), &pick(c_plus), n0)
}

/// Per capture, whether it is kept out of training ([`FinetuneOptions::hold_out`]): every
/// n-th of the captures whose c⁺ moves the face, in set order; none without validation.
fn held_out_captures(c_plus: &[Vec<f64>], opts: &FinetuneOptions, view: bool) -> Vec<bool> {
    let every = match (opts.validate, opts.hold_out) {
        (false, _) => 0,
        (true, Some(n)) => n,
        (true, None) => {
            if view {
                4
            } else {
                0
            }
        }
    };
    let mut moving = 0;
    c_plus
        .iter()
        .map(|c| {
            if every == 0 || c.iter().all(|x| *x == 0.0) {
                return false;
            }
            moving += 1;
            moving % every == 0
        })
        .collect()
}

/// [`Headroom`] at θ_R, on the validation frames (None without them).
fn headroom(p: &Problem, set: &ResolvedSet) -> Result<Option<Headroom>> {
    let Some(capture_error) = p.validation_error(p.theta_r, "headroom")? else {
        return Ok(None);
    };
    let neutral = set
        .expressions
        .iter()
        .position(|e| e.controls.iter().all(|c| *c == 0.0));
    let own = validation_of(&p.v_plus, &p.c_plus, neutral, &p.held_out);
    let prep = prepare_retrying(p.tracker, p.rig, p.theta_r)?;
    let reqs: Vec<TrackRequest> = own.frames.iter().map(|v| TrackRequest::new(v)).collect();
    let names: Vec<String> = (0..reqs.len()).map(|i| format!("rig frame {i}")).collect();
    let tracked: Vec<Option<Vec<f64>>> = track_retrying(prep.as_ref(), &reqs, &names, "headroom")?
        .into_iter()
        .map(|r| r.map(|r| r.controls))
        .collect();
    Ok(Some(Headroom {
        tracker_error: own.error(&tracked),
        capture_error,
    }))
}

/// The checkpoint to resume from and the captures fit the rig and the expression set.
fn check_inputs(
    rig: &dyn Rig,
    theta_r: &[f64],
    set: &ResolvedSet,
    captures: &[Vec<f64>],
    ctl: &RunControl,
) -> Result<()> {
    if let Some(r) = &ctl.resume {
        if r.theta_t.len() != theta_r.len() {
            return Err(Error::shape(
                "checkpoint θ_T",
                theta_r.len(),
                r.theta_t.len(),
            ));
        }
        if r.theta_t.iter().any(|x| !x.is_finite()) {
            return Err(Error::invalid("the checkpoint θ_T is not finite"));
        }
    }
    let ne = set.expressions.len();
    if captures.len() != ne {
        return Err(Error::shape("captures", ne, captures.len()));
    }
    for (e, c) in set.expressions.iter().zip(captures) {
        if c.len() != rig.n_outputs() {
            return Err(Error::shape(
                format!("capture `{}`", e.name),
                rig.n_outputs(),
                c.len(),
            ));
        }
    }
    Ok(())
}

/// What fine-tuning aims at, from the captures: see [`targets`].
struct Targets {
    /// c⁺ per expression.
    c_plus: Vec<Vec<f64>>,
    /// The captures with their noise removed (with [`FinetuneOptions::denoise`]).
    denoised: Option<Vec<Vec<f64>>>,
}

/// c⁺ per expression (Eq. 32: the mistakes [`crate::calibrate::mistakes::check_captures`]
/// finds against the animation rig θ_R, as calibration does against the fitted rig; the asked
/// controls without augmentation) and, with
/// [`FinetuneOptions::denoise`], the captures with their noise removed.
fn targets(
    rig: &dyn Rig,
    theta_r: &[f64],
    set: &ResolvedSet,
    captures: &[Vec<f64>],
    opts: &FinetuneOptions,
) -> Result<Targets> {
    tracing::info!(
        "fine-tuning: checking the {} captures against the animation rig (Eq. 32)",
        captures.len()
    );
    // The capture noise (given, or estimated from the captures): for the significance test of
    // c⁺ and for denoising the captures.
    let sigma = opts.noise.unwrap_or_else(|| {
        (rig.output_kind() == crate::rig::OutputKind::Vertices)
            .then(|| crate::calibrate::capture_noise(set, captures, rig.n_points()))
            .flatten()
            .map_or(0.0, |e| e.sigma)
    });
    let l1 = crate::tracker::bounded::BoundedOptions::default().l1 * rig.length_scale().powi(2);
    let checks = crate::calibrate::mistakes::check_captures(
        rig,
        theta_r,
        set,
        captures,
        sigma,
        l1,
        opts.spurious_threshold,
    )?;
    let c_plus: Vec<Vec<f64>> = if opts.augment {
        checks.into_iter().map(|c| c.c_plus).collect()
    } else {
        set.expressions.iter().map(|e| e.controls.clone()).collect()
    };
    let denoised = if opts.denoise {
        tracing::info!("fine-tuning: denoising the captures");
        crate::calibrate::denoise_captures(
            rig,
            theta_r,
            &c_plus,
            captures,
            sigma,
            &Default::default(),
        )
    } else {
        None
    };
    Ok(Targets { c_plus, denoised })
}

/// The source of ∂v̂/∂θ of a run: the option, or by the tracker's differentiability (exact
/// for exact trackers, steepest-descent Broyden for black boxes, the exact-inverse assumption
/// for the others).
fn dvhat_source(tracker: &dyn Tracker, opts: &FinetuneOptions) -> Result<Dvhat> {
    let dvhat = opts
        .dvhat
        .clone()
        .unwrap_or(match tracker.differentiability() {
            Differentiability::Exact => Dvhat::Exact,
            Differentiability::BlackBox => Dvhat::Broyden(Directions::SteepestDescent),
            Differentiability::Inexact => Dvhat::None,
        });
    if dvhat == Dvhat::Exact && tracker.differentiability() != Differentiability::Exact {
        return Err(Error::invalid(format!(
            "tracker `{}` has no exact derivative: use dvhat = \"broyden\" or \"exact-inverse\"",
            tracker.name()
        )));
    }
    Ok(dvhat)
}

/// The stages of one run (Section 5.2) and where the run stands: θ_T, the stages completed
/// (checkpointed after each), the reports.
struct Stages<'r, 'a> {
    p: &'r Problem<'a>,
    opts: &'r FinetuneOptions,
    ctl: &'r RunControl<'r>,
    /// The controls primary in some expression's c⁺: the columns stages 1-3 train.
    any_primary: Vec<bool>,
    theta: Vec<f64>,
    completed: Vec<u8>,
    resumed_stages: Vec<u8>,
    stages: Vec<StageReport>,
    interrupted: Option<CheckpointInfo>,
}

impl<'r, 'a> Stages<'r, 'a> {
    /// At θ_R, or at the checkpoint θ_T of a resumed run with its completed stages.
    fn new(p: &'r Problem<'a>, opts: &'r FinetuneOptions, ctl: &'r RunControl<'r>) -> Self {
        let n = p.rig.n_controls();
        let resume = ctl.resume.as_ref();
        let completed = resume.map_or_else(Vec::new, |r| r.info.completed_stages.clone());
        Stages {
            p,
            opts,
            ctl,
            // Controls asked for by held-out captures only are not trained.
            any_primary: (0..n)
                .map(|j| (p.primary.iter().zip(&p.held_out)).any(|(h, out)| h[j] && !out))
                .collect(),
            theta: resume.map_or_else(|| p.theta_r.to_vec(), |r| r.theta_t.clone()),
            resumed_stages: completed.clone(),
            completed,
            stages: Vec::new(),
            interrupted: None,
        }
    }

    /// Runs the stages asked for, from the first one not completed, until one is interrupted;
    /// the interruption is checkpointed.
    fn all(&mut self) -> Result<()> {
        let black_box = self.p.tracker.differentiability() == Differentiability::BlackBox;
        for &s in &self.opts.stages {
            if s == 1 && black_box {
                // Section 6.2: closed-source trackers have no decimated variant.
                continue;
            }
            if self.resumed_stages.contains(&s) {
                continue;
            }
            if self.ctl.cancelled() {
                self.interrupted = Some(self.info(Some(s), 0, true));
                break;
            }
            if self.stage(s)? {
                break;
            }
        }
        if let Some(info) = &self.interrupted {
            self.checkpoint(info.clone())?;
        }
        Ok(())
    }

    /// Where the run stands, with the stages completed so far.
    fn info(&self, stage: Option<u8>, iteration: usize, interrupted: bool) -> CheckpointInfo {
        CheckpointInfo {
            completed_stages: self.completed.clone(),
            stage,
            iteration,
            interrupted,
        }
    }

    /// Hands θ_T and `info` to the checkpoint sink.
    fn checkpoint(&self, info: CheckpointInfo) -> Result<()> {
        match self.ctl.checkpoint {
            Some(f) => f(&Checkpoint {
                theta_t: self.theta.clone(),
                info,
            }),
            None => Ok(()),
        }
    }

    /// A stage that fails (the tracker failing on every expression, twice, or an optimiser
    /// error) does not lose the best θ_T so far: it is checkpointed, as an interruption of
    /// stage `s`, before the error `e` ends the run, so a resumed run continues from it.
    fn failed(&self, e: Error, s: u8) -> Error {
        match self.checkpoint(self.info(Some(s), 0, true)) {
            Ok(()) => e,
            Err(c) => Error::invalid(format!(
                "{e} (and the checkpoint of the best θ_T so far failed: {c})"
            )),
        }
    }

    /// Stage `s`: the Simon-Says control errors before and after, the optimisation, and the
    /// stage undone when it did not lower them. True when the run was interrupted.
    fn stage(&mut self, s: u8) -> Result<bool> {
        tracing::info!("fine-tuning: stage {s}");
        let p = self.p;
        p.drain_left_out();
        let before = p
            .errors(&self.theta, p.names, &format!("stage {s}, before"))
            .map_err(|e| self.failed(e, s))?;
        let theta_before = self.theta.clone();
        let val_before = p
            .validation_error(&self.theta, &format!("stage {s}, validation before"))
            .map_err(|e| self.failed(e, s))?;
        // The worst spurious controls over all expressions (against c_k).
        let spurious = worst_spurious(p, &self.theta, self.opts.n_spurious, s)
            .map_err(|e| self.failed(e, s))?;
        let (loss, stopped) = self.optimise(s, &spurious)?;
        let mut after = p
            .errors(&self.theta, p.names, &format!("stage {s}, after"))
            .map_err(|e| self.failed(e, s))?;
        // Keep the best θ_T across stages too, by the Simon-Says control error of the full
        // tracker: a stage whose own objective improved but whose control error did not is
        // undone (reported as such). An interrupted stage is judged the same way.
        // Over the expressions tracked both before and after (a failed one counts in neither).
        let val_after = p
            .validation_error(&self.theta, &format!("stage {s}, validation after"))
            .map_err(|e| self.failed(e, s))?;
        let validation = val_before.zip(val_after);
        let reverted = after.total_common(&before) > before.total_common(&after)
            || validation.is_some_and(|(a, b)| b > a);
        if reverted {
            self.theta = theta_before;
            after = before.clone();
        }
        let iteration = loss.len();
        let report = StageReport {
            left_out: p.drain_left_out(),
            reverted,
            validation,
            stage: s,
            before,
            after,
            loss,
            spurious_controls: spurious
                .iter()
                .map(|&j| p.rig.control_names()[j].clone())
                .collect(),
        };
        tracing::info!(
            "fine-tuning: stage {s} done after {iteration} steps, Simon-Says control error {}",
            report.change()
        );
        self.stages.push(report);
        if stopped {
            self.interrupted = Some(self.info(Some(s), iteration, true));
            return Ok(true);
        }
        self.completed.push(s);
        self.checkpoint(self.info(None, 0, false))?;
        Ok(false)
    }

    /// The optimisation of stage `s` from θ_T (left at its best): the loss history and
    /// whether it was interrupted.
    fn optimise(&mut self, s: u8, spurious: &[usize]) -> Result<(Vec<f64>, bool)> {
        let (p, opts) = (self.p, self.opts);
        let n = p.rig.n_controls();
        match s {
            1 | 2 => {
                let v = Variant {
                    decimated: s == 1,
                    keep: p.primary.clone(),
                    trainable: self.any_primary.clone(),
                    opts: if s == 1 {
                        opts.stage1.clone()
                    } else {
                        opts.stage23.clone()
                    },
                };
                self.sub_stage(&v, s)
            }
            3 => {
                let keep: Vec<Vec<bool>> = (p.primary.iter())
                    .map(|h| (0..n).map(|j| h[j] || spurious.contains(&j)).collect())
                    .collect();
                let v = Variant {
                    decimated: false,
                    keep,
                    trainable: self.any_primary.clone(),
                    opts: opts.stage23.clone(),
                };
                self.sub_stage(&v, s)
            }
            4 => {
                let mut loss = Vec::new();
                for (q, &sj) in spurious.iter().enumerate() {
                    let keep: Vec<Vec<bool>> = (p.primary.iter())
                        .map(|h| (0..n).map(|j| h[j] || j == sj).collect())
                        .collect();
                    let v = Variant {
                        decimated: false,
                        keep,
                        trainable: (0..n).map(|j| j == sj).collect(),
                        opts: opts.stage4.clone(),
                    };
                    let (l, stopped) = self.sub_stage(&v, s)?;
                    loss.extend(l);
                    if stopped {
                        return Ok((loss, true));
                    }
                    if q + 1 < spurious.len() {
                        self.checkpoint(self.info(Some(4), loss.len(), false))?;
                    }
                }
                Ok((loss, false))
            }
            other => Err(Error::invalid(format!(
                "unknown fine-tuning stage {other} (stages are 1-4)"
            ))),
        }
    }

    /// One (sub)stage of stage `s` from θ_T ([`Problem::run`]); θ_T becomes its best.
    fn sub_stage(&mut self, v: &Variant, s: u8) -> Result<(Vec<f64>, bool)> {
        let (theta, loss, stopped) = self
            .p
            .run(&self.theta, v, self.opts.lr, s, self.ctl)
            .map_err(|e| self.failed(e, s))?;
        self.theta = theta;
        Ok((loss, stopped))
    }
}

fn worst_spurious(p: &Problem, theta: &[f64], k: usize, stage: u8) -> Result<Vec<usize>> {
    let prep = prepare_retrying(p.tracker, p.rig, theta)?;
    let reqs: Vec<TrackRequest> = p.captures.iter().map(|v| TrackRequest::new(v)).collect();
    let res = p.track_captures(prep.as_ref(), &reqs, &format!("stage {stage}, spurious"))?;
    let n = p.rig.n_controls();
    let mut worst = vec![0.0f64; n];
    for (e, r) in res.iter().enumerate() {
        let Some(r) = r else { continue };
        for j in 0..n {
            if p.asked[e][j] == 0.0 && !p.primary[e][j] {
                worst[j] = worst[j].max((r.controls[j] - p.c_plus[e][j]).abs());
            }
        }
    }
    let mut idx: Vec<usize> = (0..n).filter(|&j| worst[j] > 1e-6).collect();
    idx.sort_by(|a, b| worst[*b].total_cmp(&worst[*a]).then(a.cmp(b)));
    idx.truncate(k);
    Ok(idx)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every 4th capture that moves the face is held out for a landmark tracker, none for
    /// meshes unless asked, never the neutral, and never without validation.
    #[test]
    fn held_out_captures_are_every_nth_moving_one() {
        let c_plus: Vec<Vec<f64>> = (0..10)
            .map(|k| {
                if k == 0 {
                    vec![0.0, 0.0]
                } else {
                    vec![0.1 * k as f64, 0.0]
                }
            })
            .collect();
        let opts = FinetuneOptions::default();
        let picked = |o: &FinetuneOptions, view: bool| -> Vec<usize> {
            let h = held_out_captures(&c_plus, o, view);
            (0..h.len()).filter(|&k| h[k]).collect()
        };
        assert_eq!(picked(&opts, true), [4, 8]);
        assert!(picked(&opts, false).is_empty());
        let every3 = FinetuneOptions {
            hold_out: Some(3),
            ..opts.clone()
        };
        assert_eq!(picked(&every3, false), [3, 6, 9]);
        let off = FinetuneOptions {
            hold_out: Some(0),
            ..opts.clone()
        };
        assert!(picked(&off, true).is_empty());
        let unvalidated = FinetuneOptions {
            validate: false,
            ..opts.clone()
        };
        assert!(picked(&unvalidated, true).is_empty());
        let one = FinetuneOptions {
            hold_out: Some(1),
            ..opts
        };
        let e = one.validate().unwrap_err().to_string();
        assert!(e.contains("hold_out"), "{e}");
    }
}
