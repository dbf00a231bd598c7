//! Simon-Says calibration of the real ICT-FaceKit rig to a synthetic performer built on it
//! (issue 4): every expression's masked error drops, and tracking a held-out range of motion
//! with the calibrated rig beats the uncalibrated and the naively calibrated rig.
//! Data: `$FACECAL_ICT_DIR`, else `<repo>/../shared/data/ict-facekit`; reported as ignored
//! with that reason when missing (`build.rs`), unless `FACECAL_REQUIRE_DATA=1`, where it fails.

use facecal::calibrate::{align_capture, calibrate, static_points, CalibrateOptions};
use facecal::expressions::ExpressionSet;
use facecal::io::ImportOptions;
use facecal::rig::{Rig, RigExt};
use facecal::synth::{self, Performer, SynthOptions};
use facecal::tracker::bounded::BoundedTracker;
use facecal::tracker::{TrackRequest, Tracker};

mod common;
use common::ict_dir;

#[test]
#[cfg_attr(
    facecal_no_ict,
    ignore = "needs the ICT-FaceKit data (FACECAL_ICT_DIR or ../shared/data/ict-facekit)"
)]
fn ict_calibration() {
    let Some(dir) = ict_dir() else { return };
    let (template, _) = facecal::io::import::import_rig(&dir, &ImportOptions::default()).unwrap();
    let set = ExpressionSet::load("arkit")
        .unwrap()
        .resolve(&template)
        .unwrap();
    let o = SynthOptions {
        seed: 2,
        ..Default::default()
    };
    let perf = Performer::new(&template, None, &o).unwrap();
    let (caps, _) = synth::captures(&template, &perf, &set, &o);
    let mut proper = template.clone();
    let t0 = std::time::Instant::now();
    let rep = calibrate(&mut proper, &set, &caps, &CalibrateOptions::default()).unwrap();
    eprintln!(
        "ICT calibration of {} expressions: {:.2} s",
        set.expressions.len(),
        t0.elapsed().as_secs_f64()
    );
    for (e, r) in set.expressions.iter().zip(&rep.expressions) {
        if e.controls.iter().any(|v| *v != 0.0) {
            assert!(
                r.masked_after < r.masked_before,
                "{}: {} → {}",
                r.name,
                r.masked_before,
                r.masked_after
            );
        }
    }
    let mut naive = template.clone();
    calibrate(&mut naive, &set, &caps, &CalibrateOptions::naive()).unwrap();
    let truth: Vec<Vec<f64>> = synth::range_of_motion(&set, 4, 5)
        .into_iter()
        .step_by(3)
        .collect();
    let frames: Vec<Vec<f64>> = truth.iter().map(|t| perf.geometry(&template, t)).collect();
    let err = |rig: &dyn Rig| -> f64 {
        let theta = rig.params().to_vec();
        let tracker = BoundedTracker::default();
        let prep = tracker.prepare(rig, &theta).unwrap();
        let rest = rig.rest(&theta);
        let fixed = static_points(&set, rig.n_points());
        let mut s = 0.0;
        for (f, t) in frames.iter().zip(&truth) {
            let f = align_capture(f, &rest, fixed.clone()).0;
            let c = prep.track(&TrackRequest::new(&f)).unwrap().controls;
            s += c.iter().zip(t).map(|(a, b)| (a - b).abs()).sum::<f64>() / c.len() as f64;
        }
        s / frames.len() as f64
    };
    let (e0, en, ep) = (err(&template), err(&naive), err(&proper));
    eprintln!("ICT ROM mean |control error|: uncalibrated {e0:.4}, naive {en:.4}, proper {ep:.4}");
    assert!(
        ep < e0 && ep < en,
        "proper {ep}, uncalibrated {e0}, naive {en}"
    );
}
