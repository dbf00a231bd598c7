//! Semantics that hold on performers nobody tuned to (issues 14 and 35): synthetic performers
//! of the default (`hard`) profile — mistakes of every kind in a quarter of the captures, their
//! own versions of the shapes, response curves, correctives — on the demo rig (a random
//! identity) and on the real ICT-FaceKit rig (its shipped identity meshes as neutrals), with
//! capture noise 0.02 relative to a 15 cm face on the Simon-Says captures and the held-out
//! takes. On every seed:
//! - the calibrated rig tracks every held-out take (range of motion, speech, single controls)
//!   with a lower control MAE than the fitted rig (the template's shapes on the captured
//!   neutral);
//! - fine-tuning does not undo it (fine-tuned ≤ calibrated).
//!
//! Over the seeds, the mistakes' c⁺ (Eq. 32, calibrate's default) does not make calibration
//! worse than fitting the captures as asked (`--no-augment`).
//!
//! Printed with `cargo test --release --test quality -- --nocapture`. The ICT tests are reported as
//! ignored without the data (`build.rs`; `FACECAL_REQUIRE_DATA=1` makes that a failure).

mod common;

use facecal::calibrate::CalibrateOptions;
use facecal::experiment::REFERENCE_FACE_CM;
use facecal::experiment::{builtin_rig, face_size, run_trial, SweepRig, TrialOptions};
use facecal::rig::RigExt;

const NOISE_LEVEL: f64 = 0.02;
const SEEDS: [u64; 3] = [1, 2, 3];

/// The trial of `r` on `seed` at [`NOISE_LEVEL`] with the framework's calibration defaults
/// (the performer's identity from `r`'s identities, when it has any).
fn options(r: &SweepRig, seed: u64) -> TrialOptions {
    let rig = r.rig.as_rig();
    let size = face_size(rig, &r.set.resolve(rig).unwrap());
    TrialOptions {
        seed,
        noise: NOISE_LEVEL * size / REFERENCE_FACE_CM,
        identity: (!r.identities.is_empty())
            .then(|| r.identities[seed as usize % r.identities.len()].clone()),
        calibrate: Some(CalibrateOptions::for_framework(rig.framework())),
        // No check here looks at the true or oracle rig (`facecal experiment` reports them).
        skip_references: true,
        ..Default::default()
    }
}

fn trial(
    r: &SweepRig,
    seed: u64,
    augment: bool,
    finetune: bool,
) -> facecal::experiment::TrialResult {
    let mut o = options(r, seed);
    if let Some(cal) = o.calibrate.as_mut() {
        cal.augment = augment;
    }
    o.skip_finetune = !finetune;
    run_trial(&r.rig, &r.set, &o, &|_| {}).unwrap()
}

fn check(r: &SweepRig, seeds: &[u64]) {
    let mae =
        |t: &facecal::experiment::TrialResult, rig: &str| t.mean(rig, |s| s.control_mae).unwrap();
    let (mut sum_aug, mut sum_plain) = (0.0, 0.0);
    for &seed in seeds {
        let t = trial(r, seed, true, true);
        let (fit, cal, ft) = (
            mae(&t, "fitted"),
            mae(&t, "calibrated"),
            mae(&t, "fine-tuned"),
        );
        let plain = mae(&trial(r, seed, false, false), "calibrated");
        eprintln!(
            "{} seed {seed}: control MAE fitted {fit:.5}, calibrated {cal:.5} ({:.3}×), fine-tuned {ft:.5} ({:.3}×), calibrated with --no-augment {plain:.5}; noise σ̂/σ = {:.3}",
            r.name,
            cal / fit,
            ft / fit,
            t.noise_estimate().unwrap().sigma / t.noise
        );
        for take in facecal::experiment::TAKES {
            let m = |rig: &str| t.score(rig, take).unwrap().control_mae;
            assert!(
                m("calibrated") < m("fitted"),
                "{} seed {seed}, {take}: calibrated {} ≥ fitted {}",
                r.name,
                m("calibrated"),
                m("fitted")
            );
        }
        assert!(
            ft <= 1.01 * cal,
            "{} seed {seed}: fine-tuned {ft} > calibrated {cal}",
            r.name
        );
        let est = t.noise_estimate().unwrap().sigma;
        assert!(
            (est / t.noise - 1.0).abs() < 0.1,
            "noise estimate {est} vs {}",
            t.noise
        );
        sum_aug += cal;
        sum_plain += plain;
    }
    assert!(
        sum_aug <= 1.01 * sum_plain,
        "{}: c⁺ for the mistakes found costs on the mean: {sum_aug} vs {sum_plain} without",
        r.name
    );
}

