//! Pipeline benchmarks on the real ICT-FaceKit rig (skipped when the data is missing):
//! calibration of the 22 `arkit` captures and of the 50 `arkit-full` ones (the ICT rig's
//! default set) (noise estimate, the prior's λ search and solve, the neutral), one stage-1
//! fine-tuning iteration over the 22 (a whole `finetune` call, and the optimiser step alone),
//! all four stages with the default settings on either set, and tracking frames with the
//! bounded tracker.

/// The allocator of the `facecal` binary (src/main.rs), so the benches time what users run.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod common;

use criterion::{criterion_group, criterion_main, Criterion};
use facecal::calibrate::{align_all, calibrate, static_points, CalibrateOptions};
use facecal::expressions::ExpressionSet;
use facecal::finetune::{finetune, FinetuneOptions};
use facecal::io::ImportOptions;
use facecal::rig::RigExt;
use facecal::synth::{self, Performer, SynthOptions};
use facecal::track::{track_sequence, SequenceOptions};
use facecal::tracker::bounded::BoundedTracker;
use std::path::PathBuf;

type Prepared = (
    facecal::rig::BlendshapeRig,
    facecal::rig::BlendshapeRig,
    Vec<f64>,
    facecal::expressions::ResolvedSet,
    Captures,
    Vec<Vec<f64>>,
);

/// The captures as synthesised (calibration aligns them itself) and aligned to the
/// calibrated rig's rigid frame (what `finetune` works on).
struct Captures {
    raw: Vec<Vec<f64>>,
    aligned: Vec<Vec<f64>>,
}

/// The ICT rig calibrated to a seed-2 performer's captures of the expression set `set_name`,
/// the captures, and 128 range-of-motion frames of the performer (None without the data).
/// The calibrated rig's neutral is the performer's, aligned to the template, so captures and
/// frames are put into its rigid frame, as `finetune` and `track --align` do: unaligned, the
/// tracker sees a rigid offset, and the four stages start from a Simon-Says control error of
/// 21.7 (against 0.27 aligned) on `arkit-full`.
fn calibrated_ict(set_name: &str) -> Option<Prepared> {
    let dir = std::env::var_os("FACECAL_ICT_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/ict-facekit")
        });
    if !dir.join("generic_neutral_mesh.obj").is_file() {
        eprintln!("SKIPPED: ICT data not found at {}", dir.display());
        return None;
    }
    let (template, _) =
        facecal::io::import::import_rig(&dir, &ImportOptions::default()).expect("import");
    let set = ExpressionSet::load(set_name)
        .unwrap()
        .resolve(&template)
        .unwrap();
    let o = SynthOptions {
        seed: 2,
        head_rotation_deg: 0.0,
        head_translation: 0.0,
        ..Default::default()
    };
    let perf = Performer::new(&template, None, &o).unwrap();
    let (caps, _) = synth::captures(&template, &perf, &set, &o);
    let mut rig = template.clone();
    calibrate(&mut rig, &set, &caps, &CalibrateOptions::default()).unwrap();
    let set = ExpressionSet::load(set_name)
        .unwrap()
        .resolve(&rig)
        .unwrap();
    let theta = rig.params().to_vec();
    let truth: Vec<Vec<f64>> = synth::range_of_motion(&set, 3, 7)
        .into_iter()
        .take(128)
        .collect();
    let frames: Vec<Vec<f64>> = truth.iter().map(|t| perf.geometry(&template, t)).collect();
    let rest = rig.rest(&theta);
    let fixed = static_points(&set, rig.n_points());
    let caps = Captures {
        aligned: align_all(&caps, &rest, fixed.as_deref()),
        raw: caps,
    };
    let frames = align_all(&frames, &rest, fixed.as_deref());
    Some((template, rig, theta, set, caps, frames))
}

