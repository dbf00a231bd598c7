//! Mistakes in the Simon-Says captures, of every kind, found from the captures themselves
//! (Section 4.1, Eq. 32).
//!
//! A performer asked for controls c_k sometimes moves other controls too: a stray of the
//! same region, the other side of a one-sided expression, a small stray anywhere. Calibrated
//! on (c_k, v_k), the asked-for shapes learn that motion, and the tracker then reads the
//! stray control's motion as theirs on every frame (a both-eyes gaze with a blink learnt into
//! the gaze shapes). What a performer's own version of a shape may differ by (its scale,
//! shares of other shapes) lives on the points that shape moves; a stray also moves the face
//! elsewhere. So each capture is tested twice, against the rig at θ (the fitted rig: the
//! template's shapes on the captured neutral):
//!
//! 1. The capture's residual v_k − R(c_k) is explained by every control (the asked-for ones
//!    free to be up to twice as strong or gone, the others bounded and L1-penalised): the
//!    candidates t_m > [`MIN_VALUE`].
//! 2. **Outside the asked-for shapes**: on the points no asked-for control moves (the
//!    complement of their [`crate::expressions::Regions::moved`] sets) the candidates are
//!    fitted again, alone with the asked-for controls' tails; a candidate whose value there
//!    exceeds [`MIN_VALUE`] at [`OUTSIDE_Z`] standard errors of the capture noise moved the
//!    face where the expression does not: a mistake, of that value.
//! 3. **Too large to be the performer's own shape**: a candidate whose motion on the
//!    asked-for shapes' points exceeds [`SIZE_RATIO`] of the asked-for motion there (a share
//!    no performer's version of a shape has) is a mistake too, of its value from step 1.
//!
//! The mistakes found become c⁺ = c + (I − H(c)) t (Eq. 32): calibration fits the capture with
//! them, so their motion goes to their own shapes, not into the asked-for ones. An
//! expression overdone or underdone as a whole cannot be told from a performer whose shape is
//! that much stronger or weaker from one capture; [`super::robust`] bounds what it can do.

use crate::error::Result;
use crate::expressions::ResolvedSet;
use crate::linalg;
use crate::optim::qp::{self, QpOptions};
use crate::rig::{Rig, RigExt};
use faer::Mat;
use rayon::prelude::*;
use serde::Serialize;

/// The default smallest value of a mistake ([`crate::calibrate::CalibrateOptions::spurious_threshold`]):
/// candidates below it are not tested, and a mistake below it is not added.
pub const MIN_VALUE: f64 = 0.05;
/// Standard errors (of the capture noise) a candidate's value outside the asked-for shapes
/// must reach.
pub const OUTSIDE_Z: f64 = 6.0;
/// The smallest mistake of a control of the same face region as an asked-for one
/// ([`crate::expressions::region_of_control`]): within a region, muscles move together, and a
/// small co-activation that a performer makes every time is their shape, which calibration
/// must learn; a larger one is a mistake.
pub const SAME_REGION_MIN: f64 = 0.1;
/// A candidate whose motion on the asked-for shapes' points exceeds this share of the
/// asked-for motion (in norm) is a mistake.
pub const SIZE_RATIO: f64 = 0.3;

/// Why a control was added to a capture's c⁺.
#[derive(Clone, Debug, Serialize, PartialEq)]
#[serde(rename_all = "snake_case", tag = "test")]
pub enum Evidence {
    /// It moves the points the asked-for controls do not, `z` standard errors above 0.
    Outside {
        /// Its value over its standard error there.
        z: f64,
    },
    /// Its motion on the asked-for controls' points is `ratio` of theirs.
    Size {
        /// ‖t S_m‖ / ‖S_asked‖ on those points.
        ratio: f64,
    },
}

/// A control a capture moved that its expression did not ask for.
#[derive(Clone, Debug, Serialize)]
pub struct Stray {
    /// Control index.
    pub control: usize,
    /// Control name.
    pub name: String,
    /// Its value in the capture.
    pub value: f64,
    /// The smallest value it counts at ([`SAME_REGION_MIN`] in an asked-for control's region).
    pub min_value: f64,
    /// Why it counts.
    pub evidence: Evidence,
}