#[test]
fn demo_rig_calibration_and_finetuning_beat_the_fitted_rig() {
    check(
        &builtin_rig("demo", std::path::Path::new("")).unwrap(),
        &SEEDS,
    );
}

#[test]
#[cfg_attr(
    facecal_no_ict,
    ignore = "needs the ICT-FaceKit data (FACECAL_ICT_DIR or ../shared/data/ict-facekit)"
)]
fn ict_calibration_and_finetuning_beat_the_fitted_rig() {
    let Some(dir) = common::ict_dir() else { return };
    check(&builtin_rig("ict", &dir).unwrap(), &SEEDS[..2]);
}

#[test]
fn semantic_pca_calibration_beats_the_fitted_rig_and_keeps_controls_apart() {
    // The prior runs on the PCA rig's linearisation and the rig fits the denoised targets: the
    // calibrated rig must not gain controls a tracker cannot tell apart (an L-BFGS fit to the
    // raw captures can move the columns of co-activated controls identically).
    let r = builtin_rig("pca", std::path::Path::new("")).unwrap();
    for seed in [1, 2] {
        let t = trial(&r, seed, false, false);
        let mae = |rig: &str| t.mean(rig, |s| s.control_mae).unwrap();
        eprintln!(
            "pca seed {seed}: fitted {:.5}, calibrated {:.5}",
            mae("fitted"),
            mae("calibrated"),
        );
        assert!(mae("calibrated") < mae("fitted"));
        let cal = t.calibrated.as_ref().unwrap().as_rig();
        let before = facecal::rig::diagnose::diagnose(r.rig.as_rig(), r.rig.as_rig().params());
        let after = facecal::rig::diagnose::diagnose(cal, cal.params());
        assert!(
            after.len() <= before.len(),
            "calibration made controls indistinguishable: {:?}",
            after.iter().map(|i| &i.message).collect::<Vec<_>>()
        );
    }
}

#[test]
fn semantic_pca_finetuning_lowers_the_held_out_range_of_motion_error() {
    // Every control of the PCA rig is a direction in the shared expression basis S_expr (θ),
    // so no column belongs to a Simon-Says control alone: fine-tuning trains the shared
    // columns. Stages 1-3 only: stage 4 finds no gain here and costs most of the time.
    let r = builtin_rig("pca", std::path::Path::new("")).unwrap();
    let fo = facecal::finetune::FinetuneOptions {
        stages: vec![1, 2, 3],
        ..facecal::finetune::FinetuneOptions::for_framework(r.rig.as_rig().framework())
    };
    let (mut sum_cal, mut sum_ft) = (0.0, 0.0);
    for seed in [1, 2] {
        let mut o = options(&r, seed);
        o.finetune = Some(fo.clone());
        let t = run_trial(&r.rig, &r.set, &o, &|_| {}).unwrap();
        let rom = |rig: &str| {
            t.scores
                .iter()
                .find(|s| s.rig == rig && s.take == "rom")
                .unwrap()
                .control_mae
        };
        let mae = |rig: &str| t.mean(rig, |s| s.control_mae).unwrap();
        eprintln!(
            "pca seed {seed}: range of motion calibrated {:.5}, fine-tuned {:.5}; both takes {:.5} → {:.5}",
            rom("calibrated"),
            rom("fine-tuned"),
            mae("calibrated"),
            mae("fine-tuned")
        );
        assert!(
            rom("fine-tuned") < 0.97 * rom("calibrated"),
            "pca seed {seed}: fine-tuning does not lower the range-of-motion error"
        );
        sum_cal += mae("calibrated");
        sum_ft += mae("fine-tuned");
    }
    assert!(
        sum_ft < sum_cal,
        "pca: fine-tuned {sum_ft} ≥ calibrated {sum_cal}"
    );
}

/// The tracker chosen on the captures (what `calibrate` records by default) on the PCA rig,
/// whose 97 controls share 50 directions: on seeds the choice was never looked at, the
/// calibrated rig tracks the held-out takes with less than 0.8× the error it has with plain
/// `bounded` (`--no-select-tracker`), and stays below the fitted rig (which keeps plain
/// `bounded`).
#[test]
fn the_tracker_chosen_on_the_captures_pays_on_the_semantic_pca_rig() {
    let r = builtin_rig("pca", std::path::Path::new("")).unwrap();
    for seed in [10, 11] {
        let mut o = options(&r, seed);
        o.skip_finetune = true;
        o.select_tracker = false;
        let plain = run_trial(&r.rig, &r.set, &o, &|_| {}).unwrap();
        o.select_tracker = true;
        let chosen = run_trial(&r.rig, &r.set, &o, &|_| {}).unwrap();
        let mae = |t: &facecal::experiment::TrialResult, rig: &str| {
            t.mean(rig, |s| s.control_mae).unwrap()
        };
        let spec = &chosen.tracker_choice.as_ref().unwrap().spec;
        eprintln!(
            "pca seed {seed}: calibrated {:.5} (default tracker) → {:.5} (`{spec}`), fitted {:.5}",
            mae(&plain, "calibrated"),
            mae(&chosen, "calibrated"),
            mae(&chosen, "fitted")
        );
        assert_eq!(mae(&plain, "fitted"), mae(&chosen, "fitted"));
        assert!(
            mae(&chosen, "calibrated") < 0.8 * mae(&plain, "calibrated"),
            "pca seed {seed}: the chosen tracker `{spec}` does not pay"
        );
    }
}

