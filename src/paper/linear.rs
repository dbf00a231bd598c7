//! The linear examples of supplement Section 3, end to end, on the library's own parts: a
//! [`LinearRig`] Â (θ_T = its 9 entries), the linear-solve tracker (Section 3.1), the perturbed
//! trackers T1/T2 (Eq. 23, 28), the implicit gradient (Eq. 12/36b), Broyden estimates (Eq. 3)
//! and the outer optimiser loop. Data: Eq. 18-22.
//!
//! Stopping rule (the same for every table, as the paper's "many thousands of steps" suggest
//! plain gradient descent): lr = 0.02, stop when max |∇| ≤ 1e-9 (of the gradient the method
//! *uses*) or after 20,000 steps; divergence when ‖θ‖∞ > 1e3. L-BFGS is not used here: from
//! Â₀ = I its first line searches of the γ1-only problem run into the Â → ∞ valley of
//! Section 3.3 and never come back, which gradient descent avoids.

use crate::error::Result;
use crate::implicit::broyden::{self, DirectionStream, Directions, LowRank};
use crate::implicit::{implicit_gradient, Dvhat, ImplicitOptions};
use crate::linalg;
use crate::optim::{self, Method, NoObserver, SgdOptions, StopReason, StopRule};
use crate::rig::{LinearRig, Rig};
use crate::tracker::linear_solve::{LinearSolve, LinearSolveTracker};
use crate::tracker::perturbed::{PerturbKind, Perturbation, PerturbedTracker};
use crate::tracker::{TrackRequest, Tracker};
use faer::Mat;
use rayon::prelude::*;
use serde::Serialize;
use std::cell::RefCell;
use std::sync::Arc;

/// C of Eq. 20 (3×4, row-major).
pub const C: [f64; 12] = [
    1.0, 2.0, 3.0, 1.0, 2.0, -1.0, 1.0, 1.0, 3.0, -1.0, -2.0, 1.0,
];
/// V of Eq. 20.
pub const V: [f64; 12] = [
    -1.0,
    -2.0,
    -3.0,
    -1.0,
    4.0,
    -2.0,
    2.0,
    2.0,
    -2.0,
    2.0 / 3.0,
    4.0 / 3.0,
    -2.0 / 3.0,
];
/// A of Eq. 21.
pub const A: [f64; 9] = [-1.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, -2.0 / 3.0];
/// V̂ of Eq. 22.
pub const V_HAT: [f64; 12] = [
    -0.990, -2.00, -2.97, -1.00, 3.97, -1.98, 1.98, 2.01, -1.98, 0.667, 1.33, -0.667,
];
const IDENTITY: [f64; 9] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];

/// Column k of a 3×4 row-major matrix.
fn col(m: &[f64], k: usize) -> Vec<f64> {
    (0..3).map(|i| m[i * 4 + k]).collect()
}

/// Weights of the loss terms of Eq. 10.
#[derive(Clone, Copy, Debug)]
pub struct Gammas {
    /// γ1: control error.
    pub g1: f64,
    /// γ2: geometry error through the animation rig A.
    pub g2: f64,
    /// γ3: geometry error through the tracking rig Â.
    pub g3: f64,
}

/// The γ1-only and γ2-only rows of Tables 1-2.
const SINGLE_TERMS: [(&str, Gammas); 2] = [
    (
        "gamma1",
        Gammas {
            g1: 1.0,
            g2: 0.0,
            g3: 0.0,
        },
    ),
    (
        "gamma2",
        Gammas {
            g1: 0.0,
            g2: 1.0,
            g3: 0.0,
        },
    ),
];

/// Where ∂v̂/∂θ comes from in a fit.
#[derive(Clone, Debug)]
pub enum DvMode {
    /// Exact-inverse assumption (∂v̂/∂θ = 0).
    None,
    /// Exact (auto-diff).
    Exact,
    /// Broyden estimate (Eq. 3) with these directions; s chosen by L_Δ over `broyden::default_steps`.
    Broyden(Directions),
}