fn benches(c: &mut Criterion) {
    for (set_name, bench) in [
        ("arkit", "calibrate_ict_22_expressions"),
        ("arkit-full", "calibrate_ict_50_expressions"),
    ] {
        let Some((template, _, _, _, caps, _)) = calibrated_ict(set_name) else {
            return;
        };
        let set0 = ExpressionSet::load(set_name)
            .unwrap()
            .resolve(&template)
            .unwrap();
        c.bench_function(bench, |b| {
            b.iter(|| {
                let mut r = template.clone();
                calibrate(&mut r, &set0, &caps.raw, &CalibrateOptions::default())
                    .expect("calibrate")
            })
        });
    }
    let Some((_, rig, theta, set, caps, frames)) = calibrated_ict("arkit") else {
        return;
    };
    let caps = caps.aligned;
    let tracker = BoundedTracker::default();
    let opts = FinetuneOptions {
        stages: vec![1],
        ..FinetuneOptions::default()
    }
    .with_iterations(1);
    c.bench_function("finetune_stage1_one_iteration_ict_22_expressions", |b| {
        b.iter(|| finetune(&rig, &theta, &tracker, &set, &caps, &opts).expect("finetune"))
    });
    // One stage-1 step alone: the time between the optimiser's observer calls at step 0 (after
    // c⁺, the error evaluations and the first objective evaluation) and step k, over k steps.
    c.bench_function("finetune_stage1_per_iteration_ict_22_expressions", |b| {
        b.iter_custom(|iters| {
            let o = FinetuneOptions {
                stages: vec![1],
                ..FinetuneOptions::default()
            };
            common::finetune_steps(&rig, &theta, &tracker, &set, &caps, &o, iters)
        })
    });
    c.bench_function("track_128_frames_ict_bounded", |b| {
        b.iter(|| {
            track_sequence(&rig, &theta, &tracker, &frames, &SequenceOptions::default())
                .expect("track")
        })
    });
    landmarks(c, &rig, &theta, &frames);
}

/// The landmark tracker on ICT's 68 landmarks: 128 range-of-motion frames as 3D points and
/// as pixels through the synthetic camera (`synth::view::default_view`), the latter also
/// with a head pose solved per frame (`track --align`).
fn landmarks(
    c: &mut Criterion,
    rig: &facecal::rig::BlendshapeRig,
    theta: &[f64],
    frames: &[Vec<f64>],
) {
    use facecal::rig::LandmarkRig;
    let dir = std::env::var_os("FACECAL_ICT_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/ict-facekit")
        });
    let (_, report) =
        facecal::io::import::import_rig(&dir, &ImportOptions::default()).expect("import");
    let (set, cam) = synth::view::default_view(rig, theta, report.landmarks);
    let tracker = BoundedTracker::default();
    let o = SequenceOptions::default();
    let three = LandmarkRig::new(rig, theta, set.clone(), None).expect("3D view");
    let pts: Vec<Vec<f64>> = frames.iter().map(|f| three.observe(f)).collect();
    c.bench_function("track_128_frames_ict_68_landmarks_3d", |b| {
        b.iter(|| track_sequence(&three, theta, &tracker, &pts, &o).expect("track"))
    });
    let two = LandmarkRig::new(rig, theta, set, Some(cam)).expect("2D view");
    let px: Vec<Vec<f64>> = frames.iter().map(|f| two.observe(f)).collect();
    c.bench_function("track_128_frames_ict_68_landmarks_2d", |b| {
        b.iter(|| track_sequence(&two, theta, &tracker, &px, &o).expect("track"))
    });
    c.bench_function("track_128_frames_ict_68_landmarks_2d_head_pose", |b| {
        b.iter(|| {
            facecal::track::track_landmark_sequence(&two, theta, &tracker, &px, &o, &|| {})
                .expect("track")
        })
    });
}

/// All four stages with the default settings (Section 5.5) on the 22 `arkit` captures and on
/// the 50 `arkit-full` ones: a run takes 30-60 s, so criterion's minimum of 10 samples of one
/// run each (5-10 minutes a set).
fn four_stages(c: &mut Criterion) {
    let tracker = BoundedTracker::default();
    let mut g = c.benchmark_group("finetune_four_stages");
    g.sample_size(10)
        .warm_up_time(std::time::Duration::from_millis(1))
        .measurement_time(std::time::Duration::from_secs(1));
    for (set_name, bench) in [
        ("arkit", "ict_22_expressions_default_settings"),
        ("arkit-full", "ict_50_expressions_default_settings"),
    ] {
        let Some((_, rig, theta, set, caps, _)) = calibrated_ict(set_name) else {
            return;
        };
        let caps = caps.aligned;
        g.bench_function(bench, |b| {
            b.iter(|| {
                finetune(
                    &rig,
                    &theta,
                    &tracker,
                    &set,
                    &caps,
                    &FinetuneOptions::default(),
                )
                .expect("finetune")
            })
        });
    }
    g.finish();
}

criterion_group! {
    name = pipeline;
    config = Criterion::default().sample_size(10).measurement_time(std::time::Duration::from_secs(8));
    targets = benches
}
criterion_group! {
    name = pipeline_long;
    config = Criterion::default();
    targets = four_stages
}
criterion_main!(pipeline, pipeline_long);
