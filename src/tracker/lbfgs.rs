//! The paper's open-source tracker (Section 5.5): L-BFGS (tolerance_grad 1e-8, 50 iterations)
//! on the mean squared per-vertex error + 1e-4·L1 on the controls, unconstrained.
//!
//! It is *inexact* on purpose: 50 iterations and a non-smooth L1 leave it short of the optimum,
//! which is what the exact-inverse assumption and Broyden estimates of ∂v̂/∂θ are for.

use super::{check_target, Differentiability, PreparedTracker, TrackRequest, TrackResult, Tracker};
use crate::error::Result;
use crate::linalg;
use crate::optim::qp::VarState;
use crate::optim::{self, lbfgs::LbfgsOptions, Method, NoObserver, StopRule};
use crate::rig::Rig;

/// Options of the L-BFGS tracker (defaults: Section 5.5).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LbfgsTrackerOptions {
    /// L1 weight (default 1e-4).
    pub l1: f64,
    /// Iterations (default 50).
    pub max_iters: usize,
    /// Gradient tolerance, max-abs (default 1e-8).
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
        let l1 = self.opts.l1;
        let expand = |z: &[f64]| -> Vec<f64> {
            let mut c = vec![0.0; n];
            for (k, &i) in free.iter().enumerate() {
                c[i] = z[k];
            }
            c
        };
        let mut obj = |z: &[f64], g: &mut [f64]| -> Result<f64> {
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
        let r = optim::minimize(
            &mut obj,
            &z0,
            &Method::Lbfgs(LbfgsOptions::default()),
            &stop,
            &mut NoObserver,
        )?;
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
            converged: r.reason.converged(),
            iterations: r.iterations,
            residual: res,
            kkt: f64::NAN,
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
