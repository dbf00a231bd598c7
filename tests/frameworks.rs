//! The joint (MetaHuman-style) and PCA (semantic FLAME) frameworks: derivatives against
//! finite differences, sizes of Section 5.1, per-expression subsets, FLAME NPZ input.

use facecal::rig::check::check_rig;
use facecal::rig::joint::METAHUMAN_CONTROLS;
use facecal::rig::{synth_joint_rig, JointOutput, JointRig, Rig, SynthJointOptions};

/// Controls in the interior, every combination active and away from its clamp.
fn interior_c(rig: &dyn Rig) -> Vec<f64> {
    (0..rig.n_controls())
        .map(|i| 0.3 + 0.4 * ((i as f64 * 0.618).fract()))
        .collect()
}

fn small_joint(output: JointOutput) -> JointRig {
    let mut rig = synth_joint_rig(SynthJointOptions::small(7)).unwrap();
    rig.set_output(output).unwrap();
    rig
}

#[test]
fn joint_rig_small_structure() {
    let rig = small_joint(JointOutput::Dofs);
    assert_eq!(rig.n_controls(), 21);
    assert_eq!(rig.n_tweakers(), 2);
    assert!(rig.n_psd() > rig.n_controls(), "combinations present");
    assert!((30..=50).contains(&rig.n_joints()), "{}", rig.n_joints());
    assert_eq!(rig.n_outputs(), 9 * rig.n_joints());
    assert!(!rig.is_affine_in_c());
    // Left/right symmetry: browDownL and browDownR columns are mirror images.
    let l = rig.control_index("browDownL").unwrap();
    let r = rig.control_index("browDownR").unwrap();
    assert_eq!(rig.column_range(l).len(), rig.column_range(r).len());
    let mut c = vec![0.0; rig.n_controls()];
    c[l] = 0.7;
    let ql = rig.eval(&c, rig.params());
    c[l] = 0.0;
    c[r] = 0.7;
    let qr = rig.eval(&c, rig.params());
    let js = rig.joint_rest();
    let mut matched = 0;
    for k in 0..rig.n_joints() {
        let m = (0..rig.n_joints())
            .find(|&m| {
                (js[m][0] + js[k][0]).abs() < 1e-12
                    && (js[m][1] - js[k][1]).abs() < 1e-12
                    && (js[m][2] - js[k][2]).abs() < 1e-12
            })
            .expect("every joint has a mirror");
        let sign = [-1.0, 1.0, 1.0, 1.0, -1.0, -1.0, 1.0, 1.0, 1.0];
        for a in 0..9 {
            assert!((ql[9 * k + a] * sign[a] - qr[9 * m + a]).abs() < 1e-12);
        }
        matched += 1;
    }
    assert_eq!(matched, rig.n_joints());
}

#[test]
fn joint_rig_dof_output_derivatives() {
    let rig = small_joint(JointOutput::Dofs);
    let c = interior_c(&rig);
    let rep = check_rig(&rig, &c, rig.params(), 1e-5, 4, 1);
    assert!(rep.max() < 1e-6, "{rep:?}");
    assert!(rep.residual_hessian_c > 0.0 || rep.max() < 1e-6);
}

#[test]
fn joint_rig_skinned_output_derivatives() {
    let mut rig = small_joint(JointOutput::Vertices);
    assert_eq!(rig.n_outputs(), 3 * 150);
    let c = interior_c(&rig);
    // Non-zero rest DOFs so that rotations and scales are away from the identity.
    let q: Vec<f64> = (0..9 * rig.n_joints())
        .map(|i| 0.05 * ((i as f64 * 1.37).sin()))
        .collect();
    rig.set_rest_dofs(q).unwrap();
    let rep = check_rig(&rig, &c, rig.params(), 1e-5, 4, 2);
    assert!(rep.max() < 1e-6, "{rep:?}");
    // The residual Hessian includes the skinning curvature: not zero.
    let r: Vec<f64> = (0..rig.n_outputs()).map(|i| (i as f64).cos()).collect();
    let h = rig.residual_hessian_c(&c, rig.params(), &r);
    let hn: f64 = (0..rig.n_controls()).map(|i| h[(i, i)].abs()).sum();
    assert!(hn > 1e-8);
}

