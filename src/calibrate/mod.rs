//! Simon-Says calibration of the animation rig θ_R to a performer (Section 4, Eq. 32/33).
//!
//! 1. Each capture is aligned rigidly (Kabsch) to the rig frame on the points its mask leaves
//!    out (the parts that should not move), the neutral capture on every point; the aligned
//!    neutral capture replaces the rig's rest output.
//! 2. Mistakes (Section 4.1, [`mistakes`]): each capture is checked against the fitted rig
//!    for controls it moved that its expression did not ask for, of every kind (a stray of the
//!    same region, the other side, a stray anywhere); `augment` (the default) fits it with
//!    c⁺ = c + (I − H(c)) t (Eq. 32), leaving listed interfering controls at zero;
//!    `mask_mistakes` instead removes from the mask the points the strays move (the (c, v⁻)
//!    pairs).
//! 3. Eq. 33 — min_θ Σ_k w_k ‖M_k ⊙ (R(c_k; θ) − v_k)‖² + ρ‖θ − θ0‖² over the parameters of the
//!    controls the expressions activate (the rest stay frozen): exactly where the rig offers
//!    it ([`Rig::fit_masked_exact`], blendshapes, with the prior of [`smooth`] and its robust
//!    weights for captures that disagree about the shapes they share), else by L-BFGS
//!    (Section 4.2: 4 iterations, tolerance_grad 1e-7).

pub mod mistakes;
pub mod neutral;
pub mod noise;
pub mod smooth;
pub mod tracker_choice;

pub use mistakes::{CaptureCheck, Stray};
pub use neutral::PooledNeutral;
pub use noise::NoiseEstimate;
pub use smooth::{PriorOptions, PriorWeight, SmoothReport};
pub use tracker_choice::{choose_tracker, choose_tracker_seen, TrackerChoice};

use crate::error::{Error, Result};
use crate::expressions::ResolvedSet;
use crate::linalg;
use crate::optim::{self, lbfgs::LbfgsOptions, Method, NoObserver, StopRule};
use crate::rig::{MaskedFit, OutputKind, ParamSubset, Rig, RigExt};
use crate::tracker::bounded::BoundedOptions;
use faer::Mat;
use serde::{Deserialize, Serialize};

/// Calibration settings; every field has a documented default.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrateOptions {
    /// Weight of the geometry term (default 1; Section 4.2 uses 100 for semantic FLAME).
    pub data_weight: f64,
    /// Weight of the parameter regulariser (default 0.1 for blendshape rigs, 10 for joint rigs,
    /// 5 for PCA rigs: Section 4.2).
    pub reg_weight: f64,
    /// The regulariser is a *mean* over the free parameters, as in the paper (default true).
    pub reg_mean: bool,
    /// Align captures rigidly before fitting (default true).
    pub align: bool,
    /// Replace the rig's rest output by the aligned neutral capture (default true).
    pub replace_neutral: bool,
    /// Average into that neutral, point by point, every capture that does not move the point
    /// (default true; [`neutral`]): the neutral's noise drops by √(captures pooled).
    pub pool_neutral: bool,
    /// Use the expressions' masks (default true; false = the naive fit on every point).
    pub use_masks: bool,
    /// Eq. 32: fit each capture with c⁺, its mistakes found by [`mistakes::check_captures`]
    /// (default true; false: the captures as asked).
    pub augment: bool,
    /// Mask out the regions of spurious controls instead (default false).
    pub mask_mistakes: bool,
    /// The smallest value of a mistake (default 0.05; [`mistakes::SAME_REGION_MIN`] for a
    /// control of an asked-for control's region).
    pub spurious_threshold: f64,
    /// L-BFGS iterations for rigs without an exact solve (default 4).
    pub lbfgs_iters: usize,
    /// L-BFGS gradient tolerance (default 1e-7).
    pub lbfgs_grad_tol: f64,
    /// The prior on the correction θ − θ0 ([`smooth`]; default: on, its weight by SURE).
    /// `weight = { fixed = 0.0 }` is the exact interpolating solve.
    pub prior: PriorOptions,
    /// The capture noise σ per coordinate in rig units, when known (default: estimated,
    /// [`noise`]).
    pub noise: Option<f64>,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        CalibrateOptions {
            data_weight: 1.0,
            reg_weight: 0.1,
            reg_mean: true,
            align: true,
            replace_neutral: true,
            pool_neutral: true,
            use_masks: true,
            augment: true,
            mask_mistakes: false,
            spurious_threshold: 0.05,
            lbfgs_iters: 4,
            lbfgs_grad_tol: 1e-7,
            prior: PriorOptions::default(),
            noise: None,
        }
    }
}

impl CalibrateOptions {
    /// Checks every value's range; the error names the field (e.g. `prior.magnitude_floor`).
    pub fn validate(&self) -> Result<()> {
        let weight = |field: &str, v: f64, positive: bool| -> Result<()> {
            if v.is_finite() && (v > 0.0 || (!positive && v == 0.0)) {
                Ok(())
            } else {
                Err(Error::invalid(format!(
                    "calibration option `{field}` = {v}: expected a finite value {}",
                    if positive { "> 0" } else { "≥ 0" }
                )))
            }
        };
        weight("data_weight", self.data_weight, true)?;
        weight("reg_weight", self.reg_weight, false)?;
        weight("spurious_threshold", self.spurious_threshold, false)?;
        weight("lbfgs_grad_tol", self.lbfgs_grad_tol, false)?;
        weight("prior.magnitude_weight", self.prior.magnitude_weight, false)?;
        weight("prior.magnitude_floor", self.prior.magnitude_floor, true)?;
        if let PriorWeight::Fixed(l) = self.prior.weight {
            weight("prior.weight", l, false)?;
        }
        if let Some(x) = self.noise {
            weight("noise", x, false)?;
        }
        Ok(())
    }
    /// The naive calibration the paper warns against: no masks, no augmentation, and the
    /// template's neutral kept (so the identity change is baked into every delta).
    pub fn naive() -> Self {
        CalibrateOptions {
            use_masks: false,
            replace_neutral: false,
            augment: false,
            ..Default::default()
        }
    }
    /// The Section 4.2 defaults of a framework.
    pub fn for_framework(framework: crate::rig::Framework) -> Self {
        use crate::rig::Framework;
        let mut o = CalibrateOptions::default();
        match framework {
            Framework::Joint => o.reg_weight = 10.0,
            Framework::Pca => {
                o.reg_weight = 5.0;
                o.data_weight = 100.0;
            }
            Framework::Blendshape | Framework::Linear => {}
        }
        o
    }
}

