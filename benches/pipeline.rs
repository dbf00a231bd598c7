//! Pipeline benchmarks on the real ICT-FaceKit rig (skipped when the data is missing):
//! one stage-1 fine-tuning iteration over the 22 `arkit` expressions, and tracking frames
//! with the bounded tracker (issue 5's performance goals).

use criterion::{criterion_group, criterion_main, Criterion};
use facecal::calibrate::{calibrate, CalibrateOptions};
use facecal::expressions::ExpressionSet;
use facecal::finetune::{finetune, FinetuneOptions};
use facecal::io::ImportOptions;
use facecal::rig::Rig;
use facecal::synth::{self, Performer, SynthOptions};
use facecal::track::{track_sequence, SequenceOptions};
use facecal::tracker::bounded::BoundedTracker;
use std::path::PathBuf;

fn benches(c: &mut Criterion) {
    let dir = std::env::var_os("FACECAL_ICT_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/ict-facekit")
        });
    if !dir.join("generic_neutral_mesh.obj").is_file() {
        eprintln!("SKIPPED: ICT data not found at {}", dir.display());
        return;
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
    let tracker = BoundedTracker::default();
    let opts = FinetuneOptions {
        stages: vec![1],
        ..FinetuneOptions::default()
    }
    .with_iterations(1);
    c.bench_function("finetune_stage1_one_iteration_ict_22_expressions", |b| {
        b.iter(|| finetune(&rig, &theta, &tracker, &set, &caps, &opts).expect("finetune"))
    });
    let truth: Vec<Vec<f64>> = synth::range_of_motion(&set, 3, 7)
        .into_iter()
        .take(128)
        .collect();
    let frames: Vec<Vec<f64>> = truth.iter().map(|t| perf.geometry(&template, t)).collect();
    c.bench_function("track_128_frames_ict_bounded", |b| {
        b.iter(|| {
            track_sequence(&rig, &theta, &tracker, &frames, &SequenceOptions::default())
                .expect("track")
        })
    });
}

criterion_group! {
    name = pipeline;
    config = Criterion::default().sample_size(10).measurement_time(std::time::Duration::from_secs(8));
    targets = benches
}
criterion_main!(pipeline);
