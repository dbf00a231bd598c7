//! For exact trackers, the implicit gradient equals a finite-difference gradient through the
//! tracker (relative error < 1e-6).

use super::*;
use crate::rig::{BlendshapeRig, Combination, LinearRig, Rig, Shape};
use crate::tracker::bounded::{BoundedOptions, BoundedTracker};
use crate::tracker::linear_solve::{LinearSolve, LinearSolveTracker};
use crate::tracker::perturbed::{PerturbKind, PerturbedTracker};
use crate::tracker::Tracker;
use rand::{Rng, SeedableRng};
use std::sync::Arc;

fn rng(seed: u64) -> rand_chacha::ChaCha8Rng {
    rand_chacha::ChaCha8Rng::seed_from_u64(seed)
}

fn small_blendshape(seed: u64, combos: bool) -> BlendshapeRig {
    let mut r = rng(seed);
    let nv = 30;
    let neutral: Vec<f64> = (0..3 * nv).map(|_| r.gen_range(-1.0..1.0)).collect();
    let shapes = (0..6)
        .map(|j| {
            let d: Vec<f64> = (0..3 * nv)
                .map(|i| {
                    if (i / 3 + j) % 4 == 0 {
                        0.0
                    } else {
                        r.gen_range(-0.5..0.5)
                    }
                })
                .collect();
            Shape::from_dense(
                format!("s{j}"),
                &d,
                if j % 2 == 0 { Some(0.0) } else { None },
            )
        })
        .collect();
    let mut rig = BlendshapeRig::new(neutral, shapes).unwrap();
    if combos {
        let d: Vec<f64> = (0..3 * nv).map(|_| r.gen_range(-0.3..0.3)).collect();
        rig.add_combination(Combination {
            controls: vec![0, 1],
            support: None,
            deltas: d,
        })
        .unwrap();
        let d: Vec<f64> = (0..3 * nv).map(|_| r.gen_range(-0.3..0.3)).collect();
        rig.add_combination(Combination {
            controls: vec![2, 4],
            support: None,
            deltas: d,
        })
        .unwrap();
    }
    rig
}

/// ℓ(c) = ½‖c − c_ref‖²; returns (implicit gradient · δ, finite difference along δ).
fn compare(
    tracker: &dyn Tracker,
    rig: &dyn Rig,
    target: &[f64],
    dvhat: Dvhat,
    keep: Option<&[bool]>,
    seed: u64,
) -> (f64, f64, TrackResult) {
    compare_with(tracker, rig, target, dvhat, keep, seed, None)
}

/// [`compare`] with a temporal prior in every request (it does not depend on θ).
fn compare_with(
    tracker: &dyn Tracker,
    rig: &dyn Rig,
    target: &[f64],
    dvhat: Dvhat,
    keep: Option<&[bool]>,
    seed: u64,
    prior: Option<crate::tracker::Prior>,
) -> (f64, f64, TrackResult) {
    let theta = rig.params().to_vec();
    let n = rig.n_controls();
    let c_ref: Vec<f64> = (0..n).map(|i| 0.1 * i as f64).collect();
    let prep = tracker.prepare(rig, &theta).unwrap();
    let req = TrackRequest {
        prior,
        ..TrackRequest::new(target)
    };
    let res = prep.track(&req).unwrap();
    let out = |c: &[f64]| -> Vec<f64> {
        match keep {
            Some(k) => crate::tracker::filter(c, k),
            None => c.to_vec(),
        }
    };
    let loss = |c: &[f64]| 0.5 * linalg::norm2(&linalg::sub(&out(c), &c_ref));
    let g = linalg::sub(&out(&res.controls), &c_ref);
    let grad = implicit_gradient(
        prep.as_ref(),
        &req,
        &res,
        &g,
        keep,
        &dvhat,
        None,
        None,
        &ImplicitOptions::default(),
    )
    .unwrap();
    let mut r = rng(seed);
    let dir: Vec<f64> = (0..theta.len()).map(|_| r.gen_range(-1.0..1.0)).collect();
    let h = 1e-6;
    let at = |s: f64| -> f64 {
        let th: Vec<f64> = theta.iter().zip(&dir).map(|(t, d)| t + s * d).collect();
        let p = tracker.prepare(rig, &th).unwrap();
        let rr = p
            .track(&TrackRequest {
                target,
                warm: Some(&res.controls),
                free: None,
                prior,
                carry: None,
            })
            .unwrap();
        assert!(rr.converged, "{rr:?}");
        loss(&rr.controls)
    };
    let fd = (at(h) - at(-h)) / (2.0 * h);
    (linalg::dot(&grad, &dir), fd, res)
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(1e-12)
}