/// A rigid alignment.
#[derive(Clone, Debug, Serialize)]
pub struct Alignment {
    /// Rotation angle (degrees).
    pub rotation_deg: f64,
    /// Translation.
    pub translation: [f64; 3],
    /// RMS distance on the alignment points before / after.
    pub rms_before: f64,
    /// After.
    pub rms_after: f64,
    /// Number of points used.
    pub points: usize,
}

/// What calibration made of one capture.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Decision {
    /// Fitted with the asked-for controls.
    Kept,
    /// Performed with a mistake: fitted with c⁺, the strays' motion given to their shapes
    /// (Eq. 32), or their points masked out (`mask_mistakes`).
    Mistaken,
    /// It disagrees with the other captures of the shapes it shares with them; its weight
    /// in Eq. 33 went down (the robust reweighting, [`smooth::ROBUST_SCALE`]).
    DownWeighted,
}

/// The weight factor below which an expression counts as [`Decision::DownWeighted`].
pub const DOWN_WEIGHTED: f64 = 0.5;

/// How far from 1 the strength of an asked-for control in its capture must be (against the
/// template's shape) for the report to mention it.
pub const STRENGTH_NOTE: f64 = 0.2;

/// Per-expression report.
#[derive(Clone, Debug, Serialize)]
pub struct ExpressionReport {
    /// Expression name.
    pub name: String,
    /// RMS per-point error inside the mask, before calibration, at the controls the fit used
    /// (c, or c⁺ with augmentation).
    pub masked_before: f64,
    /// … after.
    pub masked_after: f64,
    /// RMS per-point error over every point, before.
    pub whole_before: f64,
    /// … after.
    pub whole_after: f64,
    /// The capture's rigid alignment.
    pub alignment: Option<Alignment>,
    /// Spurious controls found (augment / mask-mistakes): name and value in the capture.
    pub spurious: Vec<(String, f64)>,
    /// The mistake check of the capture (augment / mask-mistakes): the strays with their
    /// evidence, the asked-for controls' strength.
    pub check: Option<CaptureCheck>,
    /// Points in the mask.
    pub mask_points: usize,
    /// What calibration made of the capture.
    pub decision: Decision,
    /// Why, in words (empty when kept without remark).
    pub reason: String,
    /// The factor on its weight in Eq. 33 from the robust reweighting (1: none).
    pub robust_weight: f64,
}

/// Calibration report.
#[derive(Clone, Debug, Serialize)]
pub struct CalibrationReport {
    /// Per expression.
    pub expressions: Vec<ExpressionReport>,
    /// "exact" or "lbfgs".
    pub method: String,
    /// Number of parameters that were free.
    pub free_parameters: usize,
    /// Whether the neutral capture replaced the rig's rest.
    pub neutral_replaced: bool,
    /// The options used.
    pub options: CalibrateOptions,
    /// The capture noise estimated from the captures (None: no neutral or no vertices).
    pub noise: Option<NoiseEstimate>,
    /// The σ the prior's weights were set with (the estimate, or `options.noise`).
    pub noise_used: f64,
    /// The prior's solve of the expression shapes (None: no prior, or an iterative fit).
    pub shapes_prior: Option<SmoothReport>,
    /// The prior's solve of the neutral (None: the aligned capture as it is).
    pub neutral_prior: Option<SmoothReport>,
    /// The neutral pooled from every capture (None: the neutral capture alone).
    pub neutral_pool: Option<PooledNeutral>,
}

/// Rigid transform y ≈ R x + t of 3-D points (Kabsch).
pub fn kabsch(x: &[f64], y: &[f64], points: &[usize]) -> ([[f64; 3]; 3], [f64; 3]) {
    let np = points.len().max(1) as f64;
    let mut cx = [0.0; 3];
    let mut cy = [0.0; 3];
    for &p in points {
        for d in 0..3 {
            cx[d] += x[3 * p + d] / np;
            cy[d] += y[3 * p + d] / np;
        }
    }
    let mut h = Mat::<f64>::zeros(3, 3);
    for &p in points {
        for a in 0..3 {
            for b in 0..3 {
                h[(a, b)] += (x[3 * p + a] - cx[a]) * (y[3 * p + b] - cy[b]);
            }
        }
    }
    let mut r = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    if let Ok(svd) = h.svd() {
        let (u, v) = (svd.U(), svd.V());
        let mut d = [1.0, 1.0, 1.0];
        let vut = v * u.transpose();
        let det = vut[(0, 0)] * (vut[(1, 1)] * vut[(2, 2)] - vut[(1, 2)] * vut[(2, 1)])
            - vut[(0, 1)] * (vut[(1, 0)] * vut[(2, 2)] - vut[(1, 2)] * vut[(2, 0)])
            + vut[(0, 2)] * (vut[(1, 0)] * vut[(2, 1)] - vut[(1, 1)] * vut[(2, 0)]);
        if det < 0.0 {
            d[2] = -1.0;
        }
        for a in 0..3 {
            for b in 0..3 {
                r[a][b] = (0..3).map(|k| v[(a, k)] * d[k] * u[(b, k)]).sum();
            }
        }
    }
    let mut t = [0.0; 3];
    for a in 0..3 {
        t[a] = cy[a] - (0..3).map(|b| r[a][b] * cx[b]).sum::<f64>();
    }
    (r, t)
}

fn apply_rigid(x: &[f64], r: &[[f64; 3]; 3], t: &[f64; 3]) -> Vec<f64> {
    let mut out = vec![0.0; x.len()];
    for p in 0..x.len() / 3 {
        for a in 0..3 {
            out[3 * p + a] = t[a] + (0..3).map(|b| r[a][b] * x[3 * p + b]).sum::<f64>();
        }
    }
    out
}

