//! The paper's open-source tracker (Section 5.5): L-BFGS (tolerance_grad 1e-8, 50 iterations)
//! on the mean squared per-vertex error + 1e-4·L1 on the controls, unconstrained.
//!
//! It is *inexact* on purpose: 50 iterations and a non-smooth L1 leave it short of the optimum,
//! which is what the exact-inverse assumption and Broyden estimates of ∂v̂/∂θ are for. The L1
//! kinks mean the gradient tolerance is rarely met: a run that stops at its iteration cap or
//! at a failed line search with a finite objective below its start is an answer
//! ([`crate::optim::OptResult::usable`]); only a non-finite objective or no progress is a
//! failure. The objective is minimised divided by its starting value, so the first step and
//! the tolerance do not depend on the rig's units.

use super::{check_target, Differentiability, PreparedTracker, TrackRequest, TrackResult, Tracker};
use crate::error::Result;
use crate::linalg;
use crate::optim::qp::VarState;
use crate::optim::{self, lbfgs::LbfgsOptions, Method, NoObserver, StopRule};
use crate::rig::units::Length;
use crate::rig::{Rig, RigExt};

/// Options of the L-BFGS tracker (defaults: Section 5.5).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LbfgsTrackerOptions {
    /// L1 weight at length scale 1 (a rig in cm; default 1e-4); a rig of length scale s
    /// ([`crate::rig::units`]) is tracked with l1·s².
    pub l1: f64,
    /// Iterations (default 50).
    pub max_iters: usize,
    /// Gradient tolerance, max-abs, on the objective divided by its value at the start
    /// (default 1e-8).
    pub grad_tol: f64,
    /// Clamp the answer into the control bounds (default false, as the paper's tracker).
    pub clamp: bool,
}

impl Default for LbfgsTrackerOptions {
    fn default() -> Self {
        LbfgsTrackerOptions {
            l1: 1e-4,
            max_iters: 50,
            grad_tol: 1e-8,
            clamp: false,
        }
    }
}

/// The L-BFGS tracker.
#[derive(Clone, Debug, Default)]
pub struct LbfgsTracker {
    /// Options.
    pub opts: LbfgsTrackerOptions,
}

struct Prepared<'a> {
    rig: &'a dyn Rig,
    theta: &'a [f64],
    opts: &'a LbfgsTrackerOptions,
    /// The L1 weight on this rig: `opts.l1`·s² ([`crate::rig::units`]).
    l1: f64,
}

impl Tracker for LbfgsTracker {
    fn name(&self) -> String {
        "lbfgs".into()
    }
    fn differentiability(&self) -> Differentiability {
        Differentiability::Inexact
    }
    fn supports_prior(&self) -> bool {
        true
    }
    fn prepare<'a>(
        &'a self,
        rig: &'a dyn Rig,
        theta: &'a [f64],
    ) -> Result<Box<dyn PreparedTracker + 'a>> {
        Ok(Box::new(Prepared {
            rig,
            theta,
            opts: &self.opts,
            l1: Length {
                scale: rig.length_scale(),
            }
            .apply(self.opts.l1, 2),
        }))
    }
}

impl PreparedTracker for Prepared<'_> {
    fn rig(&self) -> &dyn Rig {
        self.rig
    }
    fn theta(&self) -> &[f64] {
        self.theta
    }
    fn track(&self, req: &TrackRequest) -> Result<TrackResult> {
        check_target(self.rig, req.target)?;
        super::check_prior(self.rig, req.prior.as_ref())?;
        let n = self.rig.n_controls();
        let free: Vec<usize> = (0..n).filter(|&i| req.free.is_none_or(|f| f[i])).collect();
        let inv_n = 1.0 / self.rig.n_points() as f64;
        let l1 = self.l1;
        let expand = |z: &[f64]| -> Vec<f64> {
            let mut c = vec![0.0; n];
            for (k, &i) in free.iter().enumerate() {
                c[i] = z[k];
            }
            c
        };
        let obj = |z: &[f64], g: &mut [f64]| -> Result<f64> {
            let c = expand(z);
            let r = linalg::sub(&self.rig.eval(&c, self.theta), req.target);
            let jr = self.rig.vjp_c(&c, self.theta, &r);
            for (k, &i) in free.iter().enumerate() {
                g[k] = 2.0 * inv_n * jr[i] + l1 * z[k].signum() * (z[k] != 0.0) as i32 as f64;
                if let Some(p) = &req.prior {
                    g[k] += 2.0 * p.weight * (c[i] - p.controls[i]);
                }
            }
            Ok(inv_n * linalg::norm2(&r)
                + l1 * z.iter().map(|v| v.abs()).sum::<f64>()
                + req.prior.map_or(0.0, |p| p.value(&c)))
        };
        let z0: Vec<f64> = free
            .iter()
            .map(|&i| req.warm.map_or(0.0, |w| w[i]))
            .collect();
        let stop = StopRule {
            max_iters: self.opts.max_iters,
            grad_tol: self.opts.grad_tol,
            ..Default::default()
        };
        // The objective divided by its value at the start: the same minimiser, but L-BFGS's
        // first step (min(1, 1/‖∇f‖₁)) and `grad_tol` no longer depend on the rig's units and
        // size (a rig a tenth the size has an objective a hundred times smaller, and its first
        // line search could find no decrease).
        let mut g0 = vec![0.0; z0.len()];
        let f0 = obj(&z0, &mut g0)?;
        let scale = if f0.is_finite() && f0 > 0.0 {
            1.0 / f0
        } else {
            1.0
        };
        let mut scaled = |z: &[f64], g: &mut [f64]| -> Result<f64> {
            let f = obj(z, g)?;
            g.iter_mut().for_each(|v| *v *= scale);
            Ok(f * scale)
        };
        let r = optim::minimize(
            &mut scaled,
            &z0,
            &Method::Lbfgs(LbfgsOptions::default()),
            &stop,
            &mut NoObserver,
        )?;
        // The minimum-norm subgradient at the answer (of the scaled objective): a control at 0
        // whose data gradient is within the L1 weight is stationary there.
        let mut g = vec![0.0; z0.len()];
        scaled(&r.best_x, &mut g)?;
        let kkt = r
            .best_x
            .iter()
            .zip(&g)
            .map(|(&z, &gi)| {
                if z == 0.0 {
                    (gi.abs() - l1 * scale).max(0.0)
                } else {
                    gi.abs()
                }
            })
            .fold(0.0, f64::max);
        let mut c = expand(&r.best_x);
        if self.opts.clamp {
            for (ci, b) in c.iter_mut().zip(self.rig.bounds()) {
                *ci = ci.clamp(b.0, b.1);
            }
        }
        let (res, _) = super::residual(self.rig, &c, self.theta, req.target);
        Ok(TrackResult {
            objective: res
                + l1 * c.iter().map(|v| v.abs()).sum::<f64>()
                + req.prior.map_or(0.0, |p| p.value(&c)),
            controls: c,
            // Inexact by design: its iteration cap with a decreased objective is its answer.
            converged: r.usable() || kkt <= self.opts.grad_tol,
            iterations: r.iterations,
            residual: res,
            kkt,
            state: (0..n)
                .map(|i| {
                    if req.free.is_none_or(|f| f[i]) {
                        VarState::Free
                    } else {
                        VarState::Zero
                    }
                })
                .collect(),
        })
    }
}