/// The outcome of one fit.
#[derive(Clone, Debug)]
pub struct Fit {
    /// Final Â (row-major).
    pub theta: Vec<f64>,
    /// Steps taken.
    pub iters: usize,
    /// Why it stopped.
    pub reason: StopReason,
    /// Mean over evaluations of Σ_k ‖∂v̂_k/∂θ‖²_F (the estimate used).
    pub mean_dvhat_norm: f64,
    /// Mean over evaluations of Σ_k ‖estimate − exact‖²_F (Eq. 27).
    pub mean_l_vhat_prime: f64,
    /// L_Δ(s) of every finite-difference sub-iteration (Broyden only).
    pub l_delta: Vec<Vec<f64>>,
}

/// A fitting problem of Section 3.
pub struct Problem<'a> {
    /// The tracker (inverse, T1, T2…).
    pub tracker: &'a dyn Tracker,
    /// The (c_k, v_k) pairs.
    pub pairs: Vec<(Vec<f64>, Vec<f64>)>,
    /// θ_R (the animation rig A) for the γ2 term.
    pub theta_r: Vec<f64>,
    /// Loss weights.
    pub gammas: Gammas,
    /// The rig structure Â(θ) (its own θ is not used).
    pub rig: LinearRig,
    /// Size of the (square) rig.
    pub dim: usize,
}

/// A square linear rig structure of size `dim`.
pub fn square_rig(dim: usize) -> LinearRig {
    LinearRig::new(dim, dim, &vec![0.0; dim * dim])
}

