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

use crate::error::{Error, Result};
use crate::expressions::ResolvedSet;
use crate::implicit::{broyden, implicit_adjoint, implicit_gradient, Dvhat, ImplicitOptions};
use crate::linalg;
use crate::optim::{self, IterInfo, Method, SgdOptions, StopReason, StopRule};
use crate::rig::{FixedRig, FrameModel, PairTerm, ParamSubset, Rig};
use crate::tracker::{
    filter, Differentiability, PreparedTracker, TrackRequest, TrackResult, Tracker,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::atomic::{AtomicBool, Ordering};

/// Settings of one stage.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StageOptions {
    /// γ1 (control term).
    pub gamma1: f64,
    /// γ2 (geometry term through θ_R).
    pub gamma2: f64,
    /// γε (stay close to θ_R).
    pub gamma_eps: f64,
    /// SGD steps.
    pub iters: usize,
}

/// Fine-tuning settings (defaults: Section 5.5).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FinetuneOptions {
    /// SGD learning rate (1e-2 game character / blendshape, 1e-1 MetaHuman / joint).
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
    /// pass [`crate::calibrate::augment_controls`]'s significance test).
    pub spurious_threshold: f64,
    /// The capture noise σ for that test and for denoising (default: estimated from the
    /// captures).
    pub noise: Option<f64>,
    /// Fine-tune on the captures with their noise removed by calibration's prior
    /// ([`crate::calibrate::denoise_captures`]; default true): a tracking rig fine-tuned on
    /// noisy captures learns their noise.
    pub denoise: bool,
    /// Source of ∂v̂/∂θ: None = automatic (exact for exact trackers, Broyden for black boxes,
    /// the exact-inverse assumption for other inexact trackers).
    pub dvhat: Option<DvhatMode>,
}

impl Default for FinetuneOptions {
    fn default() -> Self {
        FinetuneOptions::for_framework("blendshape")
    }
}

