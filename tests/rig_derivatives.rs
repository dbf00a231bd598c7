//! Every analytic derivative of every rig framework against finite differences (f64,
//! relative error < 1e-6).

use facecal::rig::check::check_rig;
use facecal::rig::{BlendshapeRig, Combination, LinearRig, Rig, RigExt, Shape};
use rand::{Rng, SeedableRng};

fn random_blendshape(seed: u64, combos: bool) -> BlendshapeRig {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let nv = 40;
    let neutral: Vec<f64> = (0..3 * nv).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let mut shapes = Vec::new();
    for j in 0..5 {
        let dense: Vec<f64> = (0..3 * nv)
            .map(|i| {
                if (i / 3 + j) % 3 == 0 {
                    0.0
                } else {
                    rng.gen_range(-0.5..0.5)
                }
            })
            .collect();
        // Alternate dense and sparse storage.
        shapes.push(Shape::from_dense(
            format!("s{j}"),
            &dense,
            if j % 2 == 0 { Some(0.0) } else { None },
        ));
    }
    let mut rig = BlendshapeRig::new(neutral, shapes).unwrap();
    if combos {
        let d: Vec<f64> = (0..3 * nv).map(|_| rng.gen_range(-0.2..0.2)).collect();
        rig.add_combination(Combination {
            controls: vec![0, 2],
            support: None,
            deltas: d,
        })
        .unwrap();
        let supp: Vec<u32> = (0..nv as u32).filter(|v| v % 4 == 1).collect();
        let d: Vec<f64> = (0..3 * supp.len())
            .map(|_| rng.gen_range(-0.2..0.2))
            .collect();
        rig.add_combination(Combination {
            controls: vec![1, 3, 4],
            support: Some(supp),
            deltas: d,
        })
        .unwrap();
    }
    rig
}

#[test]
fn linear_rig_derivatives() {
    let rig = LinearRig::new(
        4,
        3,
        &[
            1.0, 2.0, 0.5, -1.0, 0.3, 0.7, 2.0, -0.4, 0.1, 0.9, 1.1, -2.0,
        ],
    );
    let rep = check_rig(&rig, &[0.3, -0.7, 1.2], rig.params(), 1e-5, 5, 1);
    assert!(rep.max() < 1e-6, "{rep:?}");
}

#[test]
fn blendshape_rig_derivatives_plain() {
    let rig = random_blendshape(3, false);
    assert!(rig.is_affine_in_c());
    let rep = check_rig(&rig, &[0.3, 0.7, 0.1, 0.9, 0.5], rig.params(), 1e-5, 5, 2);
    assert!(rep.max() < 1e-6, "{rep:?}");
}

#[test]
fn blendshape_rig_derivatives_with_combinations() {
    let rig = random_blendshape(4, true);
    assert!(!rig.is_affine_in_c());
    let rep = check_rig(&rig, &[0.3, 0.7, 0.1, 0.9, 0.5], rig.params(), 1e-5, 5, 3);
    assert!(rep.max() < 1e-6, "{rep:?}");
    // The residual Hessian of a rig with combinations is not zero: the check above compared
    // real numbers.
    let r: Vec<f64> = (0..rig.n_outputs()).map(|i| (i as f64).sin()).collect();
    let h = rig.residual_hessian_c(&[0.3, 0.7, 0.1, 0.9, 0.5], rig.params(), &r);
    assert!(h[(0, 2)].abs() > 1e-6);
}

#[test]
fn blendshape_subsets_follow_activation() {
    let rig = random_blendshape(5, true);
    let c = [0.5, 0.0, 0.2, 0.0, 0.0];
    let sub = rig.active_param_blocks(&c);
    // Active: shapes 0 and 2 and the combination 0*2; not shape 1, 3, 4 nor 1*3*4.
    let expect = rig.column_range(0).len() + rig.column_range(2).len() + rig.column_range(5).len();
    assert_eq!(sub.len(), expect);
    let frozen = rig.control_param_blocks(2);
    assert_eq!(
        frozen.len(),
        rig.column_range(2).len() + rig.column_range(5).len()
    );
}

#[test]
fn blendshape_rejects_bad_shapes() {
    let err = BlendshapeRig::new(vec![0.0; 6], vec![Shape::from_dense("a", &[0.0; 3], None)])
        .unwrap_err();
    assert!(err.to_string().contains("`a`"), "{err}");
    let err = BlendshapeRig::new(
        vec![0.0; 6],
        vec![
            Shape::from_dense("a", &[0.0; 6], None),
            Shape::from_dense("a", &[0.0; 6], None),
        ],
    )
    .unwrap_err();
    assert!(err.to_string().contains("duplicate"), "{err}");
}