#[test]
fn bounded_tracker_affine_rig_with_active_bounds_and_residual() {
    let rig = small_blendshape(1, false);
    let mut r = rng(2);
    // A target no control mix reproduces: nonzero residual, some controls at 0 / 1.
    let c_true = [0.4, 1.3, -0.2, 0.7, 0.0, 0.5];
    let mut target = rig.eval(&c_true, rig.params());
    target
        .iter_mut()
        .for_each(|v| *v += r.gen_range(-0.05..0.05));
    let tr = BoundedTracker::new(BoundedOptions {
        l1: 1e-3,
        ..Default::default()
    });
    let (an, fd, res) = compare(&tr, &rig, &target, Dvhat::Exact, None, 3);
    assert!(res.converged);
    assert!(
        !res.active_bounds().is_empty(),
        "the case must exercise active bounds"
    );
    assert!(
        res.residual > 1e-5,
        "the case must exercise a nonzero residual"
    );
    assert!(
        rel(an, fd) < 1e-6,
        "implicit {an} vs finite differences {fd}"
    );
    // The filtered tracker T_H.
    let keep = [true, false, true, true, false, true];
    let (an, fd, _) = compare(&tr, &rig, &target, Dvhat::Exact, Some(&keep), 4);
    assert!(
        rel(an, fd) < 1e-6,
        "T_H: implicit {an} vs finite differences {fd}"
    );
    // The exact-inverse assumption is *not* exact when the residual is nonzero.
    let (an0, fd0, _) = compare(&tr, &rig, &target, Dvhat::None, None, 3);
    assert!(
        rel(an0, fd0) > 1e-6,
        "Dvhat::None should differ here: {an0} vs {fd0}"
    );
}

/// The debiased L1 (support from the L1 solve, values from a bounded solve without it):
/// implicit ∂v̂/∂θ against finite differences, on an affine and on a nonlinear rig.
#[test]
fn debiased_bounded_tracker_matches_finite_differences() {
    for (seed, nonlinear) in [(11, false), (12, true)] {
        let rig = small_blendshape(seed, nonlinear);
        let mut r = rng(seed + 1);
        let c_true = [0.4, 0.9, 0.0, 0.7, 0.02, 0.5];
        let mut target = rig.eval(&c_true, rig.params());
        target
            .iter_mut()
            .for_each(|v| *v += r.gen_range(-0.02..0.02));
        let tr = BoundedTracker::new(BoundedOptions {
            l1: 0.3,
            kkt_tol: 1e-14,
            max_iters: 500,
            debias: true,
            ..Default::default()
        });
        let (an, fd, res) = compare(&tr, &rig, &target, Dvhat::Exact, None, seed + 2);
        assert!(res.converged, "{res:?}");
        assert!(
            res.controls.contains(&0.0),
            "the case must exercise a control the L1 switched off: {:?}",
            res.controls
        );
        assert!(
            rel(an, fd) < 1e-6,
            "nonlinear {nonlinear}: implicit {an} vs finite differences {fd}"
        );
    }
}

#[test]
fn bounded_tracker_nonlinear_rig() {
    let rig = small_blendshape(5, true);
    let mut r = rng(6);
    let c_true = [0.4, 0.6, 0.3, 0.7, 0.5, 0.2];
    let mut target = rig.eval(&c_true, rig.params());
    target
        .iter_mut()
        .for_each(|v| *v += r.gen_range(-0.02..0.02));
    bounded_gradient_matches_fd(&rig, &target, 7, 1e-6);
}