/// What one capture showed.
#[derive(Clone, Debug, Serialize)]
pub struct CaptureCheck {
    /// The mistakes found.
    pub strays: Vec<Stray>,
    /// The asked-for controls' strength in the capture against the rig's shapes (the
    /// performer's shape or an over/underdone expression: one capture cannot tell which),
    /// (name, tracked value / asked value).
    pub strength: Vec<(String, f64)>,
    /// c⁺ of Eq. 32: the asked-for controls and the mistakes.
    #[serde(skip)]
    pub c_plus: Vec<f64>,
}

/// The linear model of one capture: R(c_k) and ∂R/∂c at c_k.
struct Linearised {
    model: Vec<f64>,
    jac: std::sync::Arc<Mat<f64>>,
    gram: std::sync::Arc<Mat<f64>>,
}

/// Checks each of the `aligned` captures of `set` for mistakes against the rig at `theta`
/// (see the module docs); `sigma` is the capture noise per coordinate, `l1` the candidates'
/// L1 weight (the tracker's, per mean squared point error). One [`CaptureCheck`] per
/// expression, in order.
pub fn check_captures(
    rig: &dyn Rig,
    theta: &[f64],
    set: &ResolvedSet,
    aligned: &[Vec<f64>],
    sigma: f64,
    l1: f64,
    min_value: f64,
) -> Result<Vec<CaptureCheck>> {
    let n = rig.n_controls();
    let np = rig.n_points();
    let dim = (rig.n_outputs() / np.max(1)).max(1);
    // Affine rigs share one Jacobian and Gram matrix.
    let shared = rig.is_affine_in_c().then(|| {
        let zero = vec![0.0; n];
        let jac = rig.jacobian_c(&zero, theta);
        let gram = linalg::gram(&jac);
        (std::sync::Arc::new(jac), std::sync::Arc::new(gram))
    });
    set.expressions
        .par_iter()
        .zip(aligned)
        .map(|(e, v)| {
            let asked: Vec<usize> = (0..n).filter(|&j| e.controls[j] != 0.0).collect();
            if asked.is_empty() {
                return Ok(CaptureCheck {
                    strays: Vec::new(),
                    strength: Vec::new(),
                    c_plus: e.controls.clone(),
                });
            }
            let lin = match &shared {
                Some((j, g)) => Linearised {
                    model: rig.eval(&e.controls, theta),
                    jac: j.clone(),
                    gram: g.clone(),
                },
                None => {
                    let jac = rig.jacobian_c(&e.controls, theta);
                    let gram = linalg::gram(&jac);
                    Linearised {
                        model: rig.eval(&e.controls, theta),
                        jac: std::sync::Arc::new(jac),
                        gram: std::sync::Arc::new(gram),
                    }
                }
            };
            let t = Thresholds {
                sigma,
                l1,
                min_value,
            };
            Ok(check_one(rig, set, e, v, &lin, &asked, &t, dim))
        })
        .collect()
}

/// The check's settings: the capture noise, the candidates' L1 weight, the smallest mistake.
struct Thresholds {
    sigma: f64,
    l1: f64,
    min_value: f64,
}