impl Problem<'_> {
    fn rig(&self) -> &LinearRig {
        &self.rig
    }

    /// The loss terms (L_γ1, L_γ2, L_γ3) at θ.
    pub fn terms(&self, theta: &[f64]) -> Result<[f64; 3]> {
        let rig = self.rig();
        let prep = self.tracker.prepare(rig, theta)?;
        let mut t = [0.0; 3];
        for (c, v) in &self.pairs {
            let ct = prep.track(&TrackRequest::new(v))?.controls;
            t[0] += linalg::norm2(&linalg::sub(&ct, c));
            t[1] += linalg::norm2(&linalg::sub(&rig.eval(&ct, &self.theta_r), v));
            t[2] += linalg::norm2(&linalg::sub(&rig.eval(&ct, theta), v));
        }
        Ok(t)
    }

    /// Exact ∂v̂_k/∂θ (dim × dim²) for the diagnostics of Tables 5-6 (tiny problem only).
    fn exact_dvhat(&self, theta: &[f64]) -> Result<Vec<Mat<f64>>> {
        let rig = self.rig();
        let prep = self.tracker.prepare(rig, theta)?;
        let (m, p) = (self.dim, theta.len());
        let mut out = Vec::new();
        for (_, v) in &self.pairs {
            let req = TrackRequest::new(v);
            let res = prep.track(&req)?;
            let mut d = Mat::<f64>::zeros(m, p);
            for i in 0..m {
                let e: Vec<f64> = (0..m).map(|j| if i == j { 1.0 } else { 0.0 }).collect();
                let row = prep
                    .dvhat_vjp(&req, &res, &e, None)
                    .ok_or_else(|| crate::Error::invalid("tracker without exact ∂v̂/∂θ"))??;
                for j in 0..p {
                    d[(i, j)] = row[j];
                }
            }
            out.push(d);
        }
        Ok(out)
    }

    /// Loss and gradient at θ with the given ∂v̂/∂θ sources per pair.
    fn loss_grad(&self, theta: &[f64], dv: &[Dvhat<'_>], grad: &mut [f64]) -> Result<f64> {
        let rig = self.rig();
        let prep = self.tracker.prepare(rig, theta)?;
        let g = self.gammas;
        grad.iter_mut().for_each(|x| *x = 0.0);
        let mut loss = 0.0;
        for (k, (c, v)) in self.pairs.iter().enumerate() {
            let req = TrackRequest::new(v);
            let res = prep.track(&req)?;
            let ct = &res.controls;
            let e1 = linalg::sub(ct, c);
            let e2 = linalg::sub(&rig.eval(ct, &self.theta_r), v);
            let e3 = linalg::sub(&rig.eval(ct, theta), v);
            loss +=
                g.g1 * linalg::norm2(&e1) + g.g2 * linalg::norm2(&e2) + g.g3 * linalg::norm2(&e3);
            // ∂ℓ/∂c (Eq. 13-15 before the chain rule through T).
            let mut dl_dc: Vec<f64> = e1.iter().map(|x| 2.0 * g.g1 * x).collect();
            if g.g2 != 0.0 {
                linalg::axpy(2.0 * g.g2, &rig.vjp_c(ct, &self.theta_r, &e2), &mut dl_dc);
            }
            if g.g3 != 0.0 {
                linalg::axpy(2.0 * g.g3, &rig.vjp_c(ct, theta, &e3), &mut dl_dc);
                // γ3's explicit dependence on θ through Â (Eq. 15, second part).
                linalg::axpy(2.0 * g.g3, &rig.vjp_theta(ct, theta, &e3, None), grad);
            }
            let gk = implicit_gradient(
                prep.as_ref(),
                &req,
                &res,
                &dl_dc,
                None,
                dv[k],
                None,
                &ImplicitOptions::default(),
            )?;
            linalg::axpy(1.0, &gk, grad);
        }
        Ok(loss)
    }

    /// v̂_k(θ) for every pair.
    fn vhats(&self, theta: &[f64]) -> Result<Vec<Vec<f64>>> {
        let rig = self.rig();
        let prep = self.tracker.prepare(rig, theta)?;
        self.pairs
            .iter()
            .map(|(_, v)| Ok(rig.eval(&prep.track(&TrackRequest::new(v))?.controls, theta)))
            .collect()
    }

    /// Fits θ_T from θ0 with `method` and `stop`, ∂v̂/∂θ from `mode`.
    pub fn fit(
        &self,
        theta0: &[f64],
        mode: &DvMode,
        method: &Method,
        stop: &StopRule,
        seed: u64,
    ) -> Result<Fit> {
        let p = theta0.len();
        let est: RefCell<Vec<LowRank>> = RefCell::new(vec![LowRank::zero(); self.pairs.len()]);
        let dirs = RefCell::new(DirectionStream::new(seed));
        let diag = RefCell::new((0usize, 0.0f64, 0.0f64, Vec::<Vec<f64>>::new()));
        let steps = broyden::default_steps();
        let mut obj = |theta: &[f64], grad: &mut [f64]| -> Result<f64> {
            let exact = match mode {
                DvMode::None => None,
                _ => self.exact_dvhat(theta).ok(),
            };
            let loss = match mode {
                DvMode::None => {
                    self.loss_grad(theta, &vec![Dvhat::None; self.pairs.len()], grad)?
                }
                DvMode::Exact => {
                    self.loss_grad(theta, &vec![Dvhat::Exact; self.pairs.len()], grad)?
                }
                DvMode::Broyden(d) => {
                    let v0 = self.vhats(theta)?;
                    let mut directions: Vec<Vec<f64>> = Vec::new();
                    match d {
                        Directions::Random(k) => {
                            for _ in 0..*k {
                                directions.push(dirs.borrow_mut().next_unit(p));
                            }
                        }
                        Directions::SteepestDescent => {
                            // Predictor: the gradient with the current estimates.
                            let e = est.borrow();
                            let dv: Vec<Dvhat> = e.iter().map(Dvhat::Estimate).collect();
                            let mut g0 = vec![0.0; p];
                            self.loss_grad(theta, &dv, &mut g0)?;
                            let nrm = linalg::norm(&g0);
                            if nrm > 0.0 {
                                directions.push(g0.iter().map(|x| -x / nrm).collect());
                            }
                        }
                    }
                    // v̂ at θ + s·d for every direction and step, in parallel (one tracker
                    // preparation serves every pair); the updates then run in order.
                    let all: Vec<Vec<Vec<Vec<f64>>>> = directions
                        .par_iter()
                        .map(|dir| {
                            steps
                                .iter()
                                .map(|&s| {
                                    let th: Vec<f64> =
                                        theta.iter().zip(dir).map(|(t, d)| t + s * d).collect();
                                    self.vhats(&th)
                                })
                                .collect::<Result<Vec<_>>>()
                        })
                        .collect::<Result<Vec<_>>>()?;
                    for (dir, per_s) in directions.iter().zip(&all) {
                        for k in 0..self.pairs.len() {
                            let (fds, ld, best) =
                                broyden::finite_differences(&v0[k], &steps, |s| {
                                    let i = steps.iter().position(|x| *x == s).unwrap_or(0);
                                    Ok(per_s[i][k].clone())
                                })?;
                            est.borrow_mut()[k].update(dir, &fds[best]);
                            diag.borrow_mut().3.push(ld);
                        }
                    }
                    for e in est.borrow_mut().iter_mut() {
                        e.compress(p.min(3 * p));
                    }
                    let e = est.borrow();
                    let dv: Vec<Dvhat> = e.iter().map(Dvhat::Estimate).collect();
                    self.loss_grad(theta, &dv, grad)?
                }
            };
            // Diagnostics of Tables 5-6.
            if let Some(ex) = exact {
                let mut d = diag.borrow_mut();
                let (norm, err) = match mode {
                    DvMode::Broyden(_) => {
                        let e = est.borrow();
                        let mut nrm = 0.0;
                        let mut err = 0.0;
                        for k in 0..ex.len() {
                            let b = e[k].dense(self.dim, p);
                            nrm += linalg::frob2(&b);
                            err += linalg::frob2(&(&b - &ex[k]));
                        }
                        (nrm, err)
                    }
                    DvMode::Exact => (ex.iter().map(linalg::frob2).sum(), 0.0),
                    DvMode::None => (0.0, ex.iter().map(linalg::frob2).sum()),
                };
                d.0 += 1;
                d.1 += norm;
                d.2 += err;
            }
            Ok(loss)
        };
        let r = optim::minimize(&mut obj, theta0, method, stop, &mut NoObserver)?;
        let d = diag.into_inner();
        let cnt = d.0.max(1) as f64;
        Ok(Fit {
            // Divergence keeps the last iterate: it is what shows the blow-up.
            theta: if r.reason == StopReason::Diverged {
                r.last_x
            } else {
                r.best_x
            },
            iters: r.iterations,
            reason: r.reason,
            mean_dvhat_norm: d.1 / cnt,
            mean_l_vhat_prime: d.2 / cnt,
            l_delta: d.3,
        })
    }
}

