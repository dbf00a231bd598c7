//! Units: the same rig in cm and in metres gives the same controls with the DEFAULT options of
//! calibration, tracking and fine-tuning (every length-dependent default scales with the rig's
//! length scale, `facecal::rig::units`).
//!
//! The metre rig is the embedded demo rig (cm) with every length ×0.01 (rest and shapes); the
//! synthetic performer is the same on both (same seed, its noise ×0.01 on the metre rig), so
//! the metre captures are the cm captures ×0.01 up to rounding. Tolerance: 1e-9 on controls
//! in [0, 1] (absolute, i.e. relative to the control range; the runs differ by about 3e-13).
//! The two runs do the same arithmetic on numbers ×0.01, which is exact in binary only up to
//! rounding (0.01 is not a power of two), so they differ by round-off that the iterative
//! solves (active-set QP, conjugate gradients with a relative stopping rule, SGD) carry
//! along; before the defaults scaled, the controls differed by up to 0.96.

use facecal::calibrate::{align_capture, calibrate, static_points, CalibrateOptions};
use facecal::expressions::ExpressionSet;
use facecal::finetune::{finetune, FinetuneOptions};
use facecal::implicit::Dvhat;
use facecal::io::import::scale_rig;
use facecal::io::AnyRig;
use facecal::rig::demo::demo_rig;
use facecal::rig::{Rig, RigExt};
use facecal::synth::{self, Performer, SynthOptions};
use facecal::tracker::bounded::BoundedTracker;
use facecal::tracker::{TrackRequest, Tracker};

struct Run {
    /// ROM controls tracked with the calibrated rig (θ_R).
    calibrated: Vec<Vec<f64>>,
    /// ROM controls tracked with the fine-tuned tracking rig (θ_T).
    finetuned: Vec<Vec<f64>>,
}

/// Calibration (`copts`), tracking of a range of motion and `iters` fine-tuning steps of each
/// of `stages` of `rig` on the performer of seed 3 with capture noise `noise` (rig units).
fn run(
    mut rig: AnyRig,
    set: &ExpressionSet,
    noise: f64,
    copts: &CalibrateOptions,
    stages: &[u8],
    iters: usize,
    dvhat: Option<Dvhat>,
) -> Run {
    let template = rig.clone();
    let template = template.as_rig();
    let set_t = set.resolve(template).unwrap();
    let o = SynthOptions {
        seed: 3,
        noise,
        ..Default::default()
    };
    let perf = Performer::new(template, None, &o).unwrap();
    let (caps, _) = synth::captures(template, &perf, &set_t, &o);
    calibrate(rig.as_rig_mut(), &set_t, &caps, copts).unwrap();
    let rig = rig.as_rig();
    let set = set.resolve(rig).unwrap();
    let theta_r = rig.params().to_vec();
    let rest = rig.rest(&theta_r);
    let fixed = static_points(&set, rig.n_points());
    let truth = synth::range_of_motion(&set, 5, 4);
    let frames: Vec<Vec<f64>> = truth
        .iter()
        .map(|t| align_capture(&perf.geometry(template, t), &rest, fixed.clone()).0)
        .collect();
    let tracker = BoundedTracker::default();
    let track = |theta: &[f64]| -> Vec<Vec<f64>> {
        let prep = tracker.prepare(rig, theta).unwrap();
        frames
            .iter()
            .map(|f| prep.track(&TrackRequest::new(f)).unwrap().controls)
            .collect()
    };
    let calibrated = track(&theta_r);
    let aligned: Vec<Vec<f64>> = caps
        .iter()
        .map(|c| align_capture(c, &rest, fixed.clone()).0)
        .collect();
    // With Broyden estimates the four steps of the test do not pay on the performance-like
    // frames (the stage would be undone, leaving nothing to compare): validated stages only
    // with the exact ∂v̂/∂θ (its test is unitless, control errors, so it does not change what
    // is compared).
    let opts = FinetuneOptions {
        stages: stages.to_vec(),
        validate: dvhat.is_none(),
        dvhat: dvhat.clone(),
        ..FinetuneOptions::for_framework(rig.framework())
    }
    .with_iterations(iters);
    let (theta_t, _) = finetune(rig, &theta_r, &tracker, &set, &aligned, &opts).unwrap();
    let finetuned = track(&theta_t);
    Run {
        calibrated,
        finetuned,
    }
}

fn max_diff(a: &[Vec<f64>], b: &[Vec<f64>]) -> f64 {
    a.iter()
        .zip(b)
        .flat_map(|(x, y)| x.iter().zip(y).map(|(p, q)| (p - q).abs()))
        .fold(0.0, f64::max)
}

/// The cm run `a` and the metre run `b` track the same controls (to `tol`), and fine-tuning
/// changed them.
fn assert_same_controls(what: &str, a: &Run, b: &Run, tol: f64) {
    let moved = a.calibrated.iter().flatten().filter(|x| **x > 0.05).count();
    assert!(moved > 10, "{what}: the ROM moves controls ({moved})");
    let dc = max_diff(&a.calibrated, &b.calibrated);
    let df = max_diff(&a.finetuned, &b.finetuned);
    let dt = max_diff(&a.calibrated, &a.finetuned);
    eprintln!("{what}, max |Δc| cm vs m: calibrated {dc:.3e}, fine-tuned {df:.3e}; fine-tuning moved controls by {dt:.3e}");
    assert!(
        dt > 1e-4,
        "{what}: fine-tuning changes the tracked controls ({dt})"
    );
    assert!(
        dc < tol,
        "{what}, calibrated: cm and m controls differ by {dc}"
    );
    assert!(
        df < tol,
        "{what}, fine-tuned: cm and m controls differ by {df}"
    );
}

