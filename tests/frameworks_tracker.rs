//! The bounded tracker on the joint and PCA frameworks: the exact implicit gradient
//! (`Dvhat::Exact`, Eq. 36b's limit) against finite differences through the tracker.

use facecal::implicit::{implicit_gradient, Dvhat, ImplicitOptions};
use facecal::linalg;
use facecal::rig::{JointOutput, PcaParams, PcaRig, Rig, RigExt};
use facecal::synth::flame::{synth_flame, synth_semantic_map};
use facecal::synth::joint::{synth_joint_rig, SynthJointOptions};
use facecal::tracker::bounded::{BoundedOptions, BoundedTracker};
use facecal::tracker::{TrackRequest, Tracker};
use rand::{Rng, SeedableRng};

/// ℓ(c) = ½‖c − c_ref‖²; returns (implicit gradient · δ, finite difference along δ), δ a
/// random perturbation relative to each entry of θ.
fn compare(tracker: &dyn Tracker, rig: &dyn Rig, target: &[f64], seed: u64) -> (f64, f64) {
    let theta = rig.params().to_vec();
    let n = rig.n_controls();
    let c_ref: Vec<f64> = (0..n).map(|i| 0.1 * i as f64).collect();
    let prep = tracker.prepare(rig, &theta).unwrap();
    let req = TrackRequest::new(target);
    let res = prep.track(&req).unwrap();
    // The LM tracker is run to round-off (its relative tolerance is set below what f64 can
    // reach, so `converged` may stay false): the KKT residual itself is checked.
    assert!(res.kkt < 1e-12, "{res:?}");
    let loss = |c: &[f64]| 0.5 * linalg::norm2(&linalg::sub(c, &c_ref));
    let g = linalg::sub(&res.controls, &c_ref);
    let grad = implicit_gradient(
        prep.as_ref(),
        &req,
        &res,
        &g,
        None,
        &Dvhat::Exact,
        None,
        None,
        &ImplicitOptions::default(),
    )
    .unwrap();
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    // Relative perturbation of every entry (S_expr and B differ by orders of magnitude).
    let dir: Vec<f64> = theta
        .iter()
        .map(|t| t.abs().max(1e-6) * r.gen_range(-1.0..1.0))
        .collect();
    let h: f64 = std::env::var("FDH")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(1e-5);
    let at = |s: f64| -> f64 {
        let th: Vec<f64> = theta.iter().zip(&dir).map(|(t, d)| t + s * d).collect();
        let p = tracker.prepare(rig, &th).unwrap();
        let rr = p
            .track(&TrackRequest {
                target,
                warm: Some(&res.controls),
                free: None,
                prior: None,
                carry: None,
            })
            .unwrap();
        assert!(rr.kkt < 1e-12, "{rr:?}");
        loss(&rr.controls)
    };
    let fd = (at(h) - at(-h)) / (2.0 * h);
    (linalg::dot(&grad, &dir), fd)
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(1e-12)
}

fn tracker() -> BoundedTracker {
    BoundedTracker::new(BoundedOptions {
        l1: 1e-6,
        kkt_tol: 1e-16,
        max_iters: 500,
        ..Default::default()
    })
}

fn noisy_target(rig: &dyn Rig, c: &[f64], amp: f64, seed: u64) -> Vec<f64> {
    let mut r = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut t = rig.eval(c, rig.params());
    t.iter_mut()
        .for_each(|v| *v += amp * r.gen_range(-1.0..1.0));
    t
}

fn joint_case(output: JointOutput) {
    let mut rig = synth_joint_rig(SynthJointOptions::small(3)).unwrap();
    rig.set_output(output).unwrap();
    let c: Vec<f64> = (0..rig.n_controls())
        .map(|i| 0.3 + 0.4 * ((i as f64 * 0.618).fract()))
        .collect();
    let amp = match output {
        JointOutput::Dofs => 1e-5,
        JointOutput::Vertices => 1e-6,
    };
    let target = noisy_target(&rig, &c, amp, 4);
    let (an, fd) = compare(&tracker(), &rig, &target, 5);
    eprintln!(
        "joint {output:?}: implicit {an:.9e} fd {fd:.9e} rel {:.2e}",
        rel(an, fd)
    );
    assert!(rel(an, fd) < 1e-6, "{output:?}: implicit {an} vs fd {fd}");
}

