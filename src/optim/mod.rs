//! The optimisers, and the *only* iteration loop of facecal ([`minimize`]).
//!
//! Following argmin's split, a method ([`Method`]: SGD / gradient descent, L-BFGS) only knows
//! how to take one step; [`minimize`] owns the state, the stopping rule ([`StopRule`]), the
//! best-so-far iterate and the observers (progress bars, logs, Ctrl-C) — trackers, calibration
//! and fine-tuning all call it. Two *solvers* of the bounded tracker's per-frame subproblem
//! live beside it, not descent loops of an objective: the exact QP ([`qp`], an active-set
//! method with a finite termination) and projected Levenberg-Marquardt ([`lm`]), which solves
//! bound-constrained L1 least squares through a sequence of those QPs and stops on the KKT
//! residual of that problem (bounds and L1 kinks, which [`minimize`]'s smooth step rules
//! and gradient-norm rule do not handle).

pub mod lbfgs;
pub mod lm;
pub mod qp;

use crate::error::{Error, Result};
use crate::linalg;

/// A smooth objective f(x) and its gradient.
pub trait Objective {
    /// f(x), with ∇f(x) written into `grad`.
    fn value_grad(&mut self, x: &[f64], grad: &mut [f64]) -> Result<f64>;
}

/// Any closure `FnMut(&[f64], &mut [f64]) -> Result<f64>` is an objective.
impl<F: FnMut(&[f64], &mut [f64]) -> Result<f64>> Objective for F {
    fn value_grad(&mut self, x: &[f64], grad: &mut [f64]) -> Result<f64> {
        self(x, grad)
    }
}

/// When to stop. Every field is a separate rule; the first that fires ends the run.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StopRule {
    /// Maximum number of steps (default 100).
    pub max_iters: usize,
    /// Stop when max |∇f| ≤ this (default 1e-8, PyTorch's `tolerance_grad` semantics).
    pub grad_tol: f64,
    /// Stop when f ≤ this value (default −∞: never).
    pub value_target: f64,
    /// Stop when |f_k − f_{k−1}| ≤ this · max(1, |f_k|) (default 0: never).
    pub rel_change_tol: f64,
    /// Declare divergence when ‖x‖∞ exceeds this (default ∞).
    pub max_x_norm: f64,
}

impl Default for StopRule {
    fn default() -> Self {
        StopRule {
            max_iters: 100,
            grad_tol: 1e-8,
            value_target: f64::NEG_INFINITY,
            rel_change_tol: 0.0,
            max_x_norm: f64::INFINITY,
        }
    }
}

/// Why a run ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// The step budget was used.
    MaxIters,
    /// The gradient fell below `grad_tol`.
    GradTol,
    /// f reached `value_target`.
    ValueTarget,
    /// f stopped changing.
    ChangeTol,
    /// ‖x‖ exceeded `max_x_norm`.
    Diverged,
    /// f or ∇f became NaN/Inf (the best finite iterate is kept).
    NotFinite,
    /// The line search found no decrease.
    LineSearchFailed,
    /// An observer asked to stop (Ctrl-C, user callback).
    Interrupted,
}

impl StopReason {
    /// True for the reasons that mean "converged".
    pub fn converged(self) -> bool {
        matches!(
            self,
            StopReason::GradTol | StopReason::ValueTarget | StopReason::ChangeTol
        )
    }
}

/// Gradient descent / SGD options (the paper's outer optimiser, PyTorch `optim.SGD`).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SgdOptions {
    /// Learning rate (default 0.1, the paper's MetaHuman setting).
    pub lr: f64,
    /// Heavy-ball momentum (default 0, as in the paper).
    pub momentum: f64,
    /// Safeguard (default false): a step that raises f is undone and the learning rate halved
    /// (the paper's fixed-rate SGD is scale-dependent; this makes a too-large rate harmless).
    pub backtrack: bool,
}

impl Default for SgdOptions {
    fn default() -> Self {
        SgdOptions {
            lr: 0.1,
            momentum: 0.0,
            backtrack: false,
        }
    }
}

/// The step rule of a run.
#[derive(Clone, Debug)]
pub enum Method {
    /// x ← x − lr·(∇f + momentum buffer).
    Sgd(SgdOptions),
    /// Limited-memory BFGS with a strong-Wolfe line search.
    Lbfgs(lbfgs::LbfgsOptions),
}

