//! The joint (MetaHuman-style) and PCA (semantic FLAME) frameworks: derivatives against
//! finite differences, sizes of Section 5.1, per-expression subsets, FLAME NPZ input.

use facecal::rig::check::check_rig;
use facecal::rig::{JointOutput, JointRig, Rig, RigExt};
use facecal::synth::joint::{synth_joint_rig, SynthJointOptions, METAHUMAN_CONTROLS};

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

// ---------------------------------------------------------------- semantic FLAME (PcaRig)

use facecal::io::flame::{read_flame_npz, write_flame_npz};
use facecal::rig::pca::{rodrigues, rodrigues_coeffs, FlameModel};
use facecal::rig::{PcaParams, PcaRig};
use facecal::synth::flame::{synth_flame, synth_semantic_map};

const PCA_NAMES: [&str; 8] = [
    "browDownL",
    "eyeBlinkL",
    "mouthCornerPullL",
    "mouthFunnelUL",
    "jawOpen",
    "jawLeft",
    "cheekPuffL",
    "noseWrinkleL",
];

fn pca_names() -> Vec<String> {
    PCA_NAMES.iter().map(|s| s.to_string()).collect()
}

fn small_pca(kind: PcaParams, jaw_offset: bool) -> (FlameModel, PcaRig) {
    let model = synth_flame(11, 300, 4, 12);
    let b = synth_semantic_map(&pca_names(), 10, 5);
    let mut g: Vec<f64> = (0..13).map(|k| 0.1 * ((k as f64) * 0.7).sin()).collect();
    if !jaw_offset {
        g[10..].iter_mut().for_each(|x| *x = 0.0);
    } else {
        g[10..].copy_from_slice(&[0.05, -0.03, 0.02]);
    }
    let rig = PcaRig::from_flame(&model, &b, Some(&g), pca_names(), &[0.5, -0.3], kind).unwrap();
    (model, rig)
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("facecal-frameworks-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

#[test]
fn rodrigues_series_matches_closed_form() {
    let a = rodrigues_coeffs(4.0 - 1e-13);
    let b = rodrigues_coeffs(4.0);
    for i in 0..6 {
        assert!(
            (a[i] - b[i]).abs() < 1e-10 * b[i].abs().max(1e-3),
            "{i}: {a:?} {b:?}"
        );
    }
    // R(ω) is a rotation, and R(0) = I with ∂R/∂ω_i = [e_i]×.
    let (r, d1, _) = rodrigues([0.3, -0.2, 0.5]);
    for i in 0..3 {
        for j in 0..3 {
            let rrt: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
            assert!((rrt - if i == j { 1.0 } else { 0.0 }).abs() < 1e-14);
        }
    }
    let _ = d1;
    let (r0, d0, _) = rodrigues([0.0; 3]);
    assert_eq!(r0[0][0], 1.0);
    assert_eq!(d0[2][1][0], 1.0);
    assert_eq!(d0[2][0][1], -1.0);
}

#[test]
fn pca_rig_derivatives_all_param_kinds() {
    let c = [0.3, 0.6, 0.4, 0.2, 0.7, 0.5, 0.35, 0.45];
    for kind in [PcaParams::Expr, PcaParams::Map, PcaParams::Both] {
        let (_, rig) = small_pca(kind, true);
        let phi = rig.coefficients(&c, rig.params());
        assert!(
            phi[10..].iter().all(|a| a.abs() > 1e-3),
            "jaw angle nonzero"
        );
        // A blend zone between jaw and head, for the fixed-θ Gauss-Newton matrix's ω terms.
        assert!(rig.jaw_weights().iter().any(|&w| w > 0.0 && w < 1.0));
        let rep = check_rig(&rig, &c, rig.params(), 1e-5, 4, 9);
        assert!(rep.max() < 1e-6, "{kind:?}: {rep:?}");
        let r: Vec<f64> = (0..rig.n_outputs())
            .map(|i| (i as f64 * 0.3).sin())
            .collect();
        let h = rig.residual_hessian_c(&c, rig.params(), &r);
        assert!(h[(4, 4)].abs() > 0.0, "jaw curvature present");
    }
}

#[test]
fn pca_rig_derivatives_at_zero_jaw_angle() {
    // Only controls without jaw contribution are on, and the offset has no jaw part: φ_jaw = 0.
    let c = [0.3, 0.6, 0.0, 0.0, 0.0, 0.0, 0.35, 0.45];
    for kind in [PcaParams::Expr, PcaParams::Map, PcaParams::Both] {
        let (_, rig) = small_pca(kind, false);
        let phi = rig.coefficients(&c, rig.params());
        assert!(phi[10..].iter().all(|&a| a == 0.0));
        let rep = check_rig(&rig, &c, rig.params(), 1e-5, 4, 10);
        assert!(rep.max() < 1e-6, "{kind:?}: {rep:?}");
    }
}

#[test]
fn pca_rig_subsets() {
    let c = [0.0, 0.6, 0.0, 0.0, 0.7, 0.0, 0.0, 0.0];
    let (_, rig) = small_pca(PcaParams::Both, true);
    let (_, rig_b) = small_pca(PcaParams::Map, true);
    let (_, rig_s) = small_pca(PcaParams::Expr, true);
    // θ = B: the two active controls' columns.
    assert_eq!(rig_b.active_param_blocks(&c).len(), 2 * 13);
    // θ = S_expr: the columns of the coefficients these controls (or the offset) drive.
    let s = rig_s.active_param_blocks(&c);
    assert_eq!(s.len() % (3 * 300), 0);
    assert!(s.len() >= 3 * 300);
    assert_eq!(rig.active_param_blocks(&c).len(), s.len() + 2 * 13);
    assert_eq!(rig_b.control_param_blocks(4).len(), 13);
}

#[test]
fn flame_npz_round_trip() {
    let model = synth_flame(3, 5023, 6, 20);
    assert_eq!(model.n_vertices(), 5023);
    assert_eq!(model.n_joints(), 5);
    let p = tmp("roundtrip.npz");
    write_flame_npz(&p, &model).unwrap();
    let back = read_flame_npz(&p, Some(6)).unwrap();
    assert_eq!(back, model);
    // Without n_shape and D < 300, every direction is expression.
    let back0 = read_flame_npz(&p, None).unwrap();
    assert_eq!(back0.n_shape, 0);
    assert_eq!(back0.n_expr(), 26);
    let names = pca_names();
    let b = synth_semantic_map(&names, 20, 1);
    let r1 = PcaRig::from_flame(&model, &b, None, names.clone(), &[0.2], PcaParams::Expr).unwrap();
    let r2 = PcaRig::from_flame(&back, &b, None, names, &[0.2], PcaParams::Expr).unwrap();
    let c = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8];
    assert_eq!(r1.eval(&c, r1.params()), r2.eval(&c, r2.params()));
    assert_eq!(r1.topology().unwrap().n_faces(), model.faces.len());
    // The jaw weights sit on the lower face and the jaw opens it.
    let w = r1.jaw_weights();
    assert!(w.iter().any(|&x| x > 0.9) && w.iter().any(|&x| x < 0.01));
}

fn write_arrays(path: &std::path::Path, arrays: &[(&str, Vec<u64>, Vec<f64>)]) {
    use npyz::WriterBuilder;
    let mut npz = npyz::npz::NpzWriter::create(path).unwrap();
    for (k, shape, data) in arrays {
        npz.array::<f64>(k, Default::default())
            .unwrap()
            .default_dtype()
            .shape(shape)
            .begin_nd()
            .unwrap()
            .extend(data.iter().copied())
            .unwrap();
    }
}

fn model_arrays(m: &FlameModel) -> Vec<(&'static str, Vec<u64>, Vec<f64>)> {
    let (nv, nj) = (m.n_vertices() as u64, m.n_joints() as u64);
    let kt: Vec<f64> = m
        .parents
        .iter()
        .map(|p| p.map_or(4_294_967_295.0, |x| x as f64))
        .chain((0..m.n_joints()).map(|j| j as f64))
        .collect();
    vec![
        ("v_template", vec![nv, 3], m.v_template.clone()),
        (
            "shapedirs",
            vec![nv, 3, m.n_dirs as u64],
            m.shapedirs.clone(),
        ),
        ("posedirs", vec![nv, 3, m.n_pose as u64], m.posedirs.clone()),
        ("J_regressor", vec![nj, nv], m.j_regressor.clone()),
        ("weights", vec![nv, nj], m.weights.clone()),
        ("kintree_table", vec![2, nj], kt),
        (
            "f",
            vec![m.faces.len() as u64, 3],
            m.faces.iter().flatten().map(|&x| x as f64).collect(),
        ),
    ]
}

#[test]
fn flame_npz_bad_inputs() {
    let model = synth_flame(4, 200, 2, 8);
    // Float kintree with 2³²−1 for the root reads fine.
    let p = tmp("ok.npz");
    write_arrays(&p, &model_arrays(&model));
    assert_eq!(read_flame_npz(&p, Some(2)).unwrap().parents, model.parents);
    // Inconsistent shapes name the key and the expected shape.
    let mut a = model_arrays(&model);
    a[4] = ("weights", vec![199, 5], model.weights[..199 * 5].to_vec());
    let p = tmp("bad_weights.npz");
    write_arrays(&p, &a);
    let e = read_flame_npz(&p, None).unwrap_err().to_string();
    assert!(e.contains("`weights`") && e.contains("V = 200"), "{e}");
    let mut a = model_arrays(&model);
    a[1] = (
        "shapedirs",
        vec![200, 2, 10],
        model.shapedirs[..200 * 2 * 10].to_vec(),
    );
    let p = tmp("bad_shapedirs.npz");
    write_arrays(&p, &a);
    let e = read_flame_npz(&p, None).unwrap_err().to_string();
    assert!(
        e.contains("`shapedirs`") && e.contains("(V = 200, 3, D)"),
        "{e}"
    );
    // Missing key.
    let p = tmp("missing.npz");
    write_arrays(&p, &model_arrays(&model)[..3]);
    let e = read_flame_npz(&p, None).unwrap_err().to_string();
    assert!(e.contains("missing key `J_regressor`"), "{e}");
    // Non-tree kintrees: a cycle, two roots.
    for parents in [[-1.0, 0.0, 3.0, 2.0, 1.0], [-1.0, -1.0, 1.0, 1.0, 1.0]] {
        let mut a = model_arrays(&model);
        let mut kt = parents.to_vec();
        kt.extend((0..5).map(|j| j as f64));
        a[5] = ("kintree_table", vec![2, 5], kt);
        let p = tmp("bad_tree.npz");
        write_arrays(&p, &a);
        let e = read_flame_npz(&p, None).unwrap_err().to_string();
        assert!(e.contains("not a tree"), "{e}");
    }
    // Semantic maps whose size matches neither the model nor the names.
    let names = pca_names();
    let b = synth_semantic_map(&names, 9, 1); // K = 9 > 8 expression directions
    let e = PcaRig::from_flame(&model, &b, None, names.clone(), &[], PcaParams::Expr)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("semantic map rows") && e.contains("K ≤ 8"),
        "{e}"
    );
    let b = synth_semantic_map(&names[..7], 8, 1);
    let e = PcaRig::from_flame(&model, &b, None, names, &[], PcaParams::Expr)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("semantic map columns") && e.contains("(8)"),
        "{e}"
    );
}

