//! Issue 7 from the command line: a synthetic joint rig (`rig synth-joint`) and a semantic PCA
//! rig imported from a synthetic FLAME-structured model (`rig synth-flame` → `rig import`) go
//! through synth performer → calibrate → finetune → track → eval, export and `demo --rig`;
//! bad FLAME inputs are clear errors. Small rigs, so the whole file runs in seconds.

use std::path::Path;

mod common;
use common::{facecal, ok, p};

fn fails(args: &[&str]) -> String {
    let out = facecal(args);
    assert!(!out.status.success(), "facecal {args:?} should fail");
    let e = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!e.contains("panicked"), "{e}");
    e
}

fn json(s: &str) -> serde_json::Value {
    serde_json::from_str(s).unwrap_or_else(|e| panic!("{e}: {s}"))
}

/// synth performer → calibrate → finetune → track → eval → export on `rig`; returns the
/// expression set's name.
fn pipeline(d: &Path, rig: &str, framework: &str) -> String {
    let info = json(&ok(&["rig", "info", rig, "--json"]));
    assert_eq!(info["framework"], framework);
    let perf = json(&ok(&[
        "synth",
        "performer",
        "--rig",
        rig,
        "--seed",
        "3",
        "-o",
        &p(d, "perf"),
        "--json",
    ]));
    let set_name = perf["expression_set"].as_str().unwrap().to_string();
    let set = p(d, "perf/expressions.toml");
    assert!(Path::new(&set).is_file());
    let cal = json(&ok(&[
        "calibrate",
        "--rig",
        rig,
        "--captures",
        &p(d, "perf/captures"),
        "--expressions",
        &set,
        "-o",
        &p(d, "cal.rig"),
        "--json",
    ]));
    // The generic L-BFGS path of Section 4.2 (no exact solve for these frameworks).
    assert_eq!(cal["method"], "lbfgs", "{cal}");
    assert_eq!(cal["options"]["lbfgs_iters"], 4);
    let exprs = cal["expressions"].as_array().unwrap();
    let before: f64 = exprs
        .iter()
        .map(|e| e["masked_before"].as_f64().unwrap())
        .sum();
    let after: f64 = exprs
        .iter()
        .map(|e| e["masked_after"].as_f64().unwrap())
        .sum();
    assert!(after < before, "calibration: {before} → {after}");
    assert_eq!(
        json(&ok(&["rig", "info", &p(d, "cal.rig"), "--json"]))["framework"],
        framework
    );
    let ft = json(&ok(&[
        "finetune",
        "--rig",
        &p(d, "cal.rig"),
        "--captures",
        &p(d, "perf/captures"),
        "--expressions",
        &set,
        "-o",
        &p(d, "track.rig"),
        "--stages",
        "1,2",
        "--iterations",
        "3",
        "--json",
    ]));
    for s in ft["stages"].as_array().unwrap() {
        let tot = |e: &serde_json::Value| -> f64 {
            e["primary"]
                .as_array()
                .unwrap()
                .iter()
                .chain(e["spurious"].as_array().unwrap())
                .map(|x| x.as_f64().unwrap().powi(2))
                .sum()
        };
        // Each stage keeps the best θ_T: never worse than where it started.
        assert!(tot(&s["after"]) <= tot(&s["before"]) + 1e-12, "{s}");
    }
    assert!(
        json(&ok(&["rig", "info", &p(d, "track.rig"), "--json"]))["theta_tracking"]
            .as_bool()
            .unwrap()
    );
    let tr = json(&ok(&[
        "track",
        "--rig",
        &p(d, "track.rig"),
        "--frames",
        &p(d, "perf/rom.npy"),
        "-o",
        &p(d, "rom.csv"),
        // The performer's neutral is not the template's: the calibrated rig's rigid frame is
        // its neutral capture's, aligned on the points that should not move.
        "--align",
        "--json",
    ]));
    assert!(tr["frames"].as_u64().unwrap() > 10, "{tr}");
    let ev = json(&ok(&[
        "eval",
        "--controls",
        &p(d, "rom.csv"),
        "--truth",
        &p(d, "perf/rom_truth.csv"),
        "--json",
    ]));
    let mae = ev["mae"].as_f64().unwrap();
    assert!(mae.is_finite() && mae < 0.5, "{ev}");
    let out = ok(&["rig", "export", rig, "-o", &p(d, "rig.glb")]);
    assert!(out.contains("morph targets"), "{out}");
    assert!(std::fs::metadata(p(d, "rig.glb")).unwrap().len() > 1000);
    set_name
}

