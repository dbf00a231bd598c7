//! The perturbed trackers of Section 3.5 around any base tracker T:
//! T1(v; θ) = T(v; θ) + c̃(v) (Eq. 23) and T2(v; θ) = T(v; θ) + Â(θ) c̃(v) (Eq. 28), where c̃
//! models a tracker that (intentionally) does not invert the rig exactly.

use super::{Differentiability, PreparedTracker, TrackRequest, TrackResult, Tracker};
use crate::error::{Error, Result};
use crate::linalg;
use crate::rig::{ParamSubset, Rig, RigExt};
use std::sync::Arc;

/// The perturbation c̃ as a function of the target (None = no perturbation for that target).
pub type Perturbation = Arc<dyn Fn(&[f64]) -> Option<Vec<f64>> + Send + Sync>;

/// Which perturbed tracker.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PerturbKind {
    /// T1 = T + c̃ (Eq. 23).
    T1,
    /// T2 = T + Â c̃ (Eq. 28); needs a square rig (M = n).
    T2,
}

/// A perturbed tracker around `base`.
pub struct PerturbedTracker<T: Tracker> {
    /// The tracker being perturbed.
    pub base: T,
    /// T1 or T2.
    pub kind: PerturbKind,
    /// c̃(v).
    pub ctilde: Perturbation,
}

struct Prepared<'a> {
    base: Box<dyn PreparedTracker + 'a>,
    kind: PerturbKind,
    ctilde: &'a Perturbation,
}

impl<T: Tracker> Tracker for PerturbedTracker<T> {
    fn name(&self) -> String {
        format!("{:?}({})", self.kind, self.base.name())
    }
    fn differentiability(&self) -> Differentiability {
        self.base.differentiability()
    }
    fn prepare<'a>(
        &'a self,
        rig: &'a dyn Rig,
        theta: &'a [f64],
    ) -> Result<Box<dyn PreparedTracker + 'a>> {
        if self.kind == PerturbKind::T2 && rig.n_outputs() != rig.n_controls() {
            return Err(Error::invalid(
                "T2 (Eq. 28) needs a square rig: as many outputs as controls",
            ));
        }
        Ok(Box::new(Prepared {
            base: self.base.prepare(rig, theta)?,
            kind: self.kind,
            ctilde: &self.ctilde,
        }))
    }
}

impl Prepared<'_> {
    fn ctilde(&self, target: &[f64]) -> Vec<f64> {
        (self.ctilde)(target).unwrap_or_else(|| vec![0.0; self.rig().n_controls()])
    }
    /// The added term: c̃ (T1) or Â c̃ = R(c̃) − R(0) (T2).
    fn offset(&self, ct: &[f64]) -> Vec<f64> {
        match self.kind {
            PerturbKind::T1 => ct.to_vec(),
            PerturbKind::T2 => {
                let (rig, th) = (self.rig(), self.theta());
                linalg::sub(&rig.eval(ct, th), &rig.rest(th))
            }
        }
    }
}

impl PreparedTracker for Prepared<'_> {
    fn rig(&self) -> &dyn Rig {
        self.base.rig()
    }
    fn theta(&self) -> &[f64] {
        self.base.theta()
    }
    fn track(&self, req: &TrackRequest) -> Result<TrackResult> {
        super::no_prior("perturbed", req)?;
        let mut r = self.base.track(req)?;
        let off = self.offset(&self.ctilde(req.target));
        linalg::axpy(1.0, &off, &mut r.controls);
        let (res, _) = super::residual(self.rig(), &r.controls, self.theta(), req.target);
        r.residual = res;
        Ok(r)
    }
    fn tracker_vjp(
        &self,
        req: &TrackRequest,
        result: &TrackResult,
        w: &[f64],
        subset: Option<&ParamSubset>,
    ) -> Option<Result<Vec<f64>>> {
        let ct = self.ctilde(req.target);
        let mut base_result = result.clone();
        linalg::axpy(-1.0, &self.offset(&ct), &mut base_result.controls);
        let base = self.base.tracker_vjp(req, &base_result, w, subset)?;
        Some(base.map(|mut t| {
            if self.kind == PerturbKind::T2 {
                // ∂(Â c̃)/∂θ: the rig's own θ-derivative at c = c̃ (minus its rest part).
                let (rig, th) = (self.rig(), self.theta());
                let a = rig.vjp_theta(&ct, th, w, subset);
                let b = rig.vjp_theta(&vec![0.0; ct.len()], th, w, subset);
                for i in 0..t.len() {
                    t[i] += a[i] - b[i];
                }
            }
            t
        }))
    }
}