/// The demo rig in cm and in metres, calibrated, tracked and fine-tuned (`iters` stage-1
/// steps, ∂v̂/∂θ from `dvhat`) on the same performer: the controls agree to `tol`.
fn demo_rig_in_cm_and_m(what: &str, iters: usize, dvhat: Option<Dvhat>, tol: f64) {
    let cm = demo_rig();
    let mut m = cm.clone();
    scale_rig(&mut m, 0.01).unwrap();
    let noise = SynthOptions::default().noise;
    let set = ExpressionSet::load("arkit").unwrap();
    let copts = CalibrateOptions::default();
    let a = run(cm.into(), &set, noise, &copts, &[1], iters, dvhat.clone());
    let b = run(m.into(), &set, noise * 0.01, &copts, &[1], iters, dvhat);
    assert_same_controls(what, &a, &b, tol);
}

#[test]
fn metre_rig_gives_the_controls_of_the_cm_rig_with_default_options() {
    demo_rig_in_cm_and_m("demo rig", 8, None, 1e-9);
}

#[test]
fn metre_rig_gives_the_controls_of_the_cm_rig_with_broyden_estimates() {
    // Broyden's directions and step grid (Eq. 3, Section 3.6) live in the unitless θ/u of
    // the descent: the metre rig tries the cm rig's steps ×0.01 and ends on the same θ_T.
    // Finite differences carry the round-off of numbers ×0.01 divided by the step, hence 1e-7.
    let dv = Dvhat::Broyden(facecal::implicit::broyden::Directions::SteepestDescent);
    demo_rig_in_cm_and_m("demo rig, Broyden", 4, Some(dv), 1e-7);
}

#[test]
fn metre_joint_rig_gives_the_controls_of_the_cm_joint_rig_with_default_options() {
    // The joint rig's θ mixes translations (lengths) with rotations and log-scales: its
    // calibration (L-BFGS on the prior's targets) runs in θ/u with the data term over s², its
    // fine-tuning in θ/u (the default stages 1-3). The L-BFGS line search and the
    // performer's joint-space changes do the arithmetic of numbers ×0.01 with their own
    // round-off, so the tolerance is 1e-6.
    let r = facecal::experiment::builtin_rig("joint", std::path::Path::new("")).unwrap();
    let AnyRig::Joint(cm) = r.rig.clone() else {
        panic!("the experiment's joint rig is a JointRig")
    };
    let mut m = cm.clone();
    m.scale_units(0.01).unwrap();
    let size = facecal::experiment::face_size(&cm, &r.set.resolve(&cm).unwrap());
    let noise = 0.02 * size / facecal::experiment::REFERENCE_FACE_CM;
    let copts = CalibrateOptions::for_framework(cm.framework());
    assert_eq!(
        m.length_scale(),
        0.01,
        "the metre rig's inferred length scale"
    );
    let a = run(cm.into(), &r.set, noise, &copts, &[1, 2, 3], 50, None);
    let b = run(m.into(), &r.set, noise * 0.01, &copts, &[1, 2, 3], 50, None);
    assert_same_controls("joint rig", &a, &b, 1e-6);
}

#[test]
fn metre_pca_rig_gives_the_controls_of_the_cm_pca_rig_with_default_options() {
    // The semantic PCA rig's θ is its expression basis S_expr (lengths); the map and the
    // jaw's axis-angle are unitless. Its calibration (L-BFGS on the prior's targets) and
    // fine-tuning (stage 1) run in θ/u; the tolerance is the joint rig's.
    let r = facecal::experiment::builtin_rig("pca", std::path::Path::new("")).unwrap();
    let AnyRig::Pca(cm) = r.rig.clone() else {
        panic!("the experiment's pca rig is a PcaRig")
    };
    let mut m = cm.clone();
    m.scale_units(0.01).unwrap();
    assert_eq!(
        m.length_scale(),
        0.01,
        "the metre rig's inferred length scale"
    );
    // R_m(c) = 0.01·R_cm(c), the jaw included.
    let n = cm.n_controls();
    let c: Vec<f64> = (0..n).map(|j| ((j * 7) % 10) as f64 / 10.0).collect();
    let (vc, vm) = (cm.eval(&c, cm.params()), m.eval(&c, m.params()));
    let worst = vc
        .iter()
        .zip(&vm)
        .map(|(a, b)| (0.01 * a - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-12, "R_m − 0.01·R_cm up to {worst}");
    assert!(m.scale_units(0.0).is_err() && m.scale_units(f64::NAN).is_err());
    // A length scale set from the old unit follows the change.
    let mut set = cm.clone();
    set.inputs_mut().set_length_scale(Some(1.0));
    set.scale_units(0.01).unwrap();
    assert_eq!(set.inputs().length_scale(), Some(0.01));
    let size = facecal::experiment::face_size(&cm, &r.set.resolve(&cm).unwrap());
    let noise = 0.02 * size / facecal::experiment::REFERENCE_FACE_CM;
    let copts = CalibrateOptions::for_framework(cm.framework());
    let a = run(cm.into(), &r.set, noise, &copts, &[1], 8, None);
    let b = run(m.into(), &r.set, noise * 0.01, &copts, &[1], 8, None);
    assert_same_controls("pca rig", &a, &b, 1e-6);
}