/// One record per step, handed to observers.
#[derive(Clone, Debug)]
pub struct IterInfo {
    /// Step number (1-based; 0 is the starting point).
    pub iter: usize,
    /// f at the current iterate.
    pub value: f64,
    /// max |∇f|.
    pub grad_inf: f64,
    /// Best f so far.
    pub best_value: f64,
}

/// Watches a run; returning `false` stops it (reason `Interrupted`).
pub trait Observer {
    /// Called after the start and after every step.
    fn observe(&mut self, info: &IterInfo) -> bool;
}

/// The observer that watches nothing.
pub struct NoObserver;
impl Observer for NoObserver {
    fn observe(&mut self, _: &IterInfo) -> bool {
        true
    }
}

impl<F: FnMut(&IterInfo) -> bool> Observer for F {
    fn observe(&mut self, info: &IterInfo) -> bool {
        self(info)
    }
}

/// The outcome of [`minimize`].
#[derive(Clone, Debug)]
pub struct OptResult {
    /// The best iterate seen (lowest f).
    pub best_x: Vec<f64>,
    /// f at `best_x`.
    pub best_value: f64,
    /// The last iterate.
    pub last_x: Vec<f64>,
    /// Steps taken.
    pub iterations: usize,
    /// Objective evaluations made.
    pub evaluations: usize,
    /// Why the run ended.
    pub reason: StopReason,
    /// f after each step (index 0 = start).
    pub history: Vec<f64>,
}

impl OptResult {
    /// True when the run has a usable answer: it converged, or it stopped at its step budget
    /// or at a failed line search (the kink of a non-smooth term, e.g. an L1 penalty, where no
    /// gradient tolerance is ever met) with a finite value below the start. A run fails when
    /// it diverged, went non-finite, was interrupted or made no progress.
    pub fn usable(&self) -> bool {
        let start = self.history.first().copied().unwrap_or(f64::INFINITY);
        self.best_value.is_finite()
            && (self.reason.converged()
                || (matches!(
                    self.reason,
                    StopReason::MaxIters | StopReason::LineSearchFailed
                ) && self.best_value < start))
    }
}

/// The mutable state of a run, shared by the step rules.
pub(crate) struct State {
    pub x: Vec<f64>,
    pub f: f64,
    pub g: Vec<f64>,
    pub evaluations: usize,
}

impl State {
    pub(crate) fn eval(
        &mut self,
        obj: &mut dyn Objective,
        x: &[f64],
        g: &mut [f64],
    ) -> Result<f64> {
        self.evaluations += 1;
        obj.value_grad(x, g)
    }
}

/// What a step rule reports.
pub(crate) enum StepOutcome {
    /// The state holds a new iterate.
    Moved,
    /// No acceptable step was found.
    Failed,
}

/// Minimises `obj` from `x0` with `method` until `stop` fires; the best iterate is returned.
/// This is the one optimisation loop of the project.
pub fn minimize(
    obj: &mut dyn Objective,
    x0: &[f64],
    method: &Method,
    stop: &StopRule,
    observer: &mut dyn Observer,
) -> Result<OptResult> {
    let mut st = start(obj, x0)?;
    let mut best_x = st.x.clone();
    let mut best_f = st.f;
    let mut history = vec![st.f];
    let mut stepper = Stepper::new(method, x0.len());
    let reason;
    let mut iterations = 0;
    let mut grad_inf = linalg::norm_inf(&st.g);
    if !observer.observe(&IterInfo {
        iter: 0,
        value: st.f,
        grad_inf,
        best_value: best_f,
    }) {
        reason = StopReason::Interrupted;
    } else {
        loop {
            if let Some(r) = stop.before_step(st.f, grad_inf, iterations) {
                reason = r;
                break;
            }
            let f_prev = st.f;
            let outcome = stepper.step(&mut st, obj)?;
            iterations += 1;
            if matches!(outcome, StepOutcome::Failed) {
                reason = StopReason::LineSearchFailed;
                break;
            }
            let Some(gi) = finite_grad_inf(&st) else {
                reason = StopReason::NotFinite;
                break;
            };
            grad_inf = gi;
            history.push(st.f);
            if st.f < best_f {
                best_f = st.f;
                best_x.clone_from(&st.x);
            }
            if stop.max_x_norm.is_finite() && linalg::norm_inf(&st.x) > stop.max_x_norm {
                reason = StopReason::Diverged;
                break;
            }
            if !observer.observe(&IterInfo {
                iter: iterations,
                value: st.f,
                grad_inf,
                best_value: best_f,
            }) {
                reason = StopReason::Interrupted;
                break;
            }
            if stop.rel_change_tol > 0.0
                && (st.f - f_prev).abs() <= stop.rel_change_tol * st.f.abs().max(1.0)
            {
                reason = StopReason::ChangeTol;
                break;
            }
        }
    }
    Ok(OptResult {
        best_x,
        best_value: best_f,
        last_x: st.x,
        iterations,
        evaluations: st.evaluations,
        reason,
        history,
    })
}

