//! Pipeline benchmarks on the real ICT-FaceKit rig (skipped when the data is missing):
//! calibration of the 22 `arkit` captures (noise estimate, the prior's λ search and solve, the
//! neutral), one stage-1 fine-tuning iteration over them (a whole `finetune` call, and the
//! optimiser step alone), all four stages with the default settings, and tracking frames with
//! the bounded tracker.

/// The allocator of the `facecal` binary (src/main.rs), so the benches time what users run.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod common;

use criterion::{criterion_group, criterion_main, Criterion};
use facecal::calibrate::{calibrate, CalibrateOptions};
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
    Vec<Vec<f64>>,
    Vec<Vec<f64>>,
);

/// The ICT rig calibrated to a seed-2 performer's 22 `arkit` captures, the captures, and 128
/// range-of-motion frames of the performer (None without the data).
fn calibrated_ict() -> Option<Prepared> {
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
    let set = ExpressionSet::load("arkit")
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
    let set = ExpressionSet::load("arkit").unwrap().resolve(&rig).unwrap();
    let theta = rig.params().to_vec();
    let truth: Vec<Vec<f64>> = synth::range_of_motion(&set, 3, 7)
        .into_iter()
        .take(128)
        .collect();
    let frames: Vec<Vec<f64>> = truth.iter().map(|t| perf.geometry(&template, t)).collect();
    Some((template, rig, theta, set, caps, frames))
}

fn benches(c: &mut Criterion) {
    let Some((template, rig, theta, set, caps, frames)) = calibrated_ict() else {
        return;
    };
    let set0 = ExpressionSet::load("arkit")
        .unwrap()
        .resolve(&template)
        .unwrap();
    c.bench_function("calibrate_ict_22_expressions", |b| {
        b.iter(|| {
            let mut r = template.clone();
            calibrate(&mut r, &set0, &caps, &CalibrateOptions::default()).expect("calibrate")
        })
    });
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
}

/// All four stages with the default settings (Section 5.5): one run takes about a minute, so
/// criterion's minimum of 10 samples of one run each (about 10 minutes).
fn four_stages(c: &mut Criterion) {
    let Some((_, rig, theta, set, caps, _)) = calibrated_ict() else {
        return;
    };
    let tracker = BoundedTracker::default();
    let mut g = c.benchmark_group("finetune_four_stages");
    g.sample_size(10)
        .warm_up_time(std::time::Duration::from_millis(1))
        .measurement_time(std::time::Duration::from_secs(1));
    g.bench_function("ict_22_expressions_default_settings", |b| {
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