#[test]
fn joint_rig_from_the_command_line() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let rig = p(d, "joint.rig");
    let s = json(&ok(&[
        "rig",
        "synth-joint",
        "--seed",
        "4",
        "-o",
        &rig,
        "--json",
    ]));
    assert_eq!(s["controls"], 21);
    assert_eq!(s["rig_outputs"], 3 * s["vertices"].as_u64().unwrap());
    let set = pipeline(d, &rig, "joint");
    // The small rig lacks most metahuman-semantic controls: the set is built from its own.
    assert_eq!(set, "joint-controls");
    let demo = json(&ok(&[
        "demo",
        "--rig",
        &rig,
        "--iterations",
        "2",
        "-o",
        &p(d, "demo"),
        "--json",
    ]));
    assert!(demo["scores"].as_array().unwrap().len() >= 4, "{demo}");
    assert!(d.join("demo/retarget_speech.glb").is_file());
    // DOF output: the rig file round-trips, mesh-only commands say why they cannot run.
    let dofs = p(d, "dofs.rig");
    ok(&["rig", "synth-joint", "--output", "dofs", "-o", &dofs]);
    let info = json(&ok(&["rig", "info", &dofs, "--json"]));
    assert_eq!(info["joint"]["output"], "dofs");
    assert_eq!(info["outputs"], info["joint"]["dofs"]);
    let e = fails(&["rig", "export", &dofs, "-o", &p(d, "x.glb")]);
    assert!(e.contains("not supported") && e.contains("joint"), "{e}");
    let e = fails(&[
        "synth",
        "performer",
        "--rig",
        &dofs,
        "--seed",
        "1",
        "-o",
        &p(d, "p2"),
    ]);
    assert!(e.contains("joint rig without vertices"), "{e}");
    let e = fails(&[
        "rig",
        "synth-joint",
        "--output",
        "bones",
        "-o",
        &p(d, "y.rig"),
    ]);
    assert!(e.contains("dofs") && e.contains("vertices"), "{e}");
}

fn synth_flame(d: &Path) -> [String; 3] {
    let out = ok(&[
        "rig",
        "synth-flame",
        "--vertices",
        "600",
        "--shape-dims",
        "6",
        "--expr-dims",
        "16",
        "--controls",
        "14",
        "-o",
        &p(d, "flame.npz"),
    ]);
    assert!(out.contains("--shape-dims 6"), "{out}");
    [
        p(d, "flame.npz"),
        p(d, "flame_map.npy"),
        p(d, "flame_controls.txt"),
    ]
}

#[test]
fn pca_rig_from_the_command_line() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let [model, map, names] = synth_flame(d);
    let rig = p(d, "pca.rig");
    let imp = json(&ok(&[
        "rig",
        "import",
        &model,
        "--semantic-map",
        &map,
        "--control-names",
        &names,
        "--shape-dims",
        "6",
        "-o",
        &rig,
        "--json",
    ]));
    assert_eq!(imp["vertices"], 600);
    assert_eq!(imp["expression_coefficients"], 16);
    assert_eq!(imp["parameters"], 3 * 600 * 16);
    let set = pipeline(d, &rig, "pca");
    assert_eq!(set, "pca-controls");
    let demo = json(&ok(&[
        "demo",
        "--rig",
        &rig,
        "--iterations",
        "2",
        "-o",
        &p(d, "demo"),
        "--json",
    ]));
    assert!(demo["scores"].as_array().unwrap().len() >= 4, "{demo}");
    // θ = B, with an identity and an offset.
    std::fs::write(
        d.join("names.txt"),
        std::fs::read_to_string(&names).unwrap(),
    )
    .unwrap();
    facecal::io::npy::write_npy_f64(&d.join("beta.npy"), &[3], &[0.5, -0.2, 0.1]).unwrap();
    facecal::io::npy::write_npy_f64(&d.join("g.npy"), &[19], &[0.01; 19]).unwrap();
    let imp = json(&ok(&[
        "rig",
        "import",
        &model,
        "--semantic-map",
        &map,
        "--control-names",
        &names,
        "--shape-dims",
        "6",
        "--identity",
        &p(d, "beta.npy"),
        "--offset",
        &p(d, "g.npy"),
        "--theta",
        "map",
        "-o",
        &p(d, "pca_map.rig"),
        "--json",
    ]));
    assert_eq!(imp["parameters"], 19 * 14);
}