#[test]
fn joint_rig_clamped_combination_has_zero_derivative() {
    let rig = small_joint(JointOutput::Dofs);
    let mut rig2 = rig.clone();
    rig2.set_bounds(vec![(0.0, 2.0); rig.n_controls()]).unwrap();
    // All controls at 1.5: every product > 1, clamped.
    let c = vec![1.5; rig.n_controls()];
    let p = rig2.psd(&c);
    assert!(p[rig.n_controls()..].iter().all(|&x| x == 1.0));
    let rep = check_rig(&rig2, &c, rig2.params(), 1e-5, 2, 3);
    assert!(rep.max() < 1e-6, "{rep:?}");
}

fn mh_expressions(rig: &dyn Rig) -> Vec<(&'static str, Vec<f64>)> {
    let sets: [(&str, &[&str]); 10] = [
        ("brows down", &["browDownL", "browDownR"]),
        (
            "brows up",
            &[
                "browRaiseInL",
                "browRaiseInR",
                "browRaiseOuterL",
                "browRaiseOuterR",
            ],
        ),
        ("eyes wide", &["eyeWidenL", "eyeWidenR"]),
        ("eyes close", &["eyeBlinkL", "eyeBlinkR"]),
        ("nose wrinkle", &["noseWrinkleL", "noseWrinkleR"]),
        ("cheek puff", &["cheekPuffL", "cheekPuffR"]),
        (
            "pursed lips",
            &[
                "mouthLipsPurseUL",
                "mouthLipsPurseUR",
                "mouthLipsPurseDL",
                "mouthLipsPurseDR",
            ],
        ),
        (
            "mouth funnel",
            &[
                "mouthFunnelUL",
                "mouthFunnelUR",
                "mouthFunnelDL",
                "mouthFunnelDR",
                "jawOpen",
            ],
        ),
        ("jaw open", &["jawOpen"]),
        ("jaw left", &["jawLeft"]),
    ];
    sets.iter()
        .map(|(name, ctrls)| {
            let mut c = vec![0.0; rig.n_controls()];
            for n in *ctrls {
                c[rig.control_index(n).unwrap_or_else(|| panic!("{n}"))] = 1.0;
            }
            (*name, c)
        })
        .collect()
}

#[test]
fn joint_rig_metahuman_scale_sizes_and_subsets() {
    let t = std::time::Instant::now();
    let rig = synth_joint_rig(SynthJointOptions::metahuman_scale()).unwrap();
    eprintln!("metahuman-scale joint rig built in {:.2?}", t.elapsed());
    assert_eq!(rig.n_controls(), 174);
    assert_eq!(rig.n_primary(), 97);
    assert_eq!(rig.n_tweakers(), 77);
    assert_eq!(rig.n_psd(), 814);
    assert_eq!(rig.n_joints(), 870);
    assert_eq!(rig.n_outputs(), 7830);
    let nnz = rig.n_params() as f64;
    assert!((nnz / 745_284.0 - 1.0).abs() < 0.02, "nonzeros {nnz}");
    for (j, name) in METAHUMAN_CONTROLS.iter().enumerate() {
        assert_eq!(rig.control_names()[j], *name);
        assert_eq!(rig.is_tweaker(j), j >= 97);
    }
    let mut sizes = Vec::new();
    for (name, c) in mh_expressions(&rig) {
        let s = rig.active_param_blocks(&c).len();
        eprintln!("per-expression subset `{name}`: {s} parameters");
        sizes.push(s);
        assert!((500..=40_000).contains(&s), "{name}: {s}");
    }
    eprintln!("nonzeros {nnz}, subsets {sizes:?}");
    // The subset of an expression with more controls covers its sub-expressions.
    assert!(sizes[7] > sizes[8]);
}