fn frob2_diff(a: &[f64], b: &[f64]) -> f64 {
    linalg::norm2(&linalg::sub(a, b))
}

/// ‖ÂC − V‖²_F over the given columns.
fn l_d(theta: &[f64], c: &[f64], v: &[f64], cols: usize) -> f64 {
    let a = linalg::from_row_major(3, 3, theta);
    (0..cols)
        .map(|k| frob2_diff(&linalg::matvec(&a, &col(c, k)), &col(v, k)))
        .sum()
}

/// The direct method: Â = V C⁺ (least squares over the given columns).
pub fn direct_fit(v: &[f64], c: &[f64], cols: usize) -> Vec<f64> {
    let cm = Mat::from_fn(3, cols, |i, k| c[i * 4 + k]);
    let vm = Mat::from_fn(3, cols, |i, k| v[i * 4 + k]);
    linalg::to_row_major(&(&vm * &linalg::pinv(&cm, 1e-12)))
}

fn pairs(c: &[f64], v: &[f64], cols: usize) -> Vec<(Vec<f64>, Vec<f64>)> {
    (0..cols).map(|k| (col(c, k), col(v, k))).collect()
}

/// Table 1 row.
#[derive(Clone, Debug, Serialize)]
pub struct Row1 {
    /// ‖ÂC − V‖²_F.
    #[serde(rename = "L_D")]
    pub l_d: f64,
    /// L_γ1 + L_γ2 + L_γ3 at the final Â.
    #[serde(rename = "L_gammas")]
    pub l_gammas: f64,
    /// ‖Â − A‖²_F.
    #[serde(rename = "A_err")]
    pub a_err: f64,
    /// Steps taken (0 for the direct method).
    pub iters: usize,
}