fn rms(a: &[f64], b: &[f64], points: Option<&[u32]>, dim: usize) -> f64 {
    let np = a.len() / dim;
    let (sum, cnt) = match points {
        None => ((0..np).map(|p| point_d2(a, b, p, dim)).sum::<f64>(), np),
        Some(idx) => (
            idx.iter()
                .map(|&p| point_d2(a, b, p as usize, dim))
                .sum::<f64>(),
            idx.len(),
        ),
    };
    (sum / cnt.max(1) as f64).sqrt()
}

fn point_d2(a: &[f64], b: &[f64], p: usize, dim: usize) -> f64 {
    (0..dim)
        .map(|d| (a[p * dim + d] - b[p * dim + d]).powi(2))
        .sum()
}

/// The points no control of the rig moves (outside the `face` region), when at least 30 exist:
/// they define the rigid frame of a capture.
pub fn static_points(set: &ResolvedSet, n_points: usize) -> Option<Vec<usize>> {
    let mut moving = vec![false; n_points];
    if let Some(face) = set.regions.get("face") {
        face.iter().for_each(|&p| moving[p as usize] = true);
    }
    let pts: Vec<usize> = (0..n_points).filter(|&p| !moving[p]).collect();
    (pts.len() >= 30).then_some(pts)
}

/// Every capture aligned to `reference` on `points` (all when None), each by
/// [`align_capture`]: captures in the frame of the rig they are tracked with.
pub fn align_all(
    captures: &[Vec<f64>],
    reference: &[f64],
    points: Option<&[usize]>,
) -> Vec<Vec<f64>> {
    captures
        .iter()
        .map(|c| align_capture(c, reference, points.map(<[usize]>::to_vec)).0)
        .collect()
}

/// Aligns `capture` to `reference` on `points` (all when None); returns the aligned capture.
pub fn align_capture(
    capture: &[f64],
    reference: &[f64],
    points: Option<Vec<usize>>,
) -> (Vec<f64>, Alignment) {
    let np = capture.len() / 3;
    let pts = points
        .filter(|p| p.len() >= 10)
        .unwrap_or_else(|| (0..np).collect());
    let (r, t) = kabsch(capture, reference, &pts);
    let aligned = apply_rigid(capture, &r, &t);
    let sel: Vec<u32> = pts.iter().map(|&p| p as u32).collect();
    let trace = r[0][0] + r[1][1] + r[2][2];
    let angle = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
    let al = Alignment {
        rotation_deg: angle,
        translation: t,
        rms_before: rms(capture, reference, Some(&sel), 3),
        rms_after: rms(&aligned, reference, Some(&sel), 3),
        points: pts.len(),
    };
    (aligned, al)
}

/// Calibrates `rig` in place to the captures (one per expression of `set`, same order):
/// alignment, the capture noise, the neutral, the mistakes (Eq. 32), then Eq. 33.
pub fn calibrate(
    rig: &mut dyn Rig,
    set: &ResolvedSet,
    captures: &[Vec<f64>],
    opts: &CalibrateOptions,
) -> Result<CalibrationReport> {
    opts.validate()?;
    check_captures(&*rig, set, captures)?;
    let t_start = std::time::Instant::now();
    let ne = set.expressions.len();
    let dim = (rig.n_outputs() / rig.n_points()).max(1);
    let vertices = rig.output_kind() == OutputKind::Vertices && dim == 3;
    let np = rig.n_points();
    let theta0 = rig.params().to_vec();
    let rest0 = rig.rest(&theta0);

    // 1. Alignment; the capture noise, from the points that should not move.
    let (aligned, alignments, neutral_idx) =
        align_captures(set, captures, &rest0, opts.align && vertices);
    tracing::info!("calibration: estimating the capture noise");
    let noise = vertices.then(|| capture_noise(set, &aligned, np)).flatten();
    let sigma = opts
        .noise
        .or(noise.as_ref().map(|n| n.sigma))
        .unwrap_or(0.0);
    let prior_on = opts.prior.weight != PriorWeight::Fixed(0.0);
    // The mesh graph of the smoothness term (none without faces: the prior keeps only its
    // magnitude term there).
    let neighbours: Vec<Vec<u32>> = match (vertices, rig.topology()) {
        (true, Some(t)) => t.neighbours(np),
        _ => vec![Vec::new(); np],
    };
    let neutral = match (opts.replace_neutral, neutral_idx) {
        (true, Some(k)) => {
            let ctx = NeutralContext {
                set,
                aligned: &aligned,
                theta0: &theta0,
                rest0: &rest0,
                neighbours: &neighbours,
                smooth: prior_on && opts.prior.neutral && vertices,
                pool: opts.pool_neutral && vertices,
            };
            replace_neutral(rig, &ctx, k, sigma, opts)
        }
        _ => NeutralOutcome::unchanged(sigma),
    };

    // The residuals' noise: the capture's, plus the neutral's where it was replaced.
    let residual_noise = if neutral.replaced {
        (sigma * sigma + neutral.variance).sqrt()
    } else {
        sigma
    };
    let ctx = FitContext {
        set,
        aligned: &aligned,
        neighbours: &neighbours,
        vertices,
        residual_noise,
    };

    // 2. Mistakes: Eq. 32, from the captures checked against the fitted rig (the template's
    // shapes on the new neutral: [`mistakes`]).
    let (controls, masks, checks) = find_mistakes(&*rig, set, &aligned, sigma, opts)?;
    let allowed = allowed_points(&*rig, set, &masks);
    rig.widen_for_fit(&allowed)?;
    // Errors before.
    let theta_start = rig.params().to_vec();
    let asked: Vec<&[f64]> = set
        .expressions
        .iter()
        .map(|e| e.controls.as_slice())
        .collect();
    let before = fit_errors(&*rig, &asked, &theta_start, &aligned, &masks);
    tracing::debug!(
        "calibration: setup {:.2} s",
        t_start.elapsed().as_secs_f64()
    );

    // 3. Eq. 33 over the parameters of the asked-for controls.
    tracing::info!("calibration: fitting the shapes (Eq. 33)");
    let (theta, method, shapes_prior, n_free) =
        solve_eq33(&*rig, &ctx, &controls, &masks, &theta_start, opts)?;
    rig.set_params(&theta);
    let used: Vec<&[f64]> = controls.iter().map(|c| c.as_slice()).collect();
    let after = fit_errors(&*rig, &used, &theta, &aligned, &masks);
    let robust: Vec<f64> = shapes_prior
        .as_ref()
        .map(|p| p.expression_weights.clone())
        .filter(|w| w.len() == ne)
        .unwrap_or_else(|| vec![1.0; ne]);
    let expressions = (0..ne)
        .map(|k| {
            let (decision, reason) = decide(checks[k].as_ref(), robust[k], opts);
            ExpressionReport {
                decision,
                reason,
                robust_weight: robust[k],
                name: set.expressions[k].name.clone(),
                masked_before: before[k].0,
                masked_after: after[k].0,
                whole_before: before[k].1,
                whole_after: after[k].1,
                alignment: alignments[k].clone(),
                spurious: checks[k].as_ref().map_or_else(Vec::new, |c| {
                    c.strays.iter().map(|s| (s.name.clone(), s.value)).collect()
                }),
                check: checks[k].clone(),
                mask_points: masks[k].as_ref().map_or(np, |m| m.len()),
            }
        })
        .collect();
    Ok(CalibrationReport {
        expressions,
        method: method.into(),
        free_parameters: n_free,
        neutral_replaced: neutral.replaced,
        options: opts.clone(),
        noise,
        noise_used: sigma,
        shapes_prior,
        neutral_prior: neutral.prior,
        neutral_pool: neutral.pool,
    })
}

