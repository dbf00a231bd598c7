//! Implicit differentiation through a tracker: ∂ℓ/∂c at the tracked controls → ∂ℓ/∂θ_T.
//!
//! Differentiating v̂ = R(T(v; θ); θ) gives (Eq. 7/8, 36b)
//!
//!   (∂R/∂c) ∂T/∂θ = −∂R/∂θ + ∂v̂/∂θ,
//!
//! solved with the pseudo-inverse of the normal equations. In adjoint form, never forming an
//! M×P matrix:
//!
//!   λ = J_c (J_cᵀJ_c + μI)⁺ ∂ℓ/∂c,     ∂ℓ/∂θ = −(∂R/∂θ)ᵀλ + (∂v̂/∂θ)ᵀλ,
//!
//! where J_c keeps only the controls that move: not at a bound or held at zero by the L1 term,
//! and, for the filtered tracker T_H, inside H (Section 5.2: "using the normal equations on
//! ∂R/∂c·H"). The source of (∂v̂/∂θ)ᵀλ is a [`Dvhat`]: none (the exact-inverse assumption),
//! exact (differentiable trackers), or a Broyden estimate ([`broyden`], Eq. 1-4), the one
//! choice of fine-tuning and `paper linear`.

pub mod broyden;

use crate::error::{Error, Result};
use crate::linalg;
use crate::rig::{ParamSubset, Rig, RigExt};
use crate::tracker::{PreparedTracker, TrackRequest, TrackResult};

/// Where ∂v̂/∂θ (the last term of Eq. 36b) comes from: the one choice of fine-tuning
/// ([`crate::finetune::FinetuneOptions::dvhat`]) and of `paper linear`'s fits. Written as
/// `exact-inverse`, `exact`, `broyden` (steepest-descent directions) or `broyden-random-K`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Dvhat {
    /// ∂v̂/∂θ = 0: assume the tracker inverts the rig exactly (v̂ = v).
    None,
    /// The tracker's own exact derivative (trackers with [`crate::tracker::Differentiability::Exact`]).
    Exact,
    /// Low-rank Broyden estimates (Eq. 3, [`broyden::Estimator`]) updated along these
    /// directions, in the coordinates of the parameter subset differentiated.
    Broyden(broyden::Directions),
}

impl std::fmt::Display for Dvhat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Dvhat::None => f.write_str("exact-inverse"),
            Dvhat::Exact => f.write_str("exact"),
            Dvhat::Broyden(broyden::Directions::SteepestDescent) => f.write_str("broyden"),
            Dvhat::Broyden(broyden::Directions::Random(k)) => write!(f, "broyden-random-{k}"),
        }
    }
}

impl std::str::FromStr for Dvhat {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        let random = s
            .strip_prefix("broyden-random-")
            .and_then(|k| k.parse::<usize>().ok());
        Ok(match (s, random) {
            ("exact-inverse", _) => Dvhat::None,
            ("exact", _) => Dvhat::Exact,
            ("broyden", _) => Dvhat::Broyden(broyden::Directions::SteepestDescent),
            (_, Some(k)) => Dvhat::Broyden(broyden::Directions::Random(k)),
            _ => {
                return Err(Error::invalid(format!(
                    "`{s}` is not one of exact, exact-inverse, broyden"
                )))
            }
        })
    }
}