/// A small semantic PCA rig (200 vertices, 5 controls, jaw driven) with θ = `kind`.
fn small_pca(kind: PcaParams) -> PcaRig {
    let names: Vec<String> = [
        "browDownL",
        "eyeBlinkL",
        "mouthFunnelUL",
        "jawOpen",
        "jawLeft",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let model = synth_flame(8, 200, 2, 8);
    let b = synth_semantic_map(&names, 6, 2);
    PcaRig::from_flame(&model, &b, None, names, &[0.3], kind).unwrap()
}

// Passes since the projected LM polishes with Newton steps accepted on a KKT decrease
// (src/optim/lm.rs): relative errors 3e-9…5e-10.
#[test]
fn bounded_tracker_pca_rig() {
    for kind in [PcaParams::Expr, PcaParams::Map, PcaParams::Both] {
        let rig = small_pca(kind);
        let c = [0.4, 0.6, 0.3, 0.5, 0.35];
        let target = noisy_target(&rig, &c, 1e-6, 6);
        let (an, fd) = compare(&tracker(), &rig, &target, 7);
        eprintln!(
            "pca {kind:?}: implicit {an:.9e} fd {fd:.9e} rel {:.2e}",
            rel(an, fd)
        );
        assert!(rel(an, fd) < 1e-6, "{kind:?}: implicit {an} vs fd {fd}");
    }
}

// Passes since the projected LM polishes with Gauss-Newton steps accepted on a KKT decrease
// (src/optim/lm.rs): relative error ≈ 1e-10…1e-9 for steps 1e-6…3e-5.
#[test]
fn bounded_tracker_joint_rig_dofs() {
    joint_case(JointOutput::Dofs);
}

// Passes since the LM polish takes Newton steps with the residual curvature of the skinning
// (`GaussNewtonProblem::residual_curvature`): relative error ≈ 5e-10. With Gauss-Newton polish
// steps the FD moved with the step (2e-4 at 1e-6 … 8e-6 at 3e-5): they converge only linearly
// at a nonzero residual and stopped lowering the KKT residual too early.
#[test]
fn bounded_tracker_joint_rig_skinned() {
    joint_case(JointOutput::Vertices);
}

/// A PCA rig's frames read together (one product over U for all, `PreparedTracker::batch`)
/// track like frames read one by one, and both recover the controls of noise-free frames.
#[test]
fn pca_frames_batched_like_one_by_one() {
    let rig = small_pca(PcaParams::Both);
    let theta = rig.params().to_vec();
    let truth: Vec<Vec<f64>> = (0..6)
        .map(|k| {
            (0..5)
                .map(|j| 0.1 + 0.8 * (((k * 5 + j) as f64) * 0.37).sin().abs())
                .collect()
        })
        .collect();
    let frames: Vec<Vec<f64>> = truth.iter().map(|c| rig.eval(c, &theta)).collect();
    let tracker = BoundedTracker::new(BoundedOptions {
        l1: 0.0,
        ..Default::default()
    });
    let prep = tracker.prepare(&rig, &theta).unwrap();
    let targets: Vec<&[f64]> = frames.iter().map(|f| f.as_slice()).collect();
    let batch = prep
        .batch(&targets)
        .expect("the PCA rig has reduced frame models");
    for (i, f) in frames.iter().enumerate() {
        let a = batch.track(i, None, None).unwrap();
        let b = prep.track(&TrackRequest::new(f)).unwrap();
        assert!(a.converged && b.converged, "{a:?} {b:?}");
        for ((x, y), t) in a.controls.iter().zip(&b.controls).zip(&truth[i]) {
            assert!((x - y).abs() < 1e-9, "batched {x} vs one by one {y}");
            assert!((x - t).abs() < 1e-6, "tracked {x} vs true {t}");
        }
        assert!(
            a.residual < 1e-12 * linalg::norm2(f),
            "residual {}",
            a.residual
        );
    }
}

/// The paper's inexact tracker (Section 5.5: 50 L-BFGS iterations, L1 1e-4) on every built-in
/// rig (the demo blendshape rig, the joint rig with DOF and skinned outputs, the semantic PCA
/// rig): on exact and on noisy frames every frame has an answer (none replaced by its
/// neighbours), the summary's residual is real, the answer after 50 iterations is within 0.01
/// (control MAE) of its own optimum (3000 iterations), and its control MAE against the truth
/// is within 0.015 of the exact bounded tracker's. Printed (`-- --nocapture`): demo 0.0357 /
/// 0.0361 exact / noisy (bounded 0.0262 / 0.0264; the unclamped L1 optimum itself 0.029),
/// joint DOFs 0.0166 (bounded 0.0154). The small joint-with-skinning and PCA test rigs move
/// their vertices less than the 1e-4 L1 weight resolves: both trackers return 0 there.
#[test]
fn lbfgs_tracker_control_mae_on_every_rig() {
    use facecal::track::{track_sequence, SequenceOptions};
    use facecal::tracker::lbfgs::LbfgsTracker;
    let mut joint_dofs = synth_joint_rig(SynthJointOptions::small(3)).unwrap();
    joint_dofs.set_output(JointOutput::Dofs).unwrap();
    let mut joint_verts = synth_joint_rig(SynthJointOptions::small(3)).unwrap();
    joint_verts.set_output(JointOutput::Vertices).unwrap();
    let rigs: Vec<(&str, Box<dyn Rig>)> = vec![
        ("demo", Box::new(facecal::rig::demo::demo_rig())),
        ("joint dofs", Box::new(joint_dofs)),
        ("joint vertices", Box::new(joint_verts)),
        ("pca", Box::new(small_pca(PcaParams::Expr))),
    ];
    for (name, rig) in &rigs {
        let rig = rig.as_ref();
        let n = rig.n_controls();
        let size = {
            let rest = rig.rest(rig.params());
            (0..3)
                .map(|d| {
                    let it = rest.iter().skip(d).step_by(3);
                    it.clone().cloned().fold(f64::NEG_INFINITY, f64::max)
                        - it.cloned().fold(f64::INFINITY, f64::min)
                })
                .fold(0.0, f64::max)
        };
        // Fourteen frames: every seventh control at a time (never two that move the same
        // vertices in opposite ways, like eyeBlink and eyeWide), inside the bounds.
        let truth: Vec<Vec<f64>> = (0..14)
            .map(|t| {
                (0..n)
                    .map(|j| {
                        let (lo, hi) = rig.bounds()[j];
                        if j % 7 == t % 7 {
                            let x = 0.2 + 0.6 * (((t * 7 + j * 3) as f64) * 0.37).sin().abs();
                            lo.max(0.0) + x * (hi.min(1.0) - lo.max(0.0))
                        } else {
                            0.0
                        }
                    })
                    .collect()
            })
            .collect();
        for (noise, max_gap) in [(0.0, 0.01), (1e-3, 0.01)] {
            let frames: Vec<Vec<f64>> = truth
                .iter()
                .enumerate()
                .map(|(k, c)| noisy_target(rig, c, noise * size, 10 + k as u64))
                .collect();
            let lbfgs = LbfgsTracker::default();
            let (c, s) = track_sequence(
                rig,
                rig.params(),
                &lbfgs,
                &frames,
                &SequenceOptions::default(),
            )
            .unwrap();
            let mae = |c: &[Vec<f64>]| {
                c.iter()
                    .flatten()
                    .zip(truth.iter().flatten())
                    .map(|(a, b)| (a - b).abs())
                    .sum::<f64>()
                    / (truth.len() * n) as f64
            };
            let (cb, _) = track_sequence(
                rig,
                rig.params(),
                &BoundedTracker::default(),
                &frames,
                &SequenceOptions::default(),
            )
            .unwrap();
            let long = LbfgsTracker {
                opts: facecal::tracker::lbfgs::LbfgsTrackerOptions {
                    max_iters: 3000,
                    ..Default::default()
                },
            };
            let (cl, _) = track_sequence(
                rig,
                rig.params(),
                &long,
                &frames,
                &SequenceOptions::default(),
            )
            .unwrap();
            let gap = c
                .iter()
                .flatten()
                .zip(cl.iter().flatten())
                .map(|(a, b)| (a - b).abs())
                .sum::<f64>()
                / (truth.len() * n) as f64;
            eprintln!(
                "{name}, noise {noise}·size: lbfgs control MAE {:.2e} (bounded {:.2e}, 3000 its {:.2e}, gap {gap:.2e}), mean residual {:.3e}",
                mae(&c),
                mae(&cb),
                mae(&cl),
                s.mean_residual
            );
            assert!(s.failed.is_empty(), "{name}: {:?}", s.failed);
            assert!(s.mean_residual.is_finite(), "{name}");
            if noise > 0.0 {
                assert!(s.mean_residual > 0.0, "{name}: {}", s.mean_residual);
            }
            // Close to its own optimum (3000 iterations) and about as good as the exact bounded
            // tracker (which also keeps the controls in their bounds).
            assert!(gap < max_gap, "{name}, noise {noise}: gap {gap}");
            assert!(
                mae(&c) < mae(&cb) + 0.015,
                "{name}, noise {noise}: MAE {} vs bounded {}",
                mae(&c),
                mae(&cb)
            );
        }
    }
}

/// A skinned joint rig's frames tracked as one batch, in order with warm starts (the LM's
/// quasi-Newton matrix carried from frame to frame, `optim::lm::projected_lm`),
/// end where frames tracked one by one from the same warm starts do, within the tolerance.
#[test]
fn skinned_joint_frames_batched_like_one_by_one() {
    let mut rig = synth_joint_rig(SynthJointOptions::small(3)).unwrap();
    rig.set_output(JointOutput::Vertices).unwrap();
    let theta = rig.params().to_vec();
    let n = rig.n_controls();
    let truth: Vec<Vec<f64>> = (0..8)
        .map(|k| {
            (0..n)
                .map(|j| 0.3 + 0.25 * ((0.2 * k as f64) + 0.618 * j as f64).sin())
                .collect()
        })
        .collect();
    let frames: Vec<Vec<f64>> = truth
        .iter()
        .enumerate()
        .map(|(k, c)| noisy_target(&rig, c, 1e-3, 10 + k as u64))
        .collect();
    let tracker = BoundedTracker::default();
    let prep = tracker.prepare(&rig, &theta).unwrap();
    let targets: Vec<&[f64]> = frames.iter().map(|f| f.as_slice()).collect();
    let batch = prep
        .batch(&targets)
        .expect("the skinned rig has reduced frame models");
    let mut warm: Option<Vec<f64>> = None;
    for (i, f) in frames.iter().enumerate() {
        let a = batch.track(i, warm.as_deref(), None).unwrap();
        let b = prep
            .track(&TrackRequest {
                warm: warm.as_deref(),
                ..TrackRequest::new(f)
            })
            .unwrap();
        assert!(a.converged && b.converged, "frame {i}: {a:?} {b:?}");
        for (x, y) in a.controls.iter().zip(&b.controls) {
            assert!(
                (x - y).abs() < 1e-6,
                "frame {i}: batched {x} vs one by one {y}"
            );
        }
        let rel = (a.objective - b.objective).abs() / b.objective;
        assert!(
            rel < 1e-9,
            "frame {i}: objectives {} vs {}",
            a.objective,
            b.objective
        );
        warm = Some(a.controls);
    }
}

/// A request's own solver state ([`TrackRequest::carry`]): one target tracked again after
/// small changes of θ (as a capture is at every fine-tuning step) with its carry and no warm
/// start (it starts where its last solve ended, with that solve's matrix) ends where a solve
/// warm-started there without the carry does, in no more iterations overall.
#[test]
fn skinned_joint_target_retracked_with_its_carry() {
    let mut rig = synth_joint_rig(SynthJointOptions::small(4)).unwrap();
    rig.set_output(JointOutput::Vertices).unwrap();
    let n = rig.n_controls();
    let truth: Vec<f64> = (0..n).map(|j| 0.3 + 0.2 * (0.7 * j as f64).sin()).collect();
    let target = noisy_target(&rig, &truth, 1e-3, 21);
    let carry = std::sync::Mutex::new(facecal::optim::lm::CurvatureCarry::default());
    let tracker = BoundedTracker::default();
    let theta0 = rig.params().to_vec();
    let mut warm: Option<Vec<f64>> = None;
    let (mut its_carry, mut its_plain) = (0, 0);
    for step in 0..6 {
        let theta: Vec<f64> = theta0
            .iter()
            .enumerate()
            .map(|(i, t)| t * (1.0 + 2e-3 * step as f64 * ((i as f64).sin())))
            .collect();
        let prep = tracker.prepare(&rig, &theta).unwrap();
        // No warm start: the carry's own solution is where it starts.
        let a = prep
            .track(&TrackRequest {
                carry: Some(&carry),
                ..TrackRequest::new(&target)
            })
            .unwrap();
        let b = prep
            .track(&TrackRequest {
                warm: warm.as_deref(),
                ..TrackRequest::new(&target)
            })
            .unwrap();
        assert!(a.converged && b.converged, "step {step}: {a:?} {b:?}");
        for (x, y) in a.controls.iter().zip(&b.controls) {
            assert!(
                (x - y).abs() < 1e-6,
                "step {step}: with carry {x}, without {y}"
            );
        }
        its_carry += a.iterations;
        its_plain += b.iterations;
        warm = Some(a.controls);
    }
    let left = carry.lock().unwrap();
    assert!(left.is_set(), "the solves leave their matrix in the carry");
    assert_eq!(left.solution(), warm.as_deref(), "and their solution");
    assert!(
        its_carry <= its_plain,
        "with the carry {its_carry} iterations, without {its_plain}"
    );
}