/// The decision on one capture and its reason: mistaken when the check found strays,
/// down-weighted when the robust reweighting took its weight below [`DOWN_WEIGHTED`], else
/// kept. The asked-for control whose strength in the capture is farthest from the template's
/// shape, beyond [`STRENGTH_NOTE`], is named: a performer's own shape or an over- or underdone
/// expression, which one capture cannot tell apart.
fn decide(
    check: Option<&CaptureCheck>,
    weight: f64,
    opts: &CalibrateOptions,
) -> (Decision, String) {
    let mut why = Vec::new();
    let mut decision = Decision::Kept;
    if let Some(c) = check {
        for s in &c.strays {
            decision = Decision::Mistaken;
            let how = if opts.augment {
                "fitted as c⁺"
            } else {
                "its points masked out"
            };
            why.push(match &s.evidence {
                mistakes::Evidence::Outside { z } => format!(
                    "{} at {:.2} moved the face where the asked-for controls do not (z = {z:.1}; {how})",
                    s.name, s.value
                ),
                mistakes::Evidence::Size { ratio } => format!(
                    "{} at {:.2} moved {ratio:.2}× as much as the asked-for controls on their points, more than a performer's own shape holds ({how})",
                    s.name, s.value
                ),
            });
        }
    }
    if weight < DOWN_WEIGHTED {
        if decision == Decision::Kept {
            decision = Decision::DownWeighted;
        }
        why.push(format!(
            "the other captures of its shapes disagree with it: weight ×{weight:.2}"
        ));
    }
    if let Some((name, s)) = check.and_then(|c| {
        c.strength
            .iter()
            .filter(|(_, s)| (s - 1.0).abs() > STRENGTH_NOTE)
            .max_by(|a, b| (a.1 - 1.0).abs().total_cmp(&(b.1 - 1.0).abs()))
    }) {
        why.push(format!("strength {s:.2}× ({name})"));
    }
    (decision, why.join("; "))
}

/// What every solve of Eq. 33 in one calibration shares.
struct FitContext<'a> {
    set: &'a ResolvedSet,
    aligned: &'a [Vec<f64>],
    neighbours: &'a [Vec<u32>],
    vertices: bool,
    residual_noise: f64,
}

/// Eq. 33 over the parameters of the asked-for controls, from `theta0`, with the expressions'
/// `controls` (c or c⁺) and `masks`: the new θ, the method, the prior's report and the
/// number of free parameters.
fn solve_eq33(
    rig: &dyn Rig,
    ctx: &FitContext,
    controls: &[Vec<f64>],
    masks: &[Option<Vec<u32>>],
    theta0: &[f64],
    opts: &CalibrateOptions,
) -> Result<(Vec<f64>, &'static str, Option<SmoothReport>, usize)> {
    let (free, reg) = free_parameters(rig, ctx.set, opts);
    let weights: Vec<f64> = ctx
        .set
        .expressions
        .iter()
        .map(|e| e.weight * opts.data_weight)
        .collect();
    let fit = MaskedFit {
        controls,
        targets: ctx.aligned,
        masks,
        weights: &weights,
        theta0,
        free: &free,
        reg,
    };
    let (theta, method, rep) = fit_shapes(
        rig,
        &fit,
        ctx.vertices,
        ctx.neighbours,
        ctx.residual_noise,
        opts,
    )?;
    Ok((theta, method, rep, free.len()))
}

/// RMS per-point error of the rig at `theta` and `controls[k]` against each aligned capture:
/// (inside the mask, over every point).
fn fit_errors(
    rig: &dyn Rig,
    controls: &[&[f64]],
    theta: &[f64],
    aligned: &[Vec<f64>],
    masks: &[Option<Vec<u32>>],
) -> Vec<(f64, f64)> {
    let dim = (rig.n_outputs() / rig.n_points()).max(1);
    (0..controls.len())
        .map(|k| {
            let r = rig.eval(controls[k], theta);
            (
                rms(&r, &aligned[k], masks[k].as_deref(), dim),
                rms(&r, &aligned[k], None, dim),
            )
        })
        .collect()
}

/// The parameters Eq. 33 frees (those of every asked-for control) and the regulariser's
/// weight over them (a mean with `reg_mean`).
fn free_parameters(
    rig: &dyn Rig,
    set: &ResolvedSet,
    opts: &CalibrateOptions,
) -> (ParamSubset, f64) {
    let mut free = ParamSubset::default();
    for e in &set.expressions {
        free = free.union(&rig.active_param_blocks(&e.controls));
    }
    let reg = if opts.reg_mean {
        opts.reg_weight / free.len().max(1) as f64
    } else {
        opts.reg_weight
    };
    (free, reg)
}

