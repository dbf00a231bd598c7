//! Benches of the skinned MetaHuman-scale joint rig, as `facecal rig synth-joint
//! --metahuman-scale` writes it (174 controls, 814 PSD controls, 870 joints, a skinned
//! 26,719-vertex face, vertex output, a 15 cm face): tracking throughput with the bounded
//! tracker on range-of-motion frames, and one stage-1 fine-tuning step of the calibrated rig
//! over the `metahuman-semantic` expressions (issue 16's goals: ≥ 200 frames/s, < 1 s per step, peak
//! memory < 2 GB). Peak memory (VmHWM) is printed after each bench. The step bench times the
//! first step of a one-step run (a cold start: every capture solved from zero); each sample
//! is a whole `finetune` call (about a minute here). All four default stages (50 + 50 + 50 +
//! 20 steps) are not benched, since criterion needs at least 10 samples: `facecal finetune`
//! on a calibrated rig times them (docs/frameworks.md gives the numbers).
//!
//! `cargo bench --bench metahuman` (about 15 minutes on 2 cores); `-- track` for the tracking
//! bench alone.

/// The allocator of the `facecal` binary (src/main.rs), so the benches time what users run.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod common;

use criterion::{criterion_group, criterion_main, Criterion, SamplingMode};
use facecal::calibrate::{align_all, calibrate, static_points, CalibrateOptions};
use facecal::expressions::ExpressionSet;
use facecal::finetune::FinetuneOptions;
use facecal::rig::{JointOutput, JointRig, Rig, RigExt};
use facecal::synth::joint::{synth_joint_rig, SynthJointOptions};
use facecal::synth::{self, Performer, SynthOptions};
use facecal::track::{track_sequence, SequenceOptions};
use facecal::tracker::bounded::BoundedTracker;
use facecal::tracker::Tracker;

/// The rig of `facecal rig synth-joint --metahuman-scale` (seed 2026, unit scale 10).
fn skinned_rig() -> JointRig {
    let mut o = SynthJointOptions::metahuman_scale();
    o.with_mesh = true;
    o.seed = 2026;
    let mut rig = synth_joint_rig(o).expect("synth");
    rig.set_output(JointOutput::Vertices).expect("vertices");
    rig.scale_units(10.0).expect("units");
    rig
}

fn report_memory(what: &str) {
    if let Some(mb) = common::peak_memory_mb() {
        eprintln!("{what}: peak memory {mb:.0} MB");
    }
}

fn benches(c: &mut Criterion) {
    let rig = skinned_rig();
    let set = ExpressionSet::load("metahuman-semantic")
        .unwrap()
        .resolve(&rig)
        .unwrap();
    let o = SynthOptions {
        seed: 1,
        head_rotation_deg: 0.0,
        head_translation: 0.0,
        ..Default::default()
    };
    let perf = Performer::new(&rig, None, &o).unwrap();
    let theta = rig.params().to_vec();
    let tracker = BoundedTracker::default();
    // 64 frames per sample, the tracker's preparation included (its own bench below).
    let frames: Vec<Vec<f64>> = synth::range_of_motion(&set, 3, 7)
        .into_iter()
        .skip(10)
        .take(64)
        .map(|t| perf.geometry(&rig, &t))
        .collect();
    // As `facecal track --align` runs on mesh captures: the performer's neutral is not the
    // rig's, and without the rigid alignment the controls fit the offset too (≈ 5 frames/s).
    let so = SequenceOptions {
        align: true,
        ..Default::default()
    };
    let mut g = c.benchmark_group("metahuman_skinned");
    g.sample_size(10).sampling_mode(SamplingMode::Flat);
    g.bench_function("prepare_bounded", |b| {
        b.iter(|| tracker.prepare(&rig, &theta).expect("prepare"))
    });
    g.throughput(criterion::Throughput::Elements(frames.len() as u64));
    g.bench_function("track_64_rom_frames_bounded", |b| {
        b.iter(|| track_sequence(&rig, &theta, &tracker, &frames, &so).expect("track"))
    });
    report_memory("track");
    let (caps, _) = synth::captures(&rig, &perf, &set, &o);
    // As a user runs it: `calibrate`, then `finetune` on the calibrated rig.
    let mut cal = rig.clone();
    let co = CalibrateOptions::for_framework(cal.framework());
    calibrate(&mut cal, &set, &caps, &co).expect("calibrate");
    let theta_cal = cal.params().to_vec();
    // `finetune` works on the captures aligned to the calibrated rig's rigid frame (its
    // neutral is the performer's, aligned to the template's).
    let fixed = static_points(&set, cal.n_points());
    let caps = align_all(&caps, &cal.rest(&theta_cal), fixed.as_deref());
    let opts = FinetuneOptions {
        stages: vec![1],
        ..FinetuneOptions::for_framework(rig.framework())
    };
    g.throughput(criterion::Throughput::Elements(1));
    g.bench_function(
        format!(
            "finetune_stage1_per_iteration_{}_expressions",
            set.expressions.len()
        ),
        |b| {
            b.iter_custom(|iters| {
                let d =
                    common::finetune_steps(&cal, &theta_cal, &tracker, &set, &caps, &opts, iters);
                // Outside the timed steps; the peak only grows, so the last line counts.
                report_memory("stage-1 step");
                d
            })
        },
    );
    g.finish();
}

criterion_group! {
    name = metahuman;
    config = Criterion::default()
        .warm_up_time(std::time::Duration::from_millis(1))
        .measurement_time(std::time::Duration::from_secs(1));
    targets = benches
}
criterion_main!(metahuman);