impl FinetuneOptions {
    /// Section 5.5's settings: MetaHuman for joint rigs, the game character for the others.
    pub fn for_framework(framework: &str) -> Self {
        let joint = framework == "joint";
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
    /// True when the stage did not lower the control error and its θ_T was discarded.
    pub reverted: bool,
    /// Expressions left out of at least one step of the stage because the tracker failed on
    /// them twice (an error or non-finite controls; each such step warned).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub left_out: Vec<String>,
}

impl StageReport {
    /// "before → after" of the Simon-Says control error, with "(no gain: …)" when reverted.
    pub fn change(&self) -> String {
        format!(
            "{:.4} → {:.4}{}",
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
    /// Resume from this checkpoint: its completed stages are skipped, θ_T starts at its θ_T.
    pub resume: Option<Checkpoint>,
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
    /// Settings.
    pub options: FinetuneOptions,
}

/// Where ∂v̂/∂θ comes from during fine-tuning.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DvhatMode {
    /// The tracker's exact derivative (exact trackers).
    Exact,
    /// ∂v̂/∂θ = 0: assume the tracker inverts the rig exactly.
    ExactInverse,
    /// Broyden estimates (Eq. 3), steepest-descent directions, s chosen by L_Δ once per stage.
    Broyden,
}

struct Problem<'a> {
    dvhat: DvhatMode,
    rig: &'a dyn Rig,
    theta_r: &'a [f64],
    tracker: &'a dyn Tracker,
    captures: &'a [Vec<f64>],
    c_plus: Vec<Vec<f64>>,
    v_plus: Vec<Vec<f64>>,
    primary: Vec<Vec<bool>>,
    asked: Vec<Vec<f64>>,
    /// The animation rig at θ_R with its precomputations ([`Rig::fix_theta`]), for the γ2
    /// term evaluated every step.
    fixed_r: Option<&'a dyn FixedRig>,
    /// ‖R(c; θ_R) − v⁺_k‖² reduced to the controls per expression, when the rig has such a
    /// form ([`FixedRig::frame_models`]): γ2 then costs O(n²) per step, not a pass over M.
    frames_r: Option<Vec<Box<dyn FrameModel + 'a>>>,
    /// Expression names, for warnings.
    names: &'a [String],
    /// Expressions left out of a step since the set was last drained (one stage).
    left_out: std::sync::Mutex<std::collections::BTreeSet<usize>>,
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
/// adjoint whose θ-product is formed with the other expressions' ([`Rig::vjp_theta_pair_sum`]).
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
        let n = self.rig.n_controls();
        let np = self.rig.n_points() as f64;
        let ctrl_blocks: Vec<ParamSubset> =
            (0..n).map(|j| self.rig.control_param_blocks(j)).collect();
        let mut train = ParamSubset::default();
        for (j, b) in ctrl_blocks.iter().enumerate() {
            if v.trainable[j] {
                train = train.union(b);
            }
        }
        // Frozen columns: those of every non-trainable control (a combination column of a
        // trainable and a frozen control stays frozen).
        let mut frozen = ParamSubset::default();
        for (j, b) in ctrl_blocks.iter().enumerate() {
            if !v.trainable[j] {
                frozen = frozen.union(b);
            }
        }
        let train = train.minus(&frozen);
        if train.is_empty() {
            return Ok((theta_t0.to_vec(), Vec::new(), false));
        }
        let x0 = train.gather(theta_t0);
        let x_r = train.gather(self.theta_r);
        // Broyden estimates (one per expression) live across the steps of the (sub)stage, on a
        // fixed per-expression subset: the trainable columns active in c⁺.
        let fixed_sub: Vec<ParamSubset> = self
            .c_plus
            .iter()
            .map(|c| self.rig.active_param_blocks(c).intersect(&train))
            .collect();
        let broyden_state: Vec<std::sync::Mutex<(broyden::LowRank, Option<f64>)>> =
            (0..self.captures.len())
                .map(|_| std::sync::Mutex::new((broyden::LowRank::zero(), None)))
                .collect();
        // θ_T outside `train` stays at θ_T0: one buffer, only the trained entries rewritten.
        let mut theta_buf = theta_t0.to_vec();
        // θ changes only in `train` between evaluations: the tracker may reuse its last
        // preparation for the rest (stage 4: all but one control's columns).
        let mut reuse = None;
        let mut evaluation = 0usize;
        let mut obj = |x: &[f64], g: &mut [f64]| -> Result<f64> {
            train.scatter(x, &mut theta_buf);
            let theta: &[f64] = &theta_buf;
            evaluation += 1;
            let when = format!("stage {stage}, evaluation {evaluation}");
            let prep = match self
                .tracker
                .prepare_reusing(self.rig, theta, reuse.take(), &train)
            {
                Ok(p) => p,
                Err(e) => {
                    tracing::warn!(
                        "fine-tuning ({when}): preparing the tracker failed ({e}); retrying once"
                    );
                    self.tracker.prepare(self.rig, theta)?
                }
            };
            // Every capture in one batch (trackers batch their per-frame products), then the
            // per-expression gradients in parallel.
            let reqs: Vec<TrackRequest> = (0..self.captures.len())
                .map(|k| TrackRequest {
                    target: &self.captures[k],
                    warm: None,
                    free: if v.decimated { Some(&v.keep[k]) } else { None },
                    prior: None,
                })
                .collect();
            let tracked = self.track_captures(prep.as_ref(), &reqs, &when)?;
            let parts: Vec<Result<Option<(f64, Grad)>>> = (0..self.captures.len())
                .into_par_iter()
                .map(|k| {
                    let keep = &v.keep[k];
                    // An expression the tracker failed on twice is left out of this step.
                    let Some(res) = &tracked[k] else {
                        return Ok(None);
                    };
                    let req = &reqs[k];
                    let c = filter(&res.controls, keep);
                    let e1: Vec<f64> = (0..n)
                        .map(|j| {
                            if keep[j] {
                                c[j] - self.c_plus[k][j]
                            } else {
                                0.0
                            }
                        })
                        .collect();
                    // ‖R(c; θ_R) − v⁺‖² and (∂R/∂c)ᵀ(R − v⁺) (only `keep` is used).
                    let (rr, jr) = match (&self.frames_r, self.fixed_r) {
                        (Some(fr), _) => fr[k].value_grad(&c),
                        (None, Some(f)) => {
                            let rv = linalg::sub(&f.eval(&c), &self.v_plus[k]);
                            (linalg::norm2(&rv), f.vjp_c(&c, &rv))
                        }
                        (None, None) => {
                            let rv = linalg::sub(&self.rig.eval(&c, self.theta_r), &self.v_plus[k]);
                            let jr = self.rig.vjp_c_masked(&c, self.theta_r, &rv, keep);
                            (linalg::norm2(&rv), jr)
                        }
                    };
                    let loss =
                        v.opts.gamma1 * linalg::norm2(&e1) + v.opts.gamma2 * rr.max(0.0) / np;
                    let mut dl_dc: Vec<f64> = e1.iter().map(|x| 2.0 * v.opts.gamma1 * x).collect();
                    for j in 0..n {
                        if keep[j] {
                            dl_dc[j] += 2.0 * v.opts.gamma2 / np * jr[j];
                        }
                    }
                    // Section 5.1: only the trainable columns active at the tracked controls.
                    let sub = self
                        .rig
                        .active_param_blocks(&res.controls)
                        .intersect(&train);
                    let keep_opt = if v.decimated {
                        None
                    } else {
                        Some(keep.as_slice())
                    };
                    let io = ImplicitOptions::default();
                    if self.dvhat == DvhatMode::Exact && !sub.is_empty() {
                        // The θ-products of all expressions are formed together below.
                        if let Some(a) = implicit_adjoint(prep.as_ref(), req, res, &dl_dc, keep_opt)
                        {
                            return Ok(Some((
                                loss,
                                Grad::Adjoint(sub, res.controls.clone(), a?),
                            )));
                        }
                    }
                    let (gk, sub) = match self.dvhat {
                        DvhatMode::Exact | DvhatMode::ExactInverse => {
                            let dv = if self.dvhat == DvhatMode::Exact {
                                Dvhat::Exact
                            } else {
                                Dvhat::None
                            };
                            (
                                implicit_gradient(
                                    prep.as_ref(),
                                    req,
                                    res,
                                    &dl_dc,
                                    keep_opt,
                                    dv,
                                    Some(&sub),
                                    &io,
                                )?,
                                sub,
                            )
                        }
                        DvhatMode::Broyden => {
                            // Section 2: a steepest-descent Broyden update of ∂v̂_k/∂θ per step,
                            // warm-started across steps, on the expression's fixed subset.
                            let sub = fixed_sub[k].clone();
                            let mut st = broyden_state[k]
                                .lock()
                                .map_err(|_| Error::invalid("Broyden state poisoned"))?;
                            let vhat0 = self.rig.eval(&res.controls, theta);
                            let pred = implicit_gradient(
                                prep.as_ref(),
                                req,
                                res,
                                &dl_dc,
                                keep_opt,
                                Dvhat::Estimate(&st.0),
                                Some(&sub),
                                &io,
                            )?;
                            let nrm = linalg::norm(&pred);
                            if nrm > 0.0 && !sub.is_empty() {
                                let d: Vec<f64> = pred.iter().map(|x| -x / nrm).collect();
                                let steps = match st.1 {
                                    Some(s) => vec![s],
                                    None => broyden::default_steps(),
                                };
                                let fd = || {
                                    broyden::finite_differences(&vhat0, &steps, |s| {
                                        let mut th = theta.to_vec();
                                        sub.scatter_add(&d, s, &mut th);
                                        let p2 = self.tracker.prepare(self.rig, &th)?;
                                        let r2 = p2.track(req)?;
                                        if r2.controls.iter().any(|x| !x.is_finite()) {
                                            return Err(Error::invalid("non-finite controls"));
                                        }
                                        Ok(self.rig.eval(&r2.controls, &th))
                                    })
                                };
                                // A failed perturbed track is retried once, like the others;
                                // failing again, the expression is left out of this step.
                                let (fds, _, best) = match fd().or_else(|_| fd()) {
                                    Ok(x) => x,
                                    Err(e) => {
                                        tracing::warn!(
                                            "fine-tuning ({when}): the tracker failed twice on expression `{}` ({e}); left out",
                                            self.names[k]
                                        );
                                        self.leave_out([k]);
                                        return Ok(None);
                                    }
                                };
                                if st.1.is_none() {
                                    st.1 = Some(steps[best]);
                                }
                                st.0.update(&d, &fds[best]);
                                st.0.compress(16);
                            }
                            (
                                implicit_gradient(
                                    prep.as_ref(),
                                    req,
                                    res,
                                    &dl_dc,
                                    keep_opt,
                                    Dvhat::Estimate(&st.0),
                                    Some(&sub),
                                    &io,
                                )?,
                                sub,
                            )
                        }
                    };
                    Ok(Some((loss, Grad::Packed(sub, gk))))
                })
                .collect();
            reuse = prep.into_reusable();
            // Mean over expressions (PyTorch's default reduction), so the learning rate does
            // not depend on the size of the expression set.
            g.iter_mut().for_each(|x| *x = 0.0);
            let mut loss = 0.0;
            let inv_k = 1.0 / self.captures.len() as f64;
            let mut adjoints = Vec::new();
            let mut used = 0;
            for p in parts {
                // Into the coordinates of `train`, touching only the expression's subset (in
                // expression order, so the sum does not depend on the thread count).
                let Some((l, grad)) = p? else {
                    continue;
                };
                used += 1;
                loss += inv_k * l;
                match grad {
                    Grad::Packed(sub, gk) => sub.add_packed_into(&gk, inv_k, &train, g),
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
            self.rig.vjp_theta_pair_sum(theta, &terms, &train, g);
            for i in 0..x.len() {
                let d = x[i] - x_r[i];
                loss += v.opts.gamma_eps * d * d;
                g[i] += 2.0 * v.opts.gamma_eps * d;
            }
            Ok(loss)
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
            &mut obj,
            &x0,
            &Method::Sgd(SgdOptions {
                lr,
                momentum: 0.0,
                backtrack: true,
            }),
            &stop,
            &mut observer,
        )?;
        let mut theta = theta_t0.to_vec();
        train.scatter(&r.best_x, &mut theta);
        Ok((theta, r.history, r.reason == StopReason::Interrupted))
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
    let n = rig.n_controls();
    let names: Vec<String> = set.expressions.iter().map(|e| e.name.clone()).collect();
    // c⁺ (Eq. 32) from the tracker on θ_R, and v⁺ = R(c⁺; θ_R).
    let prep_r = prepare_retrying(tracker, rig, theta_r)?;
    tracing::info!(
        "fine-tuning: tracking the {} captures with the animation rig",
        captures.len()
    );
    let reqs: Vec<TrackRequest> = captures.iter().map(|v| TrackRequest::new(v)).collect();
    // An expression the tracker fails on here keeps its asked controls as c⁺ (nothing to
    // augment them with).
    let tracked: Vec<Vec<f64>> = track_retrying(prep_r.as_ref(), &reqs, &names, "c⁺")?
        .into_iter()
        .zip(&set.expressions)
        .map(|(r, e)| r.map_or_else(|| e.controls.clone(), |r| r.controls))
        .collect();
    drop(prep_r);
    // The capture noise (given, or estimated from the captures): for the significance test of
    // c⁺ and for denoising the captures.
    let sigma = opts.noise.unwrap_or_else(|| {
        (rig.output_kind() == crate::rig::OutputKind::Vertices)
            .then(|| crate::calibrate::capture_noise(set, captures, rig.n_points()))
            .flatten()
            .map_or(0.0, |e| e.sigma)
    });
    let c_plus: Vec<Vec<f64>> = if opts.augment {
        crate::calibrate::augment_controls(
            rig,
            theta_r,
            set,
            &tracked,
            sigma,
            opts.spurious_threshold,
        )
        .into_iter()
        .map(|a| a.controls)
        .collect()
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
    let captures: &[Vec<f64>] = denoised.as_deref().unwrap_or(captures);
    let v_plus: Vec<Vec<f64>> = c_plus.iter().map(|c| rig.eval(c, theta_r)).collect();
    let primary: Vec<Vec<bool>> = c_plus
        .iter()
        .map(|c| c.iter().map(|x| *x != 0.0).collect())
        .collect();
    let dvhat = opts.dvhat.unwrap_or(match tracker.differentiability() {
        Differentiability::Exact => DvhatMode::Exact,
        Differentiability::BlackBox => DvhatMode::Broyden,
        Differentiability::Inexact => DvhatMode::ExactInverse,
    });
    if dvhat == DvhatMode::Exact && tracker.differentiability() != Differentiability::Exact {
        return Err(Error::invalid(format!(
            "tracker `{}` has no exact derivative: use dvhat = \"broyden\" or \"exact-inverse\"",
            tracker.name()
        )));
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
        primary: primary.clone(),
        asked: set.expressions.iter().map(|e| e.controls.clone()).collect(),
        fixed_r: fixed_r.as_deref(),
        frames_r,
        names: &names,
        left_out: Default::default(),
    };
    let any_primary: Vec<bool> = (0..n).map(|j| primary.iter().any(|h| h[j])).collect();
    let mut theta = ctl
        .resume
        .as_ref()
        .map_or_else(|| theta_r.to_vec(), |r| r.theta_t.clone());
    let mut completed: Vec<u8> = ctl
        .resume
        .as_ref()
        .map_or_else(Vec::new, |r| r.info.completed_stages.clone());
    let resumed_stages = completed.clone();
    let mut stages = Vec::new();
    let mut interrupted = None;
    let black_box = tracker.differentiability() == Differentiability::BlackBox;
    let checkpoint = |theta: &[f64], info: CheckpointInfo| -> Result<()> {
        match ctl.checkpoint {
            Some(f) => f(&Checkpoint {
                theta_t: theta.to_vec(),
                info,
            }),
            None => Ok(()),
        }
    };
    // A stage that fails (the tracker failing on every expression, twice, or an optimiser
    // error) does not lose the best θ_T so far: it is checkpointed, as an interruption of that
    // stage, before the error ends the run, so a resumed run continues from it.
    let on_failure = |e: Error, theta: &[f64], completed: &[u8], s: u8| -> Error {
        let info = CheckpointInfo {
            completed_stages: completed.to_vec(),
            stage: Some(s),
            iteration: 0,
            interrupted: true,
        };
        match checkpoint(theta, info) {
            Ok(()) => e,
            Err(c) => Error::invalid(format!(
                "{e} (and the checkpoint of the best θ_T so far failed: {c})"
            )),
        }
    };
    for &s in &opts.stages {
        if s == 1 && black_box {
            // Section 6.2: closed-source trackers have no decimated variant.
            continue;
        }
        if resumed_stages.contains(&s) {
            continue;
        }
        if ctl.cancelled() {
            interrupted = Some(CheckpointInfo {
                completed_stages: completed.clone(),
                stage: Some(s),
                iteration: 0,
                interrupted: true,
            });
            break;
        }
        tracing::info!("fine-tuning: stage {s}");
        p.drain_left_out();
        let fail = |e: Error, theta: &[f64]| on_failure(e, theta, &completed, s);
        let before = p
            .errors(&theta, &names, &format!("stage {s}, before"))
            .map_err(|e| fail(e, &theta))?;
        let theta_before = theta.clone();
        // The worst spurious controls over all expressions (against c_k).
        let spurious =
            worst_spurious(&p, &theta, opts.n_spurious, s).map_err(|e| fail(e, &theta))?;
        let mut loss = Vec::new();
        let mut stopped = false;
        match s {
            1 | 2 => {
                let v = Variant {
                    decimated: s == 1,
                    keep: primary.clone(),
                    trainable: any_primary.clone(),
                    opts: if s == 1 {
                        opts.stage1.clone()
                    } else {
                        opts.stage23.clone()
                    },
                };
                let (t, l, i) = p
                    .run(&theta, &v, opts.lr, s, ctl)
                    .map_err(|e| fail(e, &theta))?;
                theta = t;
                loss = l;
                stopped = i;
            }
            3 => {
                let keep: Vec<Vec<bool>> = primary
                    .iter()
                    .map(|h| (0..n).map(|j| h[j] || spurious.contains(&j)).collect())
                    .collect();
                let v = Variant {
                    decimated: false,
                    keep,
                    trainable: any_primary.clone(),
                    opts: opts.stage23.clone(),
                };
                let (t, l, i) = p
                    .run(&theta, &v, opts.lr, s, ctl)
                    .map_err(|e| fail(e, &theta))?;
                theta = t;
                loss = l;
                stopped = i;
            }
            4 => {
                for (q, &sj) in spurious.iter().enumerate() {
                    let keep: Vec<Vec<bool>> = primary
                        .iter()
                        .map(|h| (0..n).map(|j| h[j] || j == sj).collect())
                        .collect();
                    let trainable: Vec<bool> = (0..n).map(|j| j == sj).collect();
                    let v = Variant {
                        decimated: false,
                        keep,
                        trainable,
                        opts: opts.stage4.clone(),
                    };
                    let (t, l, i) = p
                        .run(&theta, &v, opts.lr, s, ctl)
                        .map_err(|e| fail(e, &theta))?;
                    theta = t;
                    loss.extend(l);
                    if i {
                        stopped = true;
                        break;
                    }
                    if q + 1 < spurious.len() {
                        checkpoint(
                            &theta,
                            CheckpointInfo {
                                completed_stages: completed.clone(),
                                stage: Some(4),
                                iteration: loss.len(),
                                interrupted: false,
                            },
                        )?;
                    }
                }
            }
            other => {
                return Err(Error::invalid(format!(
                    "unknown fine-tuning stage {other} (stages are 1-4)"
                )))
            }
        }
        let mut after = p
            .errors(&theta, &names, &format!("stage {s}, after"))
            .map_err(|e| fail(e, &theta))?;
        // Keep the best θ_T across stages too, by the Simon-Says control error of the full
        // tracker: a stage whose own objective improved but whose control error did not is
        // undone (reported as such). An interrupted stage is judged the same way.
        // Over the expressions tracked both before and after (a failed one counts in neither).
        let reverted = after.total_common(&before) > before.total_common(&after);
        if reverted {
            theta = theta_before;
            after = before.clone();
        }
        let iteration = loss.len();
        let report = StageReport {
            left_out: p.drain_left_out(),
            reverted,
            stage: s,
            before,
            after,
            loss,
            spurious_controls: spurious
                .iter()
                .map(|&j| rig.control_names()[j].clone())
                .collect(),
        };
        tracing::info!(
            "fine-tuning: stage {s} done after {iteration} steps, Simon-Says control error {}",
            report.change()
        );
        stages.push(report);
        if stopped {
            interrupted = Some(CheckpointInfo {
                completed_stages: completed.clone(),
                stage: Some(s),
                iteration,
                interrupted: true,
            });
            break;
        }
        completed.push(s);
        checkpoint(
            &theta,
            CheckpointInfo {
                completed_stages: completed.clone(),
                stage: None,
                iteration: 0,
                interrupted: false,
            },
        )?;
    }
    if let Some(info) = &interrupted {
        checkpoint(&theta, info.clone())?;
    }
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
            options: opts.clone(),
        },
    ))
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