/// The captures: one per expression, each of the rig's size and finite.
fn check_captures(rig: &dyn Rig, set: &ResolvedSet, captures: &[Vec<f64>]) -> Result<()> {
    let ne = set.expressions.len();
    if captures.len() != ne {
        return Err(Error::shape(
            "captures",
            format!("{ne} (one per expression)"),
            captures.len(),
        ));
    }
    let m = rig.n_outputs();
    for (e, c) in set.expressions.iter().zip(captures) {
        if c.len() != m {
            return Err(Error::shape(
                format!("capture `{}`", e.name),
                format!("{m} values ({} points)", rig.n_points()),
                c.len(),
            ));
        }
        if let Some(i) = c.iter().position(|v| !v.is_finite()) {
            return Err(Error::invalid(format!(
                "capture `{}`: value {i} (point {}) is not finite",
                e.name,
                i / 3
            )));
        }
    }
    Ok(())
}

/// Step 1, alignment: the neutral to the rig's rest `rest0`, every other capture to the
/// aligned neutral (the captures as they are when `align` is false). Returns the aligned
/// captures, their alignments and the neutral expression's index.
fn align_captures(
    set: &ResolvedSet,
    captures: &[Vec<f64>],
    rest0: &[f64],
    align: bool,
) -> (Vec<Vec<f64>>, Vec<Option<Alignment>>, Option<usize>) {
    let ne = set.expressions.len();
    let np = rest0.len() / 3;
    tracing::info!("calibration: aligning {ne} captures");
    let neutral_idx = set
        .expressions
        .iter()
        .position(|e| e.controls.iter().all(|v| *v == 0.0));
    let mut aligned: Vec<Vec<f64>> = captures.to_vec();
    let mut alignments: Vec<Option<Alignment>> = vec![None; ne];
    // Rigid frame: the points no control moves (back of the head, ears…) when there are
    // enough of them, else the points outside the expression's mask.
    let fixed = static_points(set, np);
    let outside_mask = |k: usize| -> Option<Vec<usize>> {
        set.expressions[k].mask.as_ref().map(|mk| {
            let mut inside = vec![false; np];
            mk.iter().for_each(|&p| inside[p as usize] = true);
            (0..np).filter(|&p| !inside[p]).collect()
        })
    };
    if align {
        let reference_neutral = match neutral_idx {
            Some(k) => {
                let (a, al) = align_capture(&captures[k], rest0, fixed.clone());
                aligned[k] = a.clone();
                alignments[k] = Some(al);
                a
            }
            None => rest0.to_vec(),
        };
        for k in 0..ne {
            if Some(k) == neutral_idx {
                continue;
            }
            let outside: Option<Vec<usize>> = fixed.clone().or_else(|| outside_mask(k));
            let (a, al) = align_capture(&captures[k], &reference_neutral, outside);
            aligned[k] = a;
            alignments[k] = Some(al);
        }
    }
    (aligned, alignments, neutral_idx)
}

/// What the neutral step needs besides the rig.
struct NeutralContext<'a> {
    set: &'a ResolvedSet,
    aligned: &'a [Vec<f64>],
    theta0: &'a [f64],
    rest0: &'a [f64],
    neighbours: &'a [Vec<u32>],
    /// Smooth the neutral with the prior (`prior.neutral`).
    smooth: bool,
    /// Pool it from every capture ([`neutral`]).
    pool: bool,
}

/// The neutral step's outcome.
struct NeutralOutcome {
    replaced: bool,
    /// Per-coordinate variance of the rig's new neutral.
    variance: f64,
    prior: Option<SmoothReport>,
    pool: Option<PooledNeutral>,
}

impl NeutralOutcome {
    fn unchanged(sigma: f64) -> Self {
        NeutralOutcome {
            replaced: false,
            variance: sigma * sigma,
            prior: None,
            pool: None,
        }
    }
}

/// The rig's rest becomes the aligned neutral capture `k`, pooled from every capture that
/// does not move a point ([`neutral::pool`]) and, when asked, smoothed by the prior.
fn replace_neutral(
    rig: &mut dyn Rig,
    ctx: &NeutralContext,
    k: usize,
    sigma: f64,
    opts: &CalibrateOptions,
) -> NeutralOutcome {
    let mut out = NeutralOutcome::unchanged(sigma);
    let mut base = ctx.aligned[k].clone();
    let mut sigma_n = sigma;
    if ctx.pool && sigma > 0.0 {
        tracing::info!("calibration: pooling the neutral from every capture");
        let rig_ref: &dyn Rig = &*rig;
        let displacement: Vec<Vec<f64>> = {
            use rayon::prelude::*;
            ctx.set
                .expressions
                .par_iter()
                .map(|e| linalg::sub(&rig_ref.eval(&e.controls, ctx.theta0), ctx.rest0))
                .collect()
        };
        if let Some(p) = neutral::pool(ctx.aligned, k, &displacement, sigma) {
            base = p.neutral.clone();
            sigma_n = p.sigma;
            out.pool = Some(p);
        }
    }
    out.variance = sigma_n * sigma_n;
    let neutral = if ctx.smooth && sigma_n > 0.0 {
        tracing::info!("calibration: denoising the captured neutral");
        let (n, rep) = smooth_neutral(ctx.rest0, &base, ctx.neighbours, sigma_n, opts);
        out.variance = sigma_n * sigma_n * rep.dof / rep.observations.max(1) as f64;
        out.prior = Some(rep);
        n
    } else {
        base
    };
    out.replaced = rig.set_rest(&neutral).is_ok();
    out
}