#[test]
fn bad_flame_inputs_are_clear_errors() {
    use facecal::io::flame::write_flame_npz;
    use facecal::synth::flame::synth_flame as model_of;
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let [model, map, names] = synth_flame(d);
    let import = |model: &str, map: &str, names: &str| {
        fails(&[
            "rig",
            "import",
            model,
            "--semantic-map",
            map,
            "--control-names",
            names,
            "--shape-dims",
            "6",
            "-o",
            &p(d, "out.rig"),
        ])
    };
    // Semantic map: transposed, too many rows, names of another length.
    let m = facecal::io::npy::read_array(Path::new(&map), None).unwrap();
    let (r, c) = (m.shape[0], m.shape[1]);
    let t: Vec<f64> = (0..c)
        .flat_map(|j| (0..r).map(move |i| (i, j)))
        .map(|(i, j)| m.data[i * c + j])
        .collect();
    facecal::io::npy::write_npy_f64(&d.join("t.npy"), &[c, r], &t).unwrap();
    let e = import(&model, &p(d, "t.npy"), &names);
    assert!(
        e.contains("t.npy") && e.contains("(K+3, 14)") && e.contains("transposed"),
        "{e}"
    );
    facecal::io::npy::write_npy_f64(&d.join("tall.npy"), &[40, 14], &vec![0.0; 40 * 14]).unwrap();
    let e = import(&model, &p(d, "tall.npy"), &names);
    assert!(e.contains("tall.npy") && e.contains("K ≤ 16"), "{e}");
    std::fs::write(d.join("few.txt"), "jawOpen\nmouthLeft\n").unwrap();
    let e = import(&model, &map, &p(d, "few.txt"));
    assert!(e.contains("(K+3, 2)") && e.contains("few.txt"), "{e}");
    // Missing flags.
    let e = fails(&["rig", "import", &model, "-o", &p(d, "o.rig")]);
    assert!(
        e.contains("--semantic-map") && e.contains("--control-names"),
        "{e}"
    );
    // A kintree with a cycle (2 ↔ 3).
    let mut fm = model_of(1, 200, 2, 4);
    fm.parents = vec![None, Some(0), Some(3), Some(2), Some(1)];
    write_flame_npz(d.join("cycle.npz"), &fm).unwrap();
    let e = import(&p(d, "cycle.npz"), &map, &names);
    assert!(
        e.contains("cycle.npz") && e.contains("kintree_table") && e.contains("cycle"),
        "{e}"
    );
    // Inconsistent shapes: weights with one joint too many.
    let fm = model_of(1, 200, 2, 4);
    let nv = fm.n_vertices();
    let mut w = Vec::new();
    for v in 0..nv {
        w.extend_from_slice(&fm.weights[v * 5..v * 5 + 5]);
        w.push(0.0);
    }
    let f: Vec<f64> = fm.faces.iter().flatten().map(|&x| x as f64).collect();
    let kt: Vec<f64> = vec![-1.0, 0.0, 1.0, 1.0, 1.0, 0.0, 1.0, 2.0, 3.0, 4.0];
    facecal::io::npy::write_npz_f64(
        &d.join("shapes.npz"),
        &[
            ("v_template", &[nv, 3], &fm.v_template),
            ("shapedirs", &[nv, 3, fm.n_dirs], &fm.shapedirs),
            ("posedirs", &[nv, 3, fm.n_pose], &fm.posedirs),
            ("J_regressor", &[5, nv], &fm.j_regressor),
            ("weights", &[nv, 6], &w),
            ("kintree_table", &[2, 5], &kt),
            ("f", &[fm.faces.len(), 3], &f),
        ],
    )
    .unwrap();
    let e = import(&p(d, "shapes.npz"), &map, &names);
    assert!(
        e.contains("shapes.npz") && e.contains("`weights`") && e.contains("J = 5"),
        "{e}"
    );
}

/// The skinned MetaHuman-scale rig as a user makes and tracks it: its default output (the
/// 26,719-vertex mesh), the seed-1 performer's 420-frame range of motion with head motion,
/// `track --align`. At the performer's large residual (another neutral) the tracker's BFGS
/// steps zig-zag; judged step by step they were thrown away before they had learnt the
/// residual curvature, and frame 396 failed its warm-started solve and was restarted from
/// zero (`optim::lm`'s `QN_WINDOW`).
#[test]
fn skinned_metahuman_scale_range_of_motion_tracks_without_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    ok(&[
        "rig",
        "synth-joint",
        "--metahuman-scale",
        "-o",
        &p(d, "mh.rig"),
    ]);
    ok(&[
        "synth",
        "performer",
        "--rig",
        &p(d, "mh.rig"),
        "--seed",
        "1",
        "-o",
        &p(d, "perf"),
    ]);
    let s = json(&ok(&[
        "track",
        "--rig",
        &p(d, "mh.rig"),
        "--frames",
        &p(d, "perf/rom.npy"),
        "--align",
        "-o",
        &p(d, "rom.csv"),
        "--json",
    ]));
    assert_eq!(s["frames"], 420, "{s}");
    assert_eq!(s["restarted"], serde_json::json!([]), "{s}");
    assert_eq!(s["failed"], serde_json::json!([]), "{s}");
    let csv = std::fs::read_to_string(p(d, "rom.csv")).unwrap();
    assert_eq!(csv.lines().count(), 421);
}