#[test]
fn joint_rig_calibration_beats_the_fitted_rig() {
    // The small joint rig (150 vertices) gains from calibration at this noise only because
    // the neutral is pooled from every capture: the neutral capture alone carries as much
    // noise as each expression, and on so few vertices the prior cannot remove it.
    let r = builtin_rig("joint", std::path::Path::new("")).unwrap();
    for seed in SEEDS {
        let t = trial(&r, seed, false, false);
        let mae = |rig: &str| t.mean(rig, |s| s.control_mae).unwrap();
        let pool = t
            .calibration
            .neutral_pool
            .as_ref()
            .expect("a pooled neutral");
        eprintln!(
            "joint seed {seed}: fitted {:.5}, calibrated {:.5}; neutral pooled from {:.1} captures, σ {:.4} → {:.4}",
            mae("fitted"),
            mae("calibrated"),
            pool.mean_captures,
            t.noise,
            pool.sigma
        );
        assert!(mae("calibrated") < mae("fitted"), "joint seed {seed}");
        assert!(pool.mean_captures > 5.0 && pool.sigma < 0.5 * t.noise);
    }
}

#[test]
#[cfg_attr(
    facecal_no_ict,
    ignore = "needs the ICT-FaceKit data (FACECAL_ICT_DIR or ../shared/data/ict-facekit)"
)]
fn ict_calibrated_with_one_sided_expressions_tracks_speech_better_than_with_arkit() {
    // `arkit` asks for left and right together, so calibration sees only their sum, and never
    // for mouthLeft/Right, mouthDimple, mouthShrug or the gazes, which speech moves one at a
    // time. `arkit-full` isolates each of them. The speech take does not depend on the set
    // (the range of motion ramps the set's expressions), so it compares the two.
    let Some(dir) = common::ict_dir() else { return };
    // `arkit-full` is the ICT rig's default set; `arkit` is the one to compare it with.
    let full = builtin_rig("ict", &dir).unwrap();
    assert_eq!(full.set.name, "arkit-full");
    let mut arkit = full.clone();
    arkit.set = facecal::expressions::ExpressionSet::load("arkit").unwrap();
    let seed = 2;
    let run = |r: &SweepRig| {
        let o = TrialOptions {
            skip_finetune: true,
            rom_frames_per_ramp: 3,
            ..options(r, seed)
        };
        let t = run_trial(&r.rig, &r.set, &o, &|_| {}).unwrap();
        let speech = |rig: &str| t.score(rig, "speech").unwrap().control_mae;
        (
            speech("fitted"),
            speech("calibrated"),
            t.shape_error("calibrated").unwrap() / t.shape_error("fitted").unwrap(),
        )
    };
    let (fit, cal_arkit, _) = run(&arkit);
    let (fit_full, cal_full, shape_full) = run(&full);
    eprintln!(
        "ict seed {seed}, speech control MAE: fitted {fit:.5} ({fit_full:.5} on arkit-full's neutral); calibrated with arkit {cal_arkit:.5} ({:.3}×), with arkit-full {cal_full:.5} ({:.3}×); arkit-full shape error {shape_full:.3}× the fitted rig's",
        cal_arkit / fit,
        cal_full / fit_full
    );
    // The fitted rigs differ only by the neutral capture's noise (the mistakes are drawn
    // first, from the same stream).
    assert!(
        (fit_full / fit - 1.0).abs() < 0.05,
        "fitted {fit_full} vs {fit}"
    );
    assert!(
        cal_full < 0.7 * fit_full,
        "arkit-full {cal_full} vs fitted {fit_full}"
    );
    assert!(
        cal_full < 0.8 * cal_arkit,
        "arkit-full {cal_full} vs arkit {cal_arkit}"
    );
    assert!(
        shape_full < 0.5,
        "shape error {shape_full}× the fitted rig's"
    );
}