/// [`compare`] for a rig not affine in its controls: the bounded tracker (L1 1e-4, KKT
/// tolerance 1e-13), exact ∂v̂/∂θ; the implicit gradient within `tol` (relative) of central
/// differences. (At 1e-14 the skinned rig's solve sat on the round-off floor of its
/// gradient: a change of summation order in Jᵀg alone left it at KKT 2e-18, just above.)
fn bounded_gradient_matches_fd(rig: &dyn Rig, target: &[f64], seed: u64, tol: f64) {
    let tr = BoundedTracker::new(BoundedOptions {
        l1: 1e-4,
        kkt_tol: 1e-13,
        max_iters: 500,
        ..Default::default()
    });
    let (an, fd, res) = compare(&tr, rig, target, Dvhat::Exact, None, seed);
    assert!(res.converged, "{res:?}");
    assert!(
        rel(an, fd) < tol,
        "implicit {an} vs finite differences {fd}"
    );
}

#[test]
fn bounded_tracker_with_a_temporal_prior() {
    // The prior adds W·‖c − p‖² (p fixed): the exact adjoint must include its curvature, for
    // the active-set QP (affine rig) and LM (combination shapes) alike. p is the answer
    // without the prior, so the answer (and the LM's attainable accuracy) stays the same while
    // its derivative with respect to θ changes. LM accepts a step only when the objective
    // falls, which with the prior's curvature floors its KKT residual near 1e-10 here, hence
    // the looser solve tolerance for the combination rig.
    for (seed, combos, tol) in [(1, false, 1e-12), (5, true, 1e-11)] {
        let rig = small_blendshape(seed, combos);
        let mut r = rng(seed + 1);
        let c_true = [0.4, 0.6, 0.3, 0.7, 0.5, 0.2];
        let mut target = rig.eval(&c_true, rig.params());
        target
            .iter_mut()
            .for_each(|v| *v += r.gen_range(-0.02..0.02));
        let tr = BoundedTracker::new(BoundedOptions {
            l1: 1e-4,
            kkt_tol: tol,
            max_iters: 500,
            ..Default::default()
        });
        let (an0, _, free) = compare(&tr, &rig, &target, Dvhat::Exact, None, seed + 2);
        let prior = crate::tracker::Prior {
            controls: &free.controls,
            weight: 0.05,
        };
        let (an, fd, res) = compare_with(
            &tr,
            &rig,
            &target,
            Dvhat::Exact,
            None,
            seed + 2,
            Some(prior),
        );
        assert!(res.converged, "{res:?}");
        assert!(
            rel(an, an0) > 1e-2,
            "the prior must change the derivative: {an} vs {an0}"
        );
        eprintln!("combos {combos}: implicit {an} vs finite differences {fd}");
        assert!(
            rel(an, fd) < 1e-6,
            "combos {combos}: implicit {an} vs finite differences {fd}"
        );
    }
}

#[test]
fn linear_solve_trackers() {
    // Tall rig: least squares, pseudo-inverse and LM leave a residual.
    let mut r = rng(8);
    let a: Vec<f64> = (0..5 * 3).map(|_| r.gen_range(-1.0..1.0)).collect();
    let rig = LinearRig::new(5, 3, &a);
    let target: Vec<f64> = (0..5).map(|_| r.gen_range(-1.0..1.0)).collect();
    for m in [
        LinearSolve::LeastSquares,
        LinearSolve::PseudoInverse,
        LinearSolve::LevenbergMarquardt { mu: 0.3 },
    ] {
        let tr = LinearSolveTracker::new(m);
        let (an, fd, _) = compare(&tr, &rig, &target, Dvhat::Exact, None, 9);
        assert!(
            rel(an, fd) < 1e-6,
            "{m:?}: implicit {an} vs finite differences {fd}"
        );
    }
    // Square invertible rig: v̂ = v, so the exact-inverse assumption is exact too.
    let rig = LinearRig::new(3, 3, &[2.0, 0.3, -0.1, 0.2, 1.5, 0.4, -0.3, 0.1, 1.1]);
    let tr = LinearSolveTracker::new(LinearSolve::Inverse);
    let t = [0.3, -0.5, 0.9];
    let (an, fd, _) = compare(&tr, &rig, &t, Dvhat::None, None, 10);
    assert!(
        rel(an, fd) < 1e-6,
        "inverse: implicit {an} vs finite differences {fd}"
    );
}