/// The state at the starting point `x0`; an error when f or ∇f is not finite there.
fn start(obj: &mut dyn Objective, x0: &[f64]) -> Result<State> {
    let n = x0.len();
    let mut st = State {
        x: x0.to_vec(),
        f: 0.0,
        g: vec![0.0; n],
        evaluations: 0,
    };
    let mut g0 = vec![0.0; n];
    st.f = st.eval(obj, x0, &mut g0)?;
    st.g = g0;
    if !st.f.is_finite() || st.g.iter().any(|v| !v.is_finite()) {
        return Err(Error::numerical(
            "the objective is not finite at the starting point",
            "check the inputs for NaN/Inf and the starting parameters",
        ));
    }
    Ok(st)
}

/// max |∇f| of the state, or None when f or ∇f is not finite (one pass for both).
fn finite_grad_inf(st: &State) -> Option<f64> {
    let mut finite = st.f.is_finite();
    let mut grad_inf = 0.0f64;
    for v in &st.g {
        if v.is_finite() {
            grad_inf = grad_inf.max(v.abs());
        } else {
            finite = false;
        }
    }
    finite.then_some(grad_inf)
}

impl StopRule {
    /// The rule that fires before a step is taken (gradient, value target, step budget), if
    /// any.
    fn before_step(&self, f: f64, grad_inf: f64, iterations: usize) -> Option<StopReason> {
        if grad_inf <= self.grad_tol {
            Some(StopReason::GradTol)
        } else if f <= self.value_target {
            Some(StopReason::ValueTarget)
        } else if iterations >= self.max_iters {
            Some(StopReason::MaxIters)
        } else {
            None
        }
    }
}

/// A method with the state it keeps across steps.
enum Stepper<'m> {
    Sgd(Sgd<'m>),
    Lbfgs(lbfgs::Lbfgs),
}

impl<'m> Stepper<'m> {
    fn new(method: &'m Method, n: usize) -> Self {
        match method {
            Method::Sgd(o) => Stepper::Sgd(Sgd {
                opts: o,
                lr: o.lr,
                momentum_buf: vec![0.0; n],
                undo_x: Vec::new(),
                undo_g: Vec::new(),
            }),
            Method::Lbfgs(o) => Stepper::Lbfgs(lbfgs::Lbfgs::new(o.clone())),
        }
    }
    /// One step of the method from the state.
    fn step(&mut self, st: &mut State, obj: &mut dyn Objective) -> Result<StepOutcome> {
        match self {
            Stepper::Sgd(s) => s.step(st, obj),
            Stepper::Lbfgs(l) => l.step(st, obj),
        }
    }
}

/// SGD's state across steps: the learning rate (halved by a backtrack), the momentum buffer
/// and the buffers of the iterate a backtrack restores.
struct Sgd<'m> {
    opts: &'m SgdOptions,
    lr: f64,
    momentum_buf: Vec<f64>,
    undo_x: Vec<f64>,
    undo_g: Vec<f64>,
}

