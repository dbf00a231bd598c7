//! Benches of the joint (MetaHuman-scale, Section 5.1) and PCA (FLAME-size, Section 6.3)
//! frameworks: eval, ∂R/∂c, and one θ-VJP (restricted to a per-expression subset for the
//! joint rig: the cost of one fine-tuning step per expression); and issue 7's goals: one
//! stage-1 fine-tuning iteration over the `metahuman-semantic` expressions and tracking
//! throughput with the bounded tracker, for both frameworks.

/// The allocator of the `facecal` binary (src/main.rs), so the benches time what users run.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

mod common;

use criterion::{criterion_group, criterion_main, Criterion};
use facecal::expressions::ExpressionSet;
use facecal::finetune::{finetune, FinetuneOptions};
use facecal::rig::{JointOutput, PcaParams, PcaRig, Rig, RigExt};
use facecal::synth::flame::{synth_flame, synth_semantic_map};
use facecal::synth::joint::{synth_joint_rig, SynthJointOptions, METAHUMAN_CONTROLS};
use facecal::synth::{self, Performer, SynthOptions};
use facecal::track::{track_sequence, SequenceOptions};
use facecal::tracker::bounded::BoundedTracker;

/// One stage-1 fine-tuning iteration over the `metahuman-semantic` expressions (captures of a
/// synthetic performer, no head motion) and tracking 128 range-of-motion frames.
fn pipeline(c: &mut Criterion, tag: &str, rig: &dyn Rig) {
    let set = ExpressionSet::load("metahuman-semantic")
        .unwrap()
        .resolve(rig)
        .unwrap();
    let o = SynthOptions {
        seed: 2,
        head_rotation_deg: 0.0,
        head_translation: 0.0,
        ..Default::default()
    };
    let perf = Performer::new(rig, None, &o).unwrap();
    let (caps, _) = synth::captures(rig, &perf, &set, &o);
    let theta = rig.params().to_vec();
    let tracker = BoundedTracker::default();
    let opts = FinetuneOptions {
        stages: vec![1],
        ..FinetuneOptions::for_framework(rig.framework())
    }
    .with_iterations(1);
    c.bench_function(
        &format!(
            "{tag}_finetune_stage1_one_iteration_{}_expressions",
            set.expressions.len()
        ),
        |b| b.iter(|| finetune(rig, &theta, &tracker, &set, &caps, &opts).expect("finetune")),
    );
    // One stage-1 optimiser step alone (issue 7's "one fine-tuning iteration").
    c.bench_function(
        &format!(
            "{tag}_finetune_stage1_per_iteration_{}_expressions",
            set.expressions.len()
        ),
        |b| {
            b.iter_custom(|iters| {
                let o = FinetuneOptions {
                    stages: vec![1],
                    ..FinetuneOptions::for_framework(rig.framework())
                };
                common::finetune_steps(rig, &theta, &tracker, &set, &caps, &o, iters)
            })
        },
    );
    let frames: Vec<Vec<f64>> = synth::range_of_motion(&set, 3, 7)
        .into_iter()
        .take(128)
        .map(|t| perf.geometry(rig, &t))
        .collect();
    c.bench_function(&format!("{tag}_track_128_frames_bounded"), |b| {
        b.iter(|| {
            track_sequence(rig, &theta, &tracker, &frames, &SequenceOptions::default())
                .expect("track")
        })
    });
}

fn joint(c: &mut Criterion) {
    let mut opts = SynthJointOptions::metahuman_scale();
    opts.with_mesh = true;
    let mut rig = synth_joint_rig(opts).unwrap();
    // As `facecal rig synth-joint`: a 15 cm face (the trackers' defaults expect cm).
    rig.scale_units(10.0).unwrap();
    // DOF output, as the paper's implementation (the skinned output's LM tracker forms a dense
    // 80,157 × 174 ∂R/∂c per step and is far slower; see docs/frameworks.md).
    pipeline(c, "joint_Dofs", &rig);
    let mut ctl = vec![0.0; rig.n_controls()];
    for n in [
        "mouthFunnelUL",
        "mouthFunnelUR",
        "mouthFunnelDL",
        "mouthFunnelDR",
        "jawOpen",
    ] {
        ctl[rig.control_index(n).unwrap()] = 0.8;
    }
    for output in [JointOutput::Dofs, JointOutput::Vertices] {
        rig.set_output(output).unwrap();
        let theta = rig.params().to_vec();
        let sub = rig.active_param_blocks(&ctl);
        let lam: Vec<f64> = (0..rig.n_outputs()).map(|i| (i as f64).sin()).collect();
        let tag = format!("joint_{output:?}");
        c.bench_function(&format!("{tag}_eval"), |b| {
            b.iter(|| rig.eval(&ctl, &theta))
        });
        c.bench_function(&format!("{tag}_jacobian_c"), |b| {
            b.iter(|| rig.jacobian_c(&ctl, &theta))
        });
        c.bench_function(&format!("{tag}_vjp_theta_subset_{}", sub.len()), |b| {
            b.iter(|| rig.vjp_theta(&ctl, &theta, &lam, Some(&sub)))
        });
    }
}

fn pca(c: &mut Criterion) {
    let mut model = synth_flame(1, 5023, 10, 400);
    // To cm, as `facecal rig import` does with a FLAME model in metres.
    for x in model
        .v_template
        .iter_mut()
        .chain(model.shapedirs.iter_mut())
    {
        *x *= 100.0;
    }
    let mut names: Vec<String> = METAHUMAN_CONTROLS[..97]
        .iter()
        .map(|s| s.to_string())
        .collect();
    names.extend((0..25).map(|k| format!("extra{k}")));
    assert_eq!(names.len(), 122);
    let b = synth_semantic_map(&names, 400, 2);
    let ctl: Vec<f64> = (0..122)
        .map(|j| if j % 5 == 0 { 0.5 } else { 0.0 })
        .collect();
    for kind in [PcaParams::Expr, PcaParams::Both] {
        let rig = PcaRig::from_flame(&model, &b, None, names.clone(), &[0.1; 10], kind).unwrap();
        if kind == PcaParams::Both {
            pipeline(c, &format!("pca_{kind:?}_P{}", rig.n_params()), &rig);
        }
        let theta = rig.params().to_vec();
        let lam: Vec<f64> = (0..rig.n_outputs()).map(|i| (i as f64).sin()).collect();
        let tag = format!("pca_{kind:?}_P{}", rig.n_params());
        c.bench_function(&format!("{tag}_eval"), |bb| {
            bb.iter(|| rig.eval(&ctl, &theta))
        });
        c.bench_function(&format!("{tag}_jacobian_c"), |bb| {
            bb.iter(|| rig.jacobian_c(&ctl, &theta))
        });
        c.bench_function(&format!("{tag}_vjp_theta"), |bb| {
            bb.iter(|| rig.vjp_theta(&ctl, &theta, &lam, None))
        });
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10).measurement_time(std::time::Duration::from_secs(3));
    targets = joint, pca
}
criterion_main!(benches);
