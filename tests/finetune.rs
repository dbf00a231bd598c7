//! Tracker fine-tuning on a synthetic performer the linear rig cannot reproduce (nonlinear
//! responses, correctives, mixing): each stage lowers the Simon-Says control error, and the
//! fine-tuned tracking rig tracks a held-out range of motion better than the calibrated rig
//! while the geometry error through θ_R grows by less than 10%.

use facecal::calibrate::{align_capture, calibrate, static_points, CalibrateOptions};
use facecal::expressions::ExpressionSet;
use facecal::finetune::{finetune, FinetuneOptions};
use facecal::rig::demo::demo_rig;
use facecal::rig::Rig;
use facecal::synth::{self, Performer, SynthOptions};
use facecal::tracker::bounded::BoundedTracker;
use facecal::tracker::{TrackRequest, Tracker};

#[test]
fn stages_improve_and_held_out_rom_tracks_better() {
    let template = demo_rig();
    let set = ExpressionSet::load("arkit")
        .unwrap()
        .resolve(&template)
        .unwrap();
    let o = SynthOptions {
        seed: 11,
        ..Default::default()
    };
    let perf = Performer::new(&template, None, &o).unwrap();
    let (caps, _) = synth::captures(&template, &perf, &set, &o);
    let mut rig = template.clone();
    calibrate(&mut rig, &set, &caps, &CalibrateOptions::default()).unwrap();
    let set = ExpressionSet::load("arkit").unwrap().resolve(&rig).unwrap();
    let theta_r = rig.params().to_vec();
    let rest = rig.rest(&theta_r);
    let fixed = static_points(&set, rig.n_points());
    let aligned: Vec<Vec<f64>> = caps
        .iter()
        .map(|c| align_capture(c, &rest, fixed.clone()).0)
        .collect();
    let tracker = BoundedTracker::default();
    let opts = FinetuneOptions {
        n_spurious: 8,
        ..FinetuneOptions::default()
    }
    .with_iterations(15);
    let (theta_t, rep) = finetune(&rig, &theta_r, &tracker, &set, &aligned, &opts).unwrap();
    for s in &rep.stages {
        eprintln!(
            "stage {}: total control error {:.4} → {:.4}; loss {:?}",
            s.stage,
            s.before.total(),
            s.after.total(),
            &s.loss[..s.loss.len().min(6)]
        );
        assert!(
            s.after.total() <= s.before.total() + 1e-12,
            "stage {} got worse",
            s.stage
        );
    }
    let first = rep.stages.first().unwrap().before.total();
    let last = rep.stages.last().unwrap().after.total();
    assert!(
        last < 0.9 * first,
        "fine-tuning should lower the Simon-Says control error: {first} → {last}"
    );

    // Held-out ROM.
    let truth = synth::range_of_motion(&set, 21, 7);
    let frames: Vec<Vec<f64>> = truth
        .iter()
        .map(|t| align_capture(&perf.geometry(&template, t), &rest, fixed.clone()).0)
        .collect();
    let track_err = |theta: &[f64]| -> (f64, f64) {
        let prep = tracker.prepare(&rig, theta).unwrap();
        let (mut ce, mut ge) = (0.0, 0.0);
        for (f, t) in frames.iter().zip(&truth) {
            let c = prep.track(&TrackRequest::new(f)).unwrap().controls;
            ce += c.iter().zip(t).map(|(a, b)| (a - b).abs()).sum::<f64>() / c.len() as f64;
            let v = rig.eval(&c, &theta_r);
            ge +=
                v.iter().zip(f).map(|(a, b)| (a - b).powi(2)).sum::<f64>() / rig.n_points() as f64;
        }
        (ce / frames.len() as f64, (ge / frames.len() as f64).sqrt())
    };
    let (c_cal, g_cal) = track_err(&theta_r);
    let (c_ft, g_ft) = track_err(&theta_t);
    eprintln!("ROM control error: calibrated {c_cal:.4}, fine-tuned {c_ft:.4}; geometry RMS {g_cal:.4} → {g_ft:.4}");
    assert!(c_ft < c_cal, "fine-tuned {c_ft} vs calibrated {c_cal}");
    assert!(
        g_ft < 1.1 * g_cal,
        "geometry error grew from {g_cal} to {g_ft}"
    );
}