#[allow(clippy::too_many_arguments)]
fn check_one(
    rig: &dyn Rig,
    set: &ResolvedSet,
    e: &crate::expressions::ResolvedExpression,
    v: &[f64],
    lin: &Linearised,
    asked: &[usize],
    th: &Thresholds,
    dim: usize,
) -> CaptureCheck {
    let (sigma, l1, min_value) = (th.sigma, th.l1, th.min_value);
    let n = rig.n_controls();
    let np = rig.n_points();
    let names = rig.control_names();
    let bounds = rig.bounds();
    let r = linalg::sub(v, &lin.model);
    let jac = &*lin.jac;
    // 1. Every control explains the residual: δ_j ∈ [−c_j, c_j] for the asked-for ones,
    // the others within their bounds with an L1 weight (λ per mean squared point error, so
    // np·λ on the sum).
    let b = linalg::matvec_t(jac, &r);
    let lambda = l1 * np as f64;
    let mut q: Vec<f64> = b.iter().map(|x| -x).collect();
    let (mut lo, mut hi) = (vec![0.0; n], vec![0.0; n]);
    for j in 0..n {
        let c = e.controls[j];
        if c != 0.0 {
            lo[j] = -c.abs();
            hi[j] = c.abs();
        } else if e.keep_zero[j] {
            (lo[j], hi[j]) = (0.0, 0.0);
        } else {
            let (l, h) = bounds[j];
            lo[j] = l.max(-1e3);
            hi[j] = h.min(1e3);
            if lo[j] >= 0.0 {
                q[j] += lambda;
            }
        }
    }
    let x0 = vec![0.0; n];
    let full = qp::solve(&lin.gram, &q, 0.0, &lo, &hi, &x0, &QpOptions::default()).x;
    let strength = asked
        .iter()
        .map(|&j| (names[j].clone(), 1.0 + full[j] / e.controls[j]))
        .collect();
    let candidates: Vec<usize> = (0..n)
        .filter(|&m| e.controls[m] == 0.0 && full[m].abs() > min_value)
        .collect();
    let mut c_plus = e.controls.clone();
    if candidates.is_empty() {
        return CaptureCheck {
            strays: Vec::new(),
            strength,
            c_plus,
        };
    }
    // The asked-for controls' points.
    let mut own = vec![false; np];
    for &j in asked {
        for &p in &set.regions.moved[j] {
            if (p as usize) < np {
                own[p as usize] = true;
            }
        }
    }
    let own_rows: Vec<usize> = (0..np)
        .filter(|&p| own[p])
        .flat_map(|p| (0..dim).map(move |d| p * dim + d))
        .collect();
    // 2. On the other points: the candidates with the asked-for controls' tails.
    let vars: Vec<usize> = asked.iter().chain(&candidates).copied().collect();
    let k = vars.len();
    let sub = |rows: &[usize]| -> Mat<f64> {
        Mat::from_fn(rows.len(), k, |i, c| jac[(rows[i], vars[c])])
    };
    let j_own = sub(&own_rows);
    let g_own = linalg::gram(&j_own);
    let r_own: Vec<f64> = own_rows.iter().map(|&i| r[i]).collect();
    let b_own = linalg::matvec_t(&j_own, &r_own);
    let g_out = Mat::from_fn(k, k, |a, c| lin.gram[(vars[a], vars[c])] - g_own[(a, c)]);
    let q_out: Vec<f64> = (0..k).map(|a| -(b[vars[a]] - b_own[a])).collect();
    let lo_out: Vec<f64> = vars.iter().map(|&j| lo[j]).collect();
    let hi_out: Vec<f64> = vars.iter().map(|&j| hi[j]).collect();
    let outside = qp::solve(
        &g_out,
        &q_out,
        0.0,
        &lo_out,
        &hi_out,
        &vec![0.0; k],
        &QpOptions::default(),
    )
    .x;
    // Standard errors of the outside fit, σ √[(G_out)⁻¹]_mm (pseudo-inverse: a candidate
    // invisible outside has an infinite one).
    let se: Vec<f64> = {
        let gi = linalg::pinv(&g_out, 1e-10);
        (0..k)
            .map(|a| {
                let d = gi[(a, a)];
                if d > 0.0 && g_out[(a, a)] > 0.0 {
                    sigma.max(1e-300) * d.sqrt()
                } else {
                    f64::INFINITY
                }
            })
            .collect()
    };
    // 3. The asked-for motion on their points, against each candidate's there.
    let asked_motion: f64 = {
        let cols: Vec<f64> = (0..own_rows.len())
            .map(|i| {
                asked
                    .iter()
                    .enumerate()
                    .map(|(a, &j)| j_own[(i, a)] * e.controls[j])
                    .sum()
            })
            .collect();
        linalg::norm(&cols)
    };
    let regions: Vec<&str> = asked
        .iter()
        .map(|&j| crate::expressions::region_of_control(&names[j]))
        .collect();
    let mut strays = Vec::new();
    for (ci, &m) in candidates.iter().enumerate() {
        let a = asked.len() + ci;
        let t_out = outside[a];
        let z = t_out / se[a];
        let min_value = if regions.contains(&crate::expressions::region_of_control(&names[m])) {
            min_value.max(SAME_REGION_MIN)
        } else {
            min_value
        };
        if full[m].abs() <= min_value {
            continue;
        }
        let evidence = if t_out.abs() > min_value && z.abs() > OUTSIDE_Z {
            Some((full[m], Evidence::Outside { z }))
        } else {
            let motion = (0..own_rows.len())
                .map(|i| (j_own[(i, a)] * full[m]).powi(2))
                .sum::<f64>()
                .sqrt();
            let ratio = motion / asked_motion.max(1e-300);
            (ratio > SIZE_RATIO).then_some((full[m], Evidence::Size { ratio }))
        };
        if let Some((value, evidence)) = evidence {
            let value = value.clamp(lo[m], hi[m]);
            c_plus[m] = value;
            strays.push(Stray {
                control: m,
                name: names[m].clone(),
                value,
                min_value,
                evidence,
            });
        }
    }
    CaptureCheck {
        strays,
        strength,
        c_plus,
    }
}