impl Sgd<'_> {
    /// x ← x − lr·(∇f + momentum buffer), undone (and lr halved) when it raises f and
    /// `backtrack` is on.
    fn step(&mut self, st: &mut State, obj: &mut dyn Objective) -> Result<StepOutcome> {
        let o = self.opts;
        let lr = self.lr;
        // The previous iterate is kept (copied into buffers kept across steps, no
        // allocation) only when a step may be undone; the gradient buffer is reused
        // (fine-tuning runs this on millions of parameters).
        if o.backtrack {
            self.undo_x.clone_from(&st.x);
            self.undo_g.clone_from(&st.g);
        }
        let undo = o.backtrack.then_some(st.f);
        if o.momentum == 0.0 {
            linalg::axpy(-lr, &st.g, &mut st.x);
        } else {
            for i in 0..st.x.len() {
                self.momentum_buf[i] = o.momentum * self.momentum_buf[i] + st.g[i];
                st.x[i] -= lr * self.momentum_buf[i];
            }
        }
        let mut g = std::mem::take(&mut st.g);
        g.iter_mut().for_each(|v| *v = 0.0);
        st.evaluations += 1;
        st.f = obj.value_grad(&st.x, &mut g)?;
        st.g = g;
        if let Some(f_prev) = undo {
            if st.f > f_prev || st.f.is_nan() {
                std::mem::swap(&mut st.x, &mut self.undo_x);
                std::mem::swap(&mut st.g, &mut self.undo_g);
                st.f = f_prev;
                self.momentum_buf.iter_mut().for_each(|m| *m = 0.0);
                self.lr *= 0.5;
            }
        }
        Ok(StepOutcome::Moved)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rosenbrock(x: &[f64], g: &mut [f64]) -> Result<f64> {
        let (a, b) = (x[0], x[1]);
        g[0] = -2.0 * (1.0 - a) - 400.0 * a * (b - a * a);
        g[1] = 200.0 * (b - a * a);
        Ok((1.0 - a).powi(2) + 100.0 * (b - a * a).powi(2))
    }

    #[test]
    fn lbfgs_solves_rosenbrock() {
        let stop = StopRule {
            max_iters: 200,
            grad_tol: 1e-10,
            ..Default::default()
        };
        let r = minimize(
            &mut rosenbrock,
            &[-1.2, 1.0],
            &Method::Lbfgs(Default::default()),
            &stop,
            &mut NoObserver,
        )
        .unwrap();
        assert_eq!(r.reason, StopReason::GradTol, "{r:?}");
        assert!((r.best_x[0] - 1.0).abs() < 1e-7 && (r.best_x[1] - 1.0).abs() < 1e-7);
    }

    #[test]
    fn sgd_keeps_best_and_detects_divergence() {
        // f = x², lr 1.5 overshoots and diverges: the best stays the start.
        let mut f = |x: &[f64], g: &mut [f64]| -> Result<f64> {
            g[0] = 2.0 * x[0];
            Ok(x[0] * x[0])
        };
        let stop = StopRule {
            max_iters: 100,
            max_x_norm: 1e3,
            ..Default::default()
        };
        let r = minimize(
            &mut f,
            &[1.0],
            &Method::Sgd(SgdOptions {
                lr: 1.5,
                ..Default::default()
            }),
            &stop,
            &mut NoObserver,
        )
        .unwrap();
        assert_eq!(r.reason, StopReason::Diverged);
        assert_eq!(r.best_x, vec![1.0]);
        let r = minimize(
            &mut f,
            &[1.0],
            &Method::Sgd(SgdOptions {
                lr: 0.25,
                ..Default::default()
            }),
            &stop,
            &mut NoObserver,
        )
        .unwrap();
        assert_eq!(r.reason, StopReason::GradTol);
        assert!(r.best_x[0].abs() < 1e-8);
    }

    #[test]
    fn observer_interrupts() {
        let mut f = |x: &[f64], g: &mut [f64]| -> Result<f64> {
            g[0] = 2.0 * x[0];
            Ok(x[0] * x[0])
        };
        let mut n = 0;
        let mut obs = |_: &IterInfo| {
            n += 1;
            n < 3
        };
        let r = minimize(
            &mut f,
            &[1.0],
            &Method::Sgd(SgdOptions {
                lr: 0.01,
                ..Default::default()
            }),
            &StopRule::default(),
            &mut obs,
        )
        .unwrap();
        assert_eq!(r.reason, StopReason::Interrupted);
        assert_eq!(r.iterations, 2);
    }
}
