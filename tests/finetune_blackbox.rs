//! Fine-tuning through trackers without an exact derivative: the example black box (Broyden
//! estimates of ∂v̂/∂θ, no stage 1, Section 6.2) and the paper's L-BFGS tracker (both sources).

use facecal::calibrate::{align_all, calibrate, static_points, CalibrateOptions};
use facecal::expressions::ExpressionSet;
use facecal::finetune::{finetune, FinetuneOptions};
use facecal::implicit::broyden::Directions;
use facecal::implicit::Dvhat;
use facecal::rig::demo::demo_rig;
use facecal::rig::RigExt;
use facecal::synth::{self, Performer, SynthOptions};
use std::path::Path;

fn setup() -> (
    facecal::rig::BlendshapeRig,
    facecal::expressions::ResolvedSet,
    Vec<Vec<f64>>,
) {
    let template = demo_rig();
    let set = ExpressionSet::load("game-character")
        .unwrap()
        .resolve(&template)
        .unwrap();
    let o = SynthOptions {
        seed: 4,
        mistakes: synth::MistakeOptions::none(),
        ..Default::default()
    };
    let perf = Performer::new(&template, None, &o).unwrap();
    let (caps, _) = synth::captures(&template, &perf, &set, &o);
    let mut rig = template.clone();
    calibrate(&mut rig, &set, &caps, &CalibrateOptions::default()).unwrap();
    let set = ExpressionSet::load("game-character")
        .unwrap()
        .resolve(&rig)
        .unwrap();
    let rest = rig.rest(rig.params());
    let fixed = static_points(&set, rig.n_points());
    let aligned = align_all(&caps, &rest, fixed.as_deref());
    (rig, set, aligned)
}

#[test]
fn finetune_through_the_black_box_with_broyden() {
    let (rig, set, caps) = setup();
    let spec = format!(
        "external?timeout=30:{}",
        env!("CARGO_BIN_EXE_facecal-blackbox-tracker")
    );
    let tracker = facecal::tracker::tracker_from_spec(&spec).unwrap();
    let opts = FinetuneOptions {
        n_spurious: 2,
        stages: vec![1, 2, 3],
        ..FinetuneOptions::default()
    }
    .with_iterations(4);
    let theta_r = rig.params().to_vec();
    let (theta_t, rep) = finetune(&rig, &theta_r, tracker.as_ref(), &set, &caps, &opts).unwrap();
    assert!(
        rep.stages.iter().all(|s| s.stage != 1),
        "stage 1 must be skipped for a black box"
    );
    assert_eq!(rep.stages.len(), 2);
    for s in &rep.stages {
        assert!(s.after.total() <= s.before.total() + 1e-12);
        assert!(!s.loss.is_empty());
    }
    assert!(theta_t.iter().all(|x| x.is_finite()));
}

#[test]
fn finetune_with_the_lbfgs_tracker_both_sources() {
    let (rig, set, caps) = setup();
    let tracker = facecal::tracker::tracker_from_spec("lbfgs").unwrap();
    let theta_r = rig.params().to_vec();
    for dv in [Dvhat::None, Dvhat::Broyden(Directions::SteepestDescent)] {
        let opts = FinetuneOptions {
            n_spurious: 2,
            stages: vec![1, 2],
            dvhat: Some(dv.clone()),
            ..FinetuneOptions::default()
        }
        .with_iterations(3);
        let (_, rep) = finetune(&rig, &theta_r, tracker.as_ref(), &set, &caps, &opts).unwrap();
        assert_eq!(rep.stages.len(), 2, "{dv:?}");
        for s in &rep.stages {
            assert!(s.after.total() <= s.before.total() + 1e-12, "{dv:?}");
        }
    }
    // An exact derivative cannot be asked of an inexact tracker.
    let opts = FinetuneOptions {
        dvhat: Some(Dvhat::Exact),
        ..FinetuneOptions::default()
    };
    assert!(finetune(&rig, &theta_r, tracker.as_ref(), &set, &caps, &opts).is_err());
}

/// `facecal finetune` through a black box that crashes once, then works (issue 18): the run
/// recovers (the failed batch is retried expression by expression on a fresh process) and
/// writes the tracking rig; the crash happened (its marker exists).
#[test]
fn cli_finetune_survives_a_black_box_that_crashes_once() {
    let dir = tempfile::tempdir().unwrap();
    let p = |s: &str| dir.path().join(s).to_str().unwrap().to_string();
    let run = |args: &[&str]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_facecal"))
            .args(args)
            .output()
            .unwrap();
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(o.status.success(), "{args:?}: {text}");
        text
    };
    run(&["rig", "demo", "-o", &p("demo.rig")]);
    run(&[
        "synth",
        "performer",
        "--rig",
        &p("demo.rig"),
        "--expressions",
        "game-character",
        "--seed",
        "2",
        "--no-mistakes",
        "-o",
        &p("perf"),
    ]);
    let marker = p("crashed");
    let spec = format!(
        "external?timeout=30:{} --crash-once {marker}",
        env!("CARGO_BIN_EXE_facecal-blackbox-tracker")
    );
    let text = run(&[
        "finetune",
        "--rig",
        &p("demo.rig"),
        "--captures",
        &p("perf/captures"),
        "--expressions",
        "game-character",
        "--tracker",
        &spec,
        "--stages",
        "2",
        "--iterations",
        "2",
        "-o",
        &p("track.rig"),
    ]);
    assert!(Path::new(&marker).exists(), "the black box never crashed");
    assert!(Path::new(&p("track.rig")).is_file(), "{text}");
    assert!(text.contains("stage 2"), "{text}");
    assert!(
        text.contains("retrying"),
        "the retry is not reported: {text}"
    );
}