#[test]
fn perturbed_trackers_t1_t2() {
    let rig = LinearRig::new(3, 3, &[2.0, 0.3, -0.1, 0.2, 1.5, 0.4, -0.3, 0.1, 1.1]);
    let t = [0.3, -0.5, 0.9];
    for kind in [PerturbKind::T1, PerturbKind::T2] {
        let tr = PerturbedTracker {
            base: LinearSolveTracker::new(LinearSolve::Inverse),
            kind,
            ctilde: Arc::new(|_: &[f64]| Some(vec![0.05, -0.02, 0.03])),
        };
        let (an, fd, _) = compare(&tr, &rig, &t, Dvhat::Exact, None, 11);
        assert!(
            rel(an, fd) < 1e-6,
            "{kind:?}: implicit {an} vs finite differences {fd}"
        );
        // Without ∂v̂/∂θ the gradient is biased.
        let (an0, fd0, _) = compare(&tr, &rig, &t, Dvhat::None, None, 11);
        assert!(
            rel(an0, fd0) > 1e-4,
            "{kind:?} without ∂v̂/∂θ: {an0} vs {fd0}"
        );
    }
}

#[test]
fn eq36b_with_exact_dvhat_matches_exact_adjoint() {
    let rig = small_blendshape(12, false);
    let mut r = rng(13);
    let mut target = rig.eval(&[0.2, 0.5, 0.1, 0.8, 0.3, 0.6], rig.params());
    target
        .iter_mut()
        .for_each(|v| *v += r.gen_range(-0.05..0.05));
    let tr = BoundedTracker::new(BoundedOptions {
        l1: 0.0,
        ..Default::default()
    });
    let theta = rig.params().to_vec();
    let prep = tr.prepare(&rig, &theta).unwrap();
    let req = TrackRequest::new(&target);
    let res = prep.track(&req).unwrap();
    let g: Vec<f64> = (0..6).map(|i| (i as f64).cos()).collect();
    let sub = rig.active_param_blocks(&res.controls);
    let a = implicit_gradient(
        prep.as_ref(),
        &req,
        &res,
        &g,
        None,
        &Dvhat::Exact,
        None,
        Some(&sub),
        &ImplicitOptions::default(),
    )
    .unwrap();
    let b = eq36b_with_exact_dvhat(
        prep.as_ref(),
        &req,
        &res,
        &g,
        Some(&sub),
        &ImplicitOptions::default(),
    )
    .unwrap();
    let err = linalg::norm(&linalg::sub(&a, &b)) / linalg::norm(&a);
    assert!(
        err < 1e-8,
        "Eq. 36b with exact ∂v̂/∂θ differs from the exact adjoint by {err}"
    );
}

/// The skinned joint rig (vertex ← joint DOFs ← PSD ← controls): Eq. 36b's gradient through
/// the bounded tracker (projected LM with its quasi-Newton phase) against central differences
/// of the re-tracked controls.
#[test]
fn bounded_tracker_skinned_joint_rig() {
    use crate::rig::JointOutput;
    use crate::synth::joint::{synth_joint_rig, SynthJointOptions};
    let mut rig = synth_joint_rig(SynthJointOptions::small(5)).unwrap();
    rig.set_output(JointOutput::Vertices).unwrap();
    let n = rig.n_controls();
    let c_true: Vec<f64> = (0..n)
        .map(|j| 0.35 + 0.25 * (0.9 * j as f64).sin())
        .collect();
    let mut r = rng(8);
    let mut target = rig.eval(&c_true, rig.params());
    target
        .iter_mut()
        .for_each(|v| *v += r.gen_range(-0.01..0.01));
    bounded_gradient_matches_fd(&rig, &target, 9, 1e-5);
}