/// Table 2 row.
#[derive(Clone, Debug, Serialize)]
pub struct Row2 {
    /// ‖ÂC − V̂‖²_F.
    #[serde(rename = "L_D")]
    pub l_d: f64,
    /// L_γ1.
    #[serde(rename = "L_gamma1")]
    pub l_gamma1: f64,
    /// L_γ2.
    #[serde(rename = "L_gamma2")]
    pub l_gamma2: f64,
    /// ‖Â − Â₄‖²_F.
    #[serde(rename = "A_minus_A4")]
    pub a_minus_a4: f64,
    /// ‖Â − A‖²_F.
    #[serde(rename = "A_err")]
    pub a_err: f64,
    /// Steps taken.
    pub iters: usize,
}

/// Tables 3/4 row.
#[derive(Clone, Debug, Serialize)]
pub struct Row34 {
    /// ‖V − ÂC + ÂC̃‖²_F (Table 3) or ‖V − ÂC + Â²C̃‖²_F (Table 4).
    pub residual: f64,
    /// Steps taken.
    pub iters: usize,
    /// Why the run stopped.
    pub stop: StopReason,
}

/// Tables 5/6 row.
#[derive(Clone, Debug, Serialize)]
pub struct Row56 {
    /// Steps taken.
    pub iters: usize,
    /// μ(Σ_k ‖∂v̂_k/∂θ‖²_F).
    pub mean_dvhat_norm: f64,
    /// μ(L_v̂').
    #[serde(rename = "mean_L_vhat_prime")]
    pub mean_l_vhat_prime: f64,
    /// Residual of Table 3/4 at the end.
    pub residual: f64,
    /// Why the run stopped.
    pub stop: StopReason,
}

/// Everything `facecal paper linear` reports.
#[derive(Clone, Debug, Serialize)]
pub struct LinearReport {
    /// Table 1.
    pub table1: std::collections::BTreeMap<String, Row1>,
    /// Table 2.
    pub table2: std::collections::BTreeMap<String, Row2>,
    /// Table 3 (T1).
    pub table3: std::collections::BTreeMap<String, Row34>,
    /// Table 4 (T2).
    pub table4: std::collections::BTreeMap<String, Row34>,
    /// Table 5 (T1, Broyden).
    pub table5: std::collections::BTreeMap<String, Row56>,
    /// Table 6 (T2, Broyden).
    pub table6: std::collections::BTreeMap<String, Row56>,
    /// Section 3.3.
    pub singularity: serde_json::Value,
    /// Figure 4.
    pub fd_sweep: serde_json::Value,
    /// The stopping rules used.
    pub stopping_rules: serde_json::Value,
}

/// Gradient descent and its stopping rule for Tables 3-6 and the singularity.
pub fn gd_stop() -> (Method, StopRule) {
    (
        Method::Sgd(SgdOptions {
            lr: 0.02,
            ..Default::default()
        }),
        StopRule {
            max_iters: 20_000,
            grad_tol: 1e-9,
            max_x_norm: 1e3,
            ..Default::default()
        },
    )
}

fn inverse() -> LinearSolveTracker {
    LinearSolveTracker::new(LinearSolve::Inverse)
}