/// Step 2, Eq. 32: the controls each capture is fitted with (c, or c⁺ with `augment`), its
/// mask (the expression's, less the strays' points outside the asked-for controls' with
/// `mask_mistakes`) and each capture's mistake check ([`mistakes::check_captures`] against the
/// rig as it is: the fitted rig).
type Mistakes = (
    Vec<Vec<f64>>,
    Vec<Option<Vec<u32>>>,
    Vec<Option<CaptureCheck>>,
);
fn find_mistakes(
    rig: &dyn Rig,
    set: &ResolvedSet,
    aligned: &[Vec<f64>],
    sigma: f64,
    opts: &CalibrateOptions,
) -> Result<Mistakes> {
    let ne = set.expressions.len();
    let np = rig.n_points();
    let mut controls: Vec<Vec<f64>> = set.expressions.iter().map(|e| e.controls.clone()).collect();
    let mut masks: Vec<Option<Vec<u32>>> = set
        .expressions
        .iter()
        .map(|e| if opts.use_masks { e.mask.clone() } else { None })
        .collect();
    let mut checks: Vec<Option<CaptureCheck>> = vec![None; ne];
    if !(opts.augment || opts.mask_mistakes) {
        return Ok((controls, masks, checks));
    }
    tracing::info!("calibration: checking the captures for mistakes (Eq. 32)");
    let l1 = BoundedOptions::default().l1 * rig.length_scale().powi(2);
    let mut found = mistakes::check_captures(
        rig,
        rig.params(),
        set,
        aligned,
        sigma,
        l1,
        opts.spurious_threshold,
    )?;
    let neutral = rig.rest(rig.params());
    mistakes::refine_values(rig, rig.params(), set, aligned, &neutral, &mut found);
    for (k, check) in found.into_iter().enumerate() {
        let e = &set.expressions[k];
        if opts.augment {
            controls[k] = check.c_plus.clone();
        }
        if opts.mask_mistakes && !check.strays.is_empty() {
            let primary = e.primary();
            let mut own = vec![false; np];
            for j in 0..primary.len() {
                if primary[j] {
                    set.regions.moved[j]
                        .iter()
                        .for_each(|&p| own[p as usize] = true);
                }
            }
            let mut drop = vec![false; np];
            for s in &check.strays {
                set.regions.moved[s.control]
                    .iter()
                    .filter(|&&p| !own[p as usize])
                    .for_each(|&p| drop[p as usize] = true);
            }
            let base: Vec<u32> = masks[k].clone().unwrap_or_else(|| (0..np as u32).collect());
            masks[k] = Some(base.into_iter().filter(|&p| !drop[p as usize]).collect());
        }
        checks[k] = Some(check);
    }
    Ok((controls, masks, checks))
}

/// Let each asked-for control reach the masked points of its expressions, inside its own
/// region (a smile may not learn jaw motion from a phoneme that also opens the jaw).
fn allowed_points(
    rig: &dyn Rig,
    set: &ResolvedSet,
    masks: &[Option<Vec<u32>>],
) -> Vec<Option<Vec<u32>>> {
    let ne = set.expressions.len();
    let np = rig.n_points();
    let n = rig.n_controls();
    (0..n)
        .map(|j| {
            let users: Vec<usize> = (0..ne)
                .filter(|&k| set.expressions[k].controls[j] != 0.0)
                .collect();
            if users.is_empty() {
                return Some(Vec::new());
            }
            if users.iter().any(|&k| masks[k].is_none()) {
                return None;
            }
            let mut e = vec![0.0; n];
            e[j] = 1.0;
            let region = set.regions.of_controls(rig, &e);
            let mut in_region = vec![false; np];
            region.iter().for_each(|&p| in_region[p as usize] = true);
            let mut pts: Vec<u32> = users
                .iter()
                .flat_map(|&k| masks[k].as_deref().unwrap_or(&[]).iter().copied())
                .filter(|&p| in_region[p as usize])
                .collect();
            pts.sort_unstable();
            pts.dedup();
            Some(pts)
        })
        .collect()
}

/// Step 3, Eq. 33: the exact solve with the prior where the rig has one, else the prior's
/// targets fitted by L-BFGS (rigs not linear in θ, with vertices), else L-BFGS on the
/// captures; the prior on the mesh graph `neighbours` with the residuals' noise.
fn fit_shapes(
    rig: &dyn Rig,
    fit: &MaskedFit,
    vertices: bool,
    neighbours: &[Vec<u32>],
    residual_noise: f64,
    opts: &CalibrateOptions,
) -> Result<(Vec<f64>, &'static str, Option<SmoothReport>)> {
    let prior_on = opts.prior.weight != PriorWeight::Fixed(0.0);
    let dim = (rig.n_outputs() / rig.n_points()).max(1);
    let t_start = std::time::Instant::now();
    Ok(match rig.linear_fit(fit) {
        Some(lf) => {
            let lf = lf?;
            tracing::debug!(
                "calibration: linear system {:.2} s",
                t_start.elapsed().as_secs_f64()
            );
            // Off (`weight = fixed 0`), the same solve is the exact interpolating one.
            let (updates, rep) =
                smooth::solve(&lf, neighbours, residual_noise, &opts.prior, fit.reg);
            let mut theta = fit.theta0.to_vec();
            for (i, d) in updates {
                theta[i] += d;
            }
            if theta.iter().any(|x| !x.is_finite()) {
                return Err(Error::numerical(
                    "calibration produced non-finite parameters",
                    "check the captures for NaN/Inf and raise the regulariser weight",
                ));
            }
            (theta, "exact", prior_on.then_some(rep))
        }
        None if prior_on && vertices => {
            // The prior on the rig's linearisation, then the framework's own fit to the
            // denoised targets it gives.
            let (pc, pt, pm, pw, rep) =
                prior_targets(rig, fit, neighbours, residual_noise, &opts.prior);
            let fit2 = MaskedFit {
                controls: &pc,
                targets: &pt,
                masks: &pm,
                weights: &pw,
                ..*fit
            };
            (lbfgs_fit(rig, &fit2, dim, opts)?, "lbfgs", Some(rep))
        }
        None => (lbfgs_fit(rig, fit, dim, opts)?, "lbfgs", None),
    })
}

