//! Benches of the joint (MetaHuman-scale, Section 5.1) and PCA (FLAME-size, Section 6.3)
//! frameworks: eval, ∂R/∂c, and one θ-VJP (restricted to a per-expression subset for the
//! joint rig: the cost of one fine-tuning step per expression).

use criterion::{criterion_group, criterion_main, Criterion};
use facecal::rig::joint::METAHUMAN_CONTROLS;
use facecal::rig::pca::{synth_flame, synth_semantic_map};
use facecal::rig::{synth_joint_rig, JointOutput, PcaParams, PcaRig, Rig, SynthJointOptions};

fn joint(c: &mut Criterion) {
    let mut opts = SynthJointOptions::metahuman_scale();
    opts.with_mesh = true;
    let mut rig = synth_joint_rig(opts).unwrap();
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
    let model = synth_flame(1, 5023, 10, 100);
    let mut names: Vec<String> = METAHUMAN_CONTROLS[..97]
        .iter()
        .map(|s| s.to_string())
        .collect();
    names.extend((0..25).map(|k| format!("extra{k}")));
    assert_eq!(names.len(), 122);
    let b = synth_semantic_map(&names, 100, 2);
    let ctl: Vec<f64> = (0..122)
        .map(|j| if j % 5 == 0 { 0.5 } else { 0.0 })
        .collect();
    for kind in [PcaParams::Expr, PcaParams::Both] {
        let rig = PcaRig::from_flame(&model, &b, None, names.clone(), &[0.1; 10], kind).unwrap();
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