#[test]
fn pca_rig_rejects_bad_arrays() {
    use facecal::rig::PcaArrays;
    let a = PcaArrays {
        names: vec!["a".into()],
        template: vec![0.0; 6],
        expr_basis: vec![0.0; 5],
        n_expr: 1,
        map: vec![0.0; 4],
        jaw_weights: vec![0.0; 2],
        ..Default::default()
    };
    let e = PcaRig::new(a.clone(), PcaParams::Expr)
        .unwrap_err()
        .to_string();
    assert!(e.contains("expr_basis") && e.contains("3V × K"), "{e}");
    // Jaw weights outside [0, 1] (beyond round-off) are rejected, round-off is clamped.
    let ok = PcaArrays {
        expr_basis: vec![0.0; 6],
        ..a
    };
    for (w, bad) in [(1.5, true), (-0.2, true), (1.0 + 1e-9, false)] {
        let r = PcaRig::new(
            PcaArrays {
                jaw_weights: vec![0.5, w],
                ..ok.clone()
            },
            PcaParams::Expr,
        );
        match (r, bad) {
            (Err(e), true) => {
                let e = e.to_string();
                assert!(
                    e.contains("jaw weight of vertex 1") && e.contains("[0, 1]"),
                    "{e}"
                );
            }
            (Ok(rig), false) => assert_eq!(rig.jaw_weights()[1], 1.0),
            (r, _) => panic!("weight {w}: {:?}", r.err()),
        }
    }
}