/// c̃ as a lookup by target: C̃ = A⁻¹(V̂ − V), columns matched to the columns of V.
fn ctilde_lookup() -> Perturbation {
    let a_inv = [-1.0, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, -1.5];
    let table: Vec<(Vec<f64>, Vec<f64>)> = (0..3)
        .map(|k| {
            let dv = linalg::sub(&col(&V_HAT, k), &col(&V, k));
            (
                col(&V, k),
                linalg::matvec(&linalg::from_row_major(3, 3, &a_inv), &dv),
            )
        })
        .collect();
    Arc::new(move |v: &[f64]| {
        table
            .iter()
            .find(|(t, _)| t.as_slice() == v)
            .map(|(_, c)| c.clone())
    })
}

fn ctilde_matrix() -> Vec<Vec<f64>> {
    let f = ctilde_lookup();
    (0..3).map(|k| f(&col(&V, k)).unwrap_or_default()).collect()
}

/// Residual of Table 3 (power 1) or Table 4 (power 2): ‖V − ÂC + Â^p C̃‖²_F, three columns.
pub fn perturbed_residual(theta: &[f64], power: u32) -> f64 {
    let a = linalg::from_row_major(3, 3, theta);
    let ct = ctilde_matrix();
    (0..3)
        .map(|k| {
            let mut t = linalg::matvec(&a, &ct[k]);
            if power == 2 {
                t = linalg::matvec(&a, &t);
            }
            let ac = linalg::matvec(&a, &col(&C, k));
            let r: Vec<f64> = (0..3).map(|i| col(&V, k)[i] - ac[i] + t[i]).collect();
            linalg::norm2(&r)
        })
        .sum()
}

fn perturbed(kind: PerturbKind) -> PerturbedTracker<LinearSolveTracker> {
    PerturbedTracker {
        base: inverse(),
        kind,
        ctilde: ctilde_lookup(),
    }
}

/// A table: row name → row.
pub type Table<R> = std::collections::BTreeMap<String, R>;

/// Tables 3/4 and 5/6 of one perturbed tracker, and its L_Δ samples.
struct PerturbedTables {
    t34: Table<Row34>,
    t56: Table<Row56>,
    sweeps: Vec<Vec<f64>>,
}

/// The γ1-only problem of Tables 3-6: the first three columns of C and V, θ_R = A.
fn gamma1_problem(tracker: &dyn Tracker) -> Problem<'_> {
    Problem {
        tracker,
        pairs: pairs(&C, &V, 3),
        theta_r: A.to_vec(),
        gammas: SINGLE_TERMS[0].1,
        rig: square_rig(3),
        dim: 3,
    }
}

/// Tables 3-6 for one perturbed tracker.
fn perturbed_tables(kind: PerturbKind) -> Result<PerturbedTables> {
    let tr = perturbed(kind);
    let power = if kind == PerturbKind::T1 { 1 } else { 2 };
    let prob = gamma1_problem(&tr);
    let (m, stop) = gd_stop();
    let mut t34 = std::collections::BTreeMap::new();
    let mut t56 = std::collections::BTreeMap::new();
    for (key, mode) in [("gamma1", DvMode::None), ("gamma1_dvhat", DvMode::Exact)] {
        let f = prob.fit(&IDENTITY, &mode, &m, &stop, 0)?;
        t34.insert(
            key.to_string(),
            Row34 {
                residual: perturbed_residual(&f.theta, power),
                iters: f.iters,
                stop: f.reason,
            },
        );
        if key == "gamma1_dvhat" {
            t56.insert(
                "autodiff".into(),
                Row56 {
                    iters: f.iters,
                    mean_dvhat_norm: f.mean_dvhat_norm,
                    mean_l_vhat_prime: f.mean_l_vhat_prime,
                    residual: perturbed_residual(&f.theta, power),
                    stop: f.reason,
                },
            );
        }
    }
    let mut sweeps = Vec::new();
    for (key, dirs) in [
        ("random_1", Directions::Random(1)),
        ("random_10", Directions::Random(10)),
        ("random_100", Directions::Random(100)),
        ("steepest_descent", Directions::SteepestDescent),
    ] {
        let f = prob.fit(&IDENTITY, &DvMode::Broyden(dirs), &m, &stop, 7)?;
        if key == "random_1" {
            sweeps = f.l_delta.clone();
        }
        t56.insert(
            key.to_string(),
            Row56 {
                iters: f.iters,
                mean_dvhat_norm: f.mean_dvhat_norm,
                mean_l_vhat_prime: f.mean_l_vhat_prime,
                residual: perturbed_residual(&f.theta, power),
                stop: f.reason,
            },
        );
    }
    Ok(PerturbedTables { t34, t56, sweeps })
}