impl serde::Serialize for Dvhat {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for Dvhat {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Options of [`implicit_gradient`].
#[derive(Clone, Debug)]
pub struct ImplicitOptions {
    /// Levenberg-Marquardt regularisation μ of the normal equations (default 0).
    pub mu: f64,
    /// Relative eigenvalue cutoff of the pseudo-inverse (default 1e-12).
    pub rcond: f64,
}

impl Default for ImplicitOptions {
    fn default() -> Self {
        ImplicitOptions {
            mu: 0.0,
            rcond: 1e-12,
        }
    }
}

/// The adjoint vector λ = J_F (J_FᵀJ_F + μI)⁺ g_F of Eq. 36b (length M); F = moving controls.
/// Only the columns of J in F are formed.
pub fn adjoint(
    rig: &dyn Rig,
    c: &[f64],
    theta: &[f64],
    g: &[f64],
    moving: &[bool],
    opts: &ImplicitOptions,
) -> Vec<f64> {
    let free: Vec<usize> = (0..g.len()).filter(|&i| moving[i]).collect();
    let nf = free.len();
    if nf == 0 {
        return vec![0.0; rig.n_outputs()];
    }
    let jf = rig.jacobian_c_cols(c, theta, &free);
    let mut gram = linalg::gram(&jf);
    for a in 0..nf {
        gram[(a, a)] += opts.mu;
    }
    let gf: Vec<f64> = free.iter().map(|&i| g[i]).collect();
    let (y, _) = linalg::sym_pinv_solve(&gram, &gf, opts.rcond);
    linalg::matvec(&jf, &y)
}

/// ∂ℓ/∂θ (Eq. 36b, adjoint form) for the tracked `result` of `req`, given ∂ℓ/∂c = `dl_dc`.
///
/// `keep` is the filter H of T_H (None = the full tracker): outside it the output is zeroed, so
/// ∂ℓ/∂c is masked and those controls leave the normal equations. With [`Dvhat::Exact`] the
/// result is the exact derivative (∂T_H/∂θ)ᵀ∂ℓ/∂c from the tracker's own adjoint — the limit
/// of Eq. 36b with the true ∂v̂/∂θ. With [`Dvhat::Broyden`] ∂v̂/∂θ is the current `estimate`
/// (None: the zero estimate); the other sources ignore it. Restricted to `subset` (packed)
/// when given.
pub fn implicit_gradient(
    tracker: &dyn PreparedTracker,
    req: &TrackRequest,
    result: &TrackResult,
    dl_dc: &[f64],
    keep: Option<&[bool]>,
    dvhat: &Dvhat,
    estimate: Option<&broyden::LowRank>,
    subset: Option<&ParamSubset>,
    opts: &ImplicitOptions,
) -> Result<Vec<f64>> {
    if subset.is_some_and(|s| s.is_empty()) {
        // Nothing asked for (e.g. a stage-4 expression that does not activate the trained
        // control): skip the adjoint solve and its M-sized products.
        return Ok(Vec::new());
    }
    let (rig, theta, c) = (tracker.rig(), tracker.theta(), &result.controls);
    let (g, moving) = filtered(result, dl_dc, keep);
    if let Dvhat::Exact = dvhat {
        return tracker.tracker_vjp(req, result, &g, subset).unwrap_or_else(|| {
            Err(Error::invalid(
                "this tracker has no exact derivative: use the exact-inverse assumption or a Broyden estimate",
            ))
        });
    }
    let lambda = adjoint(rig, c, theta, &g, &moving, opts);
    let mut grad = rig.vjp_theta(c, theta, &lambda, subset);
    grad.iter_mut().for_each(|v| *v = -*v);
    if let (Dvhat::Broyden(_), Some(b)) = (dvhat, estimate) {
        if b.rank() > 0 && b.w[0].len() != grad.len() {
            return Err(Error::shape(
                "Broyden estimate of ∂v̂/∂θ (parameters)",
                grad.len(),
                b.w[0].len(),
            ));
        }
        let corr = b.vjp_len(&lambda, grad.len());
        linalg::axpy(1.0, &corr, &mut grad);
    }
    Ok(grad)
}

/// ∂ℓ/∂c and the moving controls under the filter H (`keep`): outside it both are off.
fn filtered(result: &TrackResult, dl_dc: &[f64], keep: Option<&[bool]>) -> (Vec<f64>, Vec<bool>) {
    let mut moving = result.moving();
    let mut g = dl_dc.to_vec();
    if let Some(k) = keep {
        for i in 0..g.len() {
            if !k[i] {
                g[i] = 0.0;
                moving[i] = false;
            }
        }
    }
    (g, moving)
}

/// The exact branch of [`implicit_gradient`] before its θ-product: the tracker's
/// [`Adjoint`](crate::tracker::Adjoint) for the filtered ∂ℓ/∂c, so that
/// (∂T_H/∂θ)ᵀ∂ℓ/∂c = −vjp_theta_pair(c, θ, Jy, y, r). Callers that sum many expressions form
/// all the θ-products together ([`crate::rig::RigExt::vjp_theta_pair_sum`]). None when the
/// tracker's derivative is not a stationarity adjoint.
pub fn implicit_adjoint(
    tracker: &dyn PreparedTracker,
    req: &TrackRequest,
    result: &TrackResult,
    dl_dc: &[f64],
    keep: Option<&[bool]>,
) -> Option<Result<crate::tracker::Adjoint>> {
    let (g, _) = filtered(result, dl_dc, keep);
    tracker.tracker_adjoint(req, result, &g)
}

/// Eq. 36b with an explicit (∂v̂/∂θ)ᵀλ: −(∂R/∂θ)ᵀλ + (∂v̂/∂θ)ᵀλ, using the tracker's exact
/// [`PreparedTracker::dvhat_vjp`]. Algebraically equal to the exact branch of
/// [`implicit_gradient`] when J_FᵀJ_F is invertible; kept to test exactly that identity.
pub fn eq36b_with_exact_dvhat(
    tracker: &dyn PreparedTracker,
    req: &TrackRequest,
    result: &TrackResult,
    dl_dc: &[f64],
    subset: Option<&ParamSubset>,
    opts: &ImplicitOptions,
) -> Result<Vec<f64>> {
    let (rig, theta, c) = (tracker.rig(), tracker.theta(), &result.controls);
    let lambda = adjoint(rig, c, theta, dl_dc, &result.moving(), opts);
    let mut grad = rig.vjp_theta(c, theta, &lambda, subset);
    grad.iter_mut().for_each(|v| *v = -*v);
    let dv = tracker
        .dvhat_vjp(req, result, &lambda, subset)
        .ok_or_else(|| Error::invalid("this tracker has no exact ∂v̂/∂θ"))??;
    linalg::axpy(1.0, &dv, &mut grad);
    Ok(grad)
}

#[cfg(test)]
mod tests;