/// The mistakes' values again, against the performer's own shape of each stray control:
/// the capture of an expression that asks for that control alone, less the neutral, on the
/// points the control moves (`neutral`: the rig's new rest). The check's values come from the
/// template's shapes, which the performer's differ from in scale and response (a stray at
/// 0.3 of a shape the performer makes 1.2 times as strong shows as 0.36). Each capture's
/// residual against the asked-for controls at `theta` (the rig [`check_captures`] used) is
/// fitted by the asked-for controls (free strength, at `theta`) and its strays (their own
/// captures; a stray without one keeps the template's shape). A stray whose value falls below
/// its [`Stray::min_value`] is dropped. Updates `checks` (values and c⁺).
pub fn refine_values(
    rig: &dyn Rig,
    theta: &[f64],
    set: &ResolvedSet,
    aligned: &[Vec<f64>],
    neutral: &[f64],
    checks: &mut [CaptureCheck],
) {
    let n = rig.n_controls();
    let np = rig.n_points();
    let dim = (rig.n_outputs() / np.max(1)).max(1);
    let zero = vec![0.0; n];
    let shared = rig.is_affine_in_c().then(|| rig.jacobian_c(&zero, theta));
    // The performer's own shape of a control: its single-control capture, where it moves.
    let own_shape = |m: usize| -> Option<Vec<f64>> {
        let (k, e) = set.expressions.iter().enumerate().find(|(_, e)| {
            e.controls[m] != 0.0 && e.controls.iter().filter(|c| **c != 0.0).count() == 1
        })?;
        let mut d = vec![0.0; rig.n_outputs()];
        for &p in &set.regions.moved[m] {
            for c in 0..dim {
                let i = p as usize * dim + c;
                d[i] = (aligned[k][i] - neutral[i]) / e.controls[m];
            }
        }
        Some(d)
    };
    let updated: Vec<Option<Vec<f64>>> = set
        .expressions
        .par_iter()
        .zip(aligned)
        .zip(checks.par_iter())
        .map(|((e, v), check)| {
            if check.strays.is_empty() {
                return None;
            }
            let asked: Vec<usize> = (0..n).filter(|&j| e.controls[j] != 0.0).collect();
            let local;
            let jac = match &shared {
                Some(j) => j,
                None => {
                    local = rig.jacobian_c(&e.controls, theta);
                    &local
                }
            };
            let shapes: Vec<Option<Vec<f64>>> =
                check.strays.iter().map(|s| own_shape(s.control)).collect();
            let r = linalg::sub(v, &rig.eval(&e.controls, theta));
            let k = asked.len() + check.strays.len();
            let cols = Mat::from_fn(r.len(), k, |i, c| {
                if c < asked.len() {
                    jac[(i, asked[c])]
                } else {
                    let t = c - asked.len();
                    match &shapes[t] {
                        Some(d) => d[i],
                        None => jac[(i, check.strays[t].control)],
                    }
                }
            });
            let g = linalg::gram(&cols);
            let q: Vec<f64> = linalg::matvec_t(&cols, &r).iter().map(|x| -x).collect();
            let bounds = rig.bounds();
            let lo: Vec<f64> = asked
                .iter()
                .map(|&j| -e.controls[j].abs())
                .chain(check.strays.iter().map(|s| bounds[s.control].0.max(-1e3)))
                .collect();
            let hi: Vec<f64> = asked
                .iter()
                .map(|&j| e.controls[j].abs())
                .chain(check.strays.iter().map(|s| bounds[s.control].1.min(1e3)))
                .collect();
            let x = qp::solve(&g, &q, 0.0, &lo, &hi, &vec![0.0; k], &QpOptions::default()).x;
            Some(x[asked.len()..].to_vec())
        })
        .collect();
    for (check, values) in checks.iter_mut().zip(updated) {
        let Some(values) = values else { continue };
        for (s, t) in check.strays.iter_mut().zip(values) {
            s.value = t;
            check.c_plus[s.control] = if t.abs() > s.min_value { t } else { 0.0 };
        }
        check.strays.retain(|s| s.value.abs() > s.min_value);
    }
}