/// Median of each column of L_Δ samples.
fn median_columns(samples: &[Vec<f64>]) -> Vec<f64> {
    let k = samples.first().map_or(0, |s| s.len());
    (0..k)
        .map(|j| {
            let mut col: Vec<f64> = samples
                .iter()
                .map(|s| s[j])
                .filter(|x| x.is_finite())
                .collect();
            col.sort_by(f64::total_cmp);
            if col.is_empty() {
                f64::NAN
            } else {
                col[col.len() / 2]
            }
        })
        .collect()
}

/// Section 3.3: γ1 descent on Eq. 18 from Â₀ = I (blows up) and from Eq. 19 (converges), and
/// the scalar case (c, v) = (1, −1) from Â₀ = 1.
pub fn singularity() -> Result<serde_json::Value> {
    let tr = inverse();
    let (m, stop) = gd_stop();
    let run = |dim: usize,
               pairs: Vec<(Vec<f64>, Vec<f64>)>,
               start: &[f64],
               truth: &[f64]|
     -> Result<serde_json::Value> {
        let prob = Problem {
            tracker: &tr,
            pairs,
            theta_r: truth.to_vec(),
            gammas: Gammas {
                g1: 1.0,
                g2: 0.0,
                g3: 0.0,
            },
            rig: square_rig(dim),
            dim,
        };
        let f = prob.fit(start, &DvMode::None, &m, &stop, 0)?;
        // The blow-up of Section 3.3 is slow under gradient descent (the gradient decays like
        // 1/‖Â‖²): detect it as "no convergence while ‖Â‖ grows more than tenfold and the
        // tracked controls shrink towards 0".
        let growth = linalg::norm_inf(&f.theta) / linalg::norm_inf(start).max(1e-300);
        let prep = tr.prepare(&prob.rig, &f.theta)?;
        let mut c_norm = 0.0f64;
        for (_, v) in &prob.pairs {
            c_norm = c_norm.max(linalg::norm_inf(
                &prep.track(&TrackRequest::new(v))?.controls,
            ));
        }
        let diverged = matches!(f.reason, StopReason::Diverged | StopReason::NotFinite)
            || (!f.reason.converged() && growth > 10.0);
        Ok(serde_json::json!({
            "diverged": diverged,
            "stop": f.reason,
            "iters": f.iters,
            "A_err": frob2_diff(&f.theta, truth),
            "theta_growth": growth,
            "max_abs_tracked_control": c_norm,
            "A_final": f.theta,
            "L_gamma1": prob.terms(&f.theta).map(|t| t[0]).unwrap_or(f64::NAN),
        }))
    };
    // Eq. 18: Â = −I, C = [[1, 1], [2, 1]], V = ÂC; columns are the pairs.
    let c18 = [[1.0, 2.0], [1.0, 1.0]];
    let p18: Vec<(Vec<f64>, Vec<f64>)> = c18
        .iter()
        .map(|c| (c.to_vec(), c.iter().map(|x| -x).collect()))
        .collect();
    let truth = [-1.0, 0.0, 0.0, -1.0];
    Ok(serde_json::json!({
        "scalar_start_one": run(1, vec![(vec![1.0], vec![-1.0])], &[1.0], &[-1.0])?,
        "start_identity": run(2, p18.clone(), &[1.0, 0.0, 0.0, 1.0], &truth)?,
        "start_eq19": run(2, p18, &[1.0, 1.0, 0.0, 1.0], &truth)?,
    }))
}