/// The capture noise of `aligned` captures of `set` (flat xyz, the rig's points): against the
/// neutral capture on the rig's static points, else outside each expression's mask
/// ([`noise::estimate`]). `None` without a neutral expression or without samples.
pub fn capture_noise(set: &ResolvedSet, aligned: &[Vec<f64>], np: usize) -> Option<NoiseEstimate> {
    let k0 = set
        .expressions
        .iter()
        .position(|e| e.controls.iter().all(|v| *v == 0.0))?;
    let (pts, source): (Vec<Vec<usize>>, &str) = match static_points(set, np) {
        Some(f) => (vec![f; aligned.len()], "static points"),
        None => (
            set.expressions
                .iter()
                .map(|e| match &e.mask {
                    Some(mk) => {
                        let mut inside = vec![false; np];
                        mk.iter().for_each(|&p| inside[p as usize] = true);
                        (0..np).filter(|&p| !inside[p]).collect()
                    }
                    None => Vec::new(),
                })
                .collect(),
            "outside the masks",
        ),
    };
    let refs: Vec<&[usize]> = pts.iter().map(|p| p.as_slice()).collect();
    noise::estimate(aligned, k0, &refs, source)
}

/// Targets of the prior for a rig whose fit is iterative (not linear in θ): the prior's solve
/// ([`smooth::solve`]) on the rig's linearisation at θ0 — one column per control the
/// expressions use, its shape S_j = R(e_j; θ0) − R(0; θ0) (the magnitude term from |S_j|),
/// expression k activating column j by c_kj — gives smooth, noise-aware corrections Δ_j of
/// every control's shape. The framework's fit then runs on the denoised geometry they imply:
/// a pseudo-capture R(e_j; θ0) + Δ_j of every control alone (which also fixes how an
/// expression that moves several controls is split between them) and each expression's
/// R(c_k; θ0) + Σ_j c_kj Δ_j inside its mask.
type Targets = (
    Vec<Vec<f64>>,
    Vec<Vec<f64>>,
    Vec<Option<Vec<u32>>>,
    Vec<f64>,
    SmoothReport,
);
fn prior_targets(
    rig: &dyn Rig,
    fit: &MaskedFit,
    neighbours: &[Vec<u32>],
    residual_noise: f64,
    prior: &PriorOptions,
) -> Targets {
    use rayon::prelude::*;
    let n = rig.n_controls();
    let m = rig.n_outputs();
    let nv = m / 3;
    let used: Vec<usize> = (0..n)
        .filter(|&j| fit.controls.iter().any(|c| c[j] != 0.0))
        .collect();
    let zero = vec![0.0; n];
    let rest = rig.eval(&zero, fit.theta0);
    let unit = |j: usize| {
        let mut e = zero.clone();
        e[j] = 1.0;
        e
    };
    let shapes: Vec<Vec<f64>> = used
        .par_iter()
        .map(|&j| linalg::sub(&rig.eval(&unit(j), fit.theta0), &rest))
        .collect();
    let columns = shapes
        .iter()
        .enumerate()
        .map(|(u, s)| {
            let norm: Vec<f64> = s
                .chunks_exact(3)
                .map(|x| (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt())
                .collect();
            let mx = norm.iter().cloned().fold(0.0, f64::max);
            crate::rig::FitColumn {
                support: (0..nv as u32).collect(),
                offset: u * m,
                magnitude: norm
                    .iter()
                    .map(|x| if mx > 0.0 { x / mx } else { 0.0 })
                    .collect(),
            }
        })
        .collect();
    let expressions = (0..fit.controls.len())
        .into_par_iter()
        .map(|k| {
            let mut mask = vec![fit.masks[k].is_none(); nv];
            if let Some(idx) = &fit.masks[k] {
                idx.iter()
                    .filter(|&&p| (p as usize) < nv)
                    .for_each(|&p| mask[p as usize] = true);
            }
            crate::rig::FitExpression {
                weight: fit.weights[k],
                activation: used.iter().map(|&j| fit.controls[k][j]).collect(),
                mask,
                residual: linalg::sub(&fit.targets[k], &rig.eval(&fit.controls[k], fit.theta0)),
            }
        })
        .collect();
    let lf = crate::rig::LinearFit {
        n_vertices: nv,
        columns,
        expressions,
    };
    let (updates, rep) = smooth::solve(&lf, neighbours, residual_noise, prior, fit.reg);
    let mut delta = vec![0.0; used.len() * m];
    for (i, d) in updates {
        delta[i] = d;
    }
    let mean_w = fit.weights.iter().sum::<f64>() / fit.weights.len().max(1) as f64;
    let (mut controls, mut targets, mut masks, mut weights) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (u, &j) in used.iter().enumerate() {
        let mut t = rest.clone();
        linalg::axpy(1.0, &shapes[u], &mut t);
        linalg::axpy(1.0, &delta[u * m..(u + 1) * m], &mut t);
        controls.push(unit(j));
        targets.push(t);
        masks.push(None);
        weights.push(mean_w);
    }
    for k in 0..fit.controls.len() {
        let mut t = rig.eval(&fit.controls[k], fit.theta0);
        for (u, &j) in used.iter().enumerate() {
            let c = fit.controls[k][j];
            if c != 0.0 {
                linalg::axpy(c, &delta[u * m..(u + 1) * m], &mut t);
            }
        }
        controls.push(fit.controls[k].clone());
        targets.push(t);
        masks.push(fit.masks[k].clone());
        weights.push(fit.weights[k]);
    }
    (controls, targets, masks, weights, rep)
}

/// The captures with their noise removed by the prior, for fine-tuning: each capture v_k
/// becomes R(c_k; θ) plus its residual r_k = v_k − R(c_k; θ) smoothed over the mesh (one
/// column per capture over every vertex, no magnitude term, each capture's λ by SURE with the
/// capture noise σ: [`smooth::solve`]). What the rig does not explain smoothly — a mistake, a
/// combination corrective, the performer's own shape — stays; the white capture noise, which a
/// tracking rig fine-tuned on it would otherwise learn, goes. `None` for rigs without vertices
/// or faces, or at σ = 0.
pub fn denoise_captures(
    rig: &dyn Rig,
    theta: &[f64],
    controls: &[Vec<f64>],
    captures: &[Vec<f64>],
    sigma: f64,
    prior: &PriorOptions,
) -> Option<Vec<Vec<f64>>> {
    use rayon::prelude::*;
    let np = rig.n_points();
    if sigma <= 0.0 || rig.output_kind() != OutputKind::Vertices || rig.n_outputs() != 3 * np {
        return None;
    }
    let neighbours = rig.topology()?.neighbours(np);
    let m = rig.n_outputs();
    let k = captures.len();
    let models: Vec<Vec<f64>> = controls.par_iter().map(|c| rig.eval(c, theta)).collect();
    let fit = crate::rig::LinearFit {
        n_vertices: np,
        columns: (0..k)
            .map(|u| crate::rig::FitColumn {
                support: (0..np as u32).collect(),
                offset: u * m,
                magnitude: vec![1.0; np],
            })
            .collect(),
        expressions: (0..k)
            .map(|u| crate::rig::FitExpression {
                weight: 1.0,
                activation: (0..k).map(|w| if w == u { 1.0 } else { 0.0 }).collect(),
                mask: vec![true; np],
                residual: linalg::sub(&captures[u], &models[u]),
            })
            .collect(),
    };
    let prior = PriorOptions {
        weight: PriorWeight::Auto,
        magnitude_weight: 0.0,
        ..*prior
    };
    let (updates, _) = smooth::solve(&fit, &neighbours, sigma, &prior, 0.0);
    let mut out = models;
    for (i, d) in updates {
        out[i / m][i % m] += d;
    }
    Some(out)
}

/// The neutral: the template's rest plus the prior's smooth correction towards the aligned
/// neutral capture (one column over every vertex, no magnitude term, λ by SURE with the
/// capture noise σ).
fn smooth_neutral(
    rest: &[f64],
    capture: &[f64],
    neighbours: &[Vec<u32>],
    sigma: f64,
    opts: &CalibrateOptions,
) -> (Vec<f64>, SmoothReport) {
    let nv = rest.len() / 3;
    let fit = crate::rig::LinearFit {
        n_vertices: nv,
        columns: vec![crate::rig::FitColumn {
            support: (0..nv as u32).collect(),
            offset: 0,
            magnitude: vec![1.0; nv],
        }],
        expressions: vec![crate::rig::FitExpression {
            weight: 1.0,
            activation: vec![1.0],
            mask: vec![true; nv],
            residual: linalg::sub(capture, rest),
        }],
    };
    let prior = PriorOptions {
        magnitude_weight: 0.0,
        ..opts.prior
    };
    let (updates, rep) = smooth::solve(&fit, neighbours, sigma, &prior, 0.0);
    let mut out = rest.to_vec();
    for (i, d) in updates {
        out[i] += d;
    }
    (out, rep)
}

/// Eq. 33 by L-BFGS over the free parameters (rigs without an exact solve), in the unitless
/// coordinates y = x/u (u: the entries' length units, [`crate::rig::units::param_units`]) and
/// with the data term over s² (s: the rig's length scale): the objective is the one of the
/// same rig in cm, so a rig in metres calibrates like it (and on a cm rig, u = 1 and s = 1,
/// this is the plain fit).
fn lbfgs_fit(
    rig: &dyn Rig,
    fit: &MaskedFit,
    dim: usize,
    opts: &CalibrateOptions,
) -> Result<Vec<f64>> {
    let s = rig.length_scale();
    let unit = fit.free.gather(&crate::rig::units::param_units(rig, s));
    let data_scale = 1.0 / (s * s);
    let x0: Vec<f64> = fit
        .free
        .gather(fit.theta0)
        .iter()
        .zip(&unit)
        .map(|(x, u)| x / u)
        .collect();
    let theta0_free = x0.clone();
    let np = rig.n_points();
    let mask_w: Vec<Vec<f64>> = fit
        .masks
        .iter()
        .map(|m| match m {
            None => vec![1.0; np],
            Some(idx) => {
                let mut w = vec![0.0; np];
                idx.iter().for_each(|&p| w[p as usize] = 1.0);
                w
            }
        })
        .collect();
    let mut obj = |y: &[f64], g: &mut [f64]| -> Result<f64> {
        let x: Vec<f64> = y.iter().zip(&unit).map(|(y, u)| y * u).collect();
        let mut theta = fit.theta0.to_vec();
        fit.free.scatter(&x, &mut theta);
        let mut f = 0.0;
        g.iter_mut().for_each(|v| *v = 0.0);
        for k in 0..fit.controls.len() {
            let mut r = linalg::sub(&rig.eval(&fit.controls[k], &theta), &fit.targets[k]);
            for (i, ri) in r.iter_mut().enumerate() {
                *ri *= mask_w[k][i / dim];
            }
            let w = fit.weights[k] * data_scale;
            f += w * linalg::norm2(&r);
            let gk = rig.vjp_theta(&fit.controls[k], &theta, &r, Some(fit.free));
            linalg::axpy(2.0 * w, &gk, g);
        }
        for i in 0..y.len() {
            g[i] *= unit[i];
            let d = y[i] - theta0_free[i];
            f += fit.reg * d * d;
            g[i] += 2.0 * fit.reg * d;
        }
        Ok(f)
    };
    let stop = StopRule {
        max_iters: opts.lbfgs_iters,
        grad_tol: opts.lbfgs_grad_tol,
        ..Default::default()
    };
    let r = optim::minimize(
        &mut obj,
        &x0,
        &Method::Lbfgs(LbfgsOptions::default()),
        &stop,
        &mut NoObserver,
    )?;
    let best: Vec<f64> = r.best_x.iter().zip(&unit).map(|(y, u)| y * u).collect();
    let mut theta = fit.theta0.to_vec();
    fit.free.scatter(&best, &mut theta);
    Ok(theta)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kabsch_recovers_a_rigid_motion() {
        let x: Vec<f64> = (0..60)
            .map(|i| ((i * 7919) % 101) as f64 / 10.0 - 5.0)
            .collect();
        let (s, c) = 0.3f64.sin_cos();
        let r = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
        let t = [0.5, -1.0, 2.0];
        let y = apply_rigid(&x, &r, &t);
        let pts: Vec<usize> = (0..20).collect();
        let (r2, t2) = kabsch(&x, &y, &pts);
        let y2 = apply_rigid(&x, &r2, &t2);
        let err = linalg::norm(&linalg::sub(&y, &y2));
        assert!(err < 1e-9, "kabsch error {err}: {r2:?} {t2:?}");
    }
}