/// Runs every experiment of Section 3.
pub fn run_all() -> Result<LinearReport> {
    let tr = inverse();
    let (lm, lstop) = gd_stop();
    // Table 1: all four columns, unperturbed V, from Â₀ = I.
    let mut table1 = std::collections::BTreeMap::new();
    let p1 = |g: Gammas| Problem {
        tracker: &tr,
        pairs: pairs(&C, &V, 4),
        theta_r: A.to_vec(),
        gammas: g,
        rig: square_rig(3),
        dim: 3,
    };
    let all = Gammas {
        g1: 1.0,
        g2: 1.0,
        g3: 1.0,
    };
    let direct = direct_fit(&V, &C, 4);
    let row1 = |theta: &[f64], iters| -> Result<Row1> {
        Ok(Row1 {
            l_d: l_d(theta, &C, &V, 4),
            l_gammas: p1(all).terms(theta)?.iter().sum(),
            a_err: frob2_diff(theta, &A),
            iters,
        })
    };
    table1.insert("direct".into(), row1(&direct, 0)?);
    for (key, g) in SINGLE_TERMS {
        let f = p1(g).fit(&IDENTITY, &DvMode::None, &lm, &lstop, 0)?;
        table1.insert(key.into(), row1(&f.theta, f.iters)?);
    }
    // Table 2: perturbed V̂, all four columns, from Â₀ = I; Â₄ = the direct least-squares fit.
    let a4 = direct_fit(&V_HAT, &C, 4);
    let p2 = |g: Gammas| Problem {
        tracker: &tr,
        pairs: pairs(&C, &V_HAT, 4),
        theta_r: A.to_vec(),
        gammas: g,
        rig: square_rig(3),
        dim: 3,
    };
    let row2 = |theta: &[f64], iters| -> Result<Row2> {
        let t = p2(all).terms(theta)?;
        Ok(Row2 {
            l_d: l_d(theta, &C, &V_HAT, 4),
            l_gamma1: t[0],
            l_gamma2: t[1],
            a_minus_a4: frob2_diff(theta, &a4),
            a_err: frob2_diff(theta, &A),
            iters,
        })
    };
    let mut table2 = std::collections::BTreeMap::new();
    table2.insert("direct".into(), row2(&a4, 0)?);
    for (key, g) in SINGLE_TERMS {
        let f = p2(g).fit(&IDENTITY, &DvMode::None, &lm, &lstop, 0)?;
        table2.insert(key.into(), row2(&f.theta, f.iters)?);
    }
    let PerturbedTables {
        t34: table3,
        t56: table5,
        sweeps: sweep1,
    } = perturbed_tables(PerturbKind::T1)?;
    let PerturbedTables {
        t34: table4,
        t56: table6,
        sweeps: sweep2,
    } = perturbed_tables(PerturbKind::T2)?;
    let steps = broyden::default_steps();
    Ok(LinearReport {
        table1,
        table2,
        table3,
        table4,
        table5,
        table6,
        singularity: singularity()?,
        fd_sweep: serde_json::json!({
            "s": steps,
            "L_delta": median_columns(&sweep2),
            "L_delta_t1": median_columns(&sweep1),
            "samples_t1": sweep1.len(),
            "samples_t2": sweep2.len(),
            "statistic": "median over every finite-difference sub-iteration of the random_1 runs",
        }),
        stopping_rules: serde_json::json!({
            "all_tables": "gradient descent lr = 0.02, stop when max|grad used| <= 1e-9 or after 20000 steps, diverged when max|theta| > 1e3; start A = I",
        }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn steepest_descent_smoke() {
        let tr = perturbed(PerturbKind::T1);
        let prob = gamma1_problem(&tr);
        let (m, mut stop) = gd_stop();
        stop.max_iters = 30;
        let f = prob.fit(
            &IDENTITY,
            &DvMode::Broyden(Directions::SteepestDescent),
            &m,
            &stop,
            7,
        );
        assert!(f.is_ok(), "{f:?}");
    }
}
