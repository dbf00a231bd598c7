//! ARKit-52 in its three spellings (Apple's `browDownLeft`, facecap's `browDown_L` with an
//! unsided `browInnerUp`, ICT-FaceKit's split `browInnerUp_L` / `_R`): the built-in `arkit`
//! set, `retarget`'s automatic map, `synth` and `eval` work across them; names that are not
//! ARKit shapes (Ready Player Me visemes, VRoid `Fcl_*`) only match exactly.

use facecal::arkit;
use facecal::expressions::ExpressionSet;
use facecal::io::{RigFile, RigMeta};
use facecal::rig::{demo::demo_rig, BlendshapeRig, RigExt, Shape};
use std::process::Command;

/// The demo rig (ICT spellings) respelled: `apple` → Apple's names, else facecap's `_L`/`_R`;
/// the halves of an unsided shape become the whole shape (the left half's deltas).
fn respelled(apple: bool) -> BlendshapeRig {
    let d = demo_rig();
    let mut shapes = Vec::new();
    for (j, n) in d.control_names().iter().enumerate() {
        let k = arkit::key(n).unwrap_or_else(|| panic!("{n} is an ARKit name"));
        let whole = k.side.is_some() && arkit::UNSIDED.contains(&k.base);
        if whole && k.side == Some(arkit::Side::Right) {
            continue;
        }
        let name = if whole {
            k.base.to_string()
        } else if apple {
            arkit::apple_name(k)
        } else {
            n.clone()
        };
        shapes.push(Shape::from_dense(
            name,
            &d.column_dense(j, d.params()),
            Some(0.0),
        ));
    }
    let mut r = BlendshapeRig::new(d.neutral().to_vec(), shapes).unwrap();
    r.set_topology(d.topology().cloned());
    r
}

#[test]
fn the_arkit_set_resolves_on_every_spelling() {
    let set = ExpressionSet::load("arkit").unwrap();
    let ict = demo_rig();
    let on_ict = set.resolve(&ict).unwrap();
    for apple in [true, false] {
        let rig = respelled(apple);
        let r = set.resolve(&rig).unwrap();
        assert_eq!(r.expressions.len(), on_ict.expressions.len());
        for (a, b) in r.expressions.iter().zip(&on_ict.expressions) {
            // The same shapes at the same strengths, under the rig's own names.
            let on = |e: &facecal::expressions::ResolvedExpression, names: &[String]| {
                let mut v: Vec<String> = e
                    .controls
                    .iter()
                    .zip(names)
                    .filter(|(c, _)| **c != 0.0)
                    .map(|(_, n)| arkit::key(n).unwrap().base.to_string())
                    .collect();
                v.dedup();
                v
            };
            assert_eq!(
                on(a, rig.control_names()),
                on(b, ict.control_names()),
                "{}",
                a.name
            );
        }
        let brows = r.expressions.iter().find(|e| e.name == "brows_up").unwrap();
        let j = rig.control_index("browInnerUp").unwrap();
        assert_eq!(brows.controls[j], 1.0);
        if apple {
            let j = rig.control_index("browOuterUpLeft").unwrap();
            assert_eq!(brows.controls[j], 1.0);
        }
    }
}

#[test]
fn retarget_maps_between_conventions() {
    let ict = demo_rig();
    let apple = respelled(true);
    let names = ict.control_names().to_vec();
    let mut row = vec![0.0; names.len()];
    let l = ict.control_index("browInnerUp_L").unwrap();
    let r = ict.control_index("browInnerUp_R").unwrap();
    let s = ict.control_index("mouthSmile_L").unwrap();
    (row[l], row[r], row[s]) = (0.2, 0.6, 0.7);
    let (out, rep) = facecal::retarget::retarget(&names, &[row], &apple, None, None).unwrap();
    let at = |n: &str| out[0][apple.control_index(n).unwrap()];
    assert!(
        (at("browInnerUp") - 0.4).abs() < 1e-12,
        "the halves are averaged"
    );
    assert!((at("mouthSmileLeft") - 0.7).abs() < 1e-12);
    assert!(rep
        .aliased
        .iter()
        .any(|(s, t, w)| s == "mouthSmile_L" && t == "mouthSmileLeft" && *w == 1.0));
    // Back: the whole shape drives both halves.
    let an = apple.control_names().to_vec();
    let mut row = vec![0.0; an.len()];
    row[apple.control_index("browInnerUp").unwrap()] = 0.5;
    let (out, _) = facecal::retarget::retarget(&an, &[row], &ict, None, None).unwrap();
    assert_eq!((out[0][l], out[0][r]), (0.5, 0.5));
}

#[test]
fn names_that_are_not_arkit_pass_through_untouched() {
    let n = 4;
    let neutral: Vec<f64> = (0..3 * n).map(|k| k as f64).collect();
    let names = ["viseme_aa", "Fcl_EYE_Close_L", "Fcl_MTH_A", "eyeBlinkLeft"];
    let shapes = names
        .iter()
        .enumerate()
        .map(|(k, nm)| {
            let mut d = vec![0.0; 3 * n];
            d[3 * k] = 1.0;
            Shape::from_dense(nm.to_string(), &d, Some(0.0))
        })
        .collect();
    let rig = BlendshapeRig::new(neutral, shapes).unwrap();
    let src: Vec<String> = names.iter().map(|s| s.to_string()).collect();
    let (out, rep) =
        facecal::retarget::retarget(&src, &[vec![0.1, 0.2, 0.3, 0.4]], &rig, None, None).unwrap();
    assert_eq!(out[0], [0.1, 0.2, 0.3, 0.4]);
    assert!(rep.aliased.is_empty());
    // A VRoid name the rig lacks is not guessed from a look-alike.
    let e = facecal::retarget::retarget(
        &["Fcl_EYE_Close_R".to_string()],
        &[vec![1.0]],
        &rig,
        None,
        None,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("Fcl_EYE_Close_R"), "{e}");
    assert_eq!(arkit::resolve("eyeBlink_L", rig.control_names()), [3]);
    assert!(arkit::resolve("Fcl_EYE_Close", rig.control_names()).is_empty());
}

fn run(args: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Through the binary: `synth performer` picks the `arkit` set on an Apple-named rig,
/// `retarget` prints the map it used, `eval` matches a truth table in another spelling.
#[test]
fn synth_retarget_and_eval_accept_every_spelling() {
    let dir = tempfile::tempdir().unwrap();
    let p = |f: &str| dir.path().join(f).to_str().unwrap().to_string();
    RigFile::new(respelled(true), RigMeta::default())
        .save(&dir.path().join("apple.rig"))
        .unwrap();
    run(&[
        "synth",
        "performer",
        "--rig",
        &p("apple.rig"),
        "--seed",
        "3",
        "-o",
        &p("perf"),
    ]);
    let set = std::fs::read_to_string(dir.path().join("perf/expressions.toml")).unwrap();
    assert!(set.contains("name = \"arkit\""), "{set}");
    std::fs::write(
        dir.path().join("ict.csv"),
        "frame,browInnerUp_L,browInnerUp_R,mouthSmile_L\n0,0.2,0.6,0.7\n1,0,0,0.1\n",
    )
    .unwrap();
    let out = run(&[
        "retarget",
        "--controls",
        &p("ict.csv"),
        "--rig",
        &p("apple.rig"),
        "-o",
        &p("apple.csv"),
    ]);
    assert!(
        out.contains("ARKit names mapped automatically")
            && out.contains("mouthSmile_L → mouthSmileLeft"),
        "{out}"
    );
    std::fs::write(
        dir.path().join("truth.csv"),
        "frame,browDownLeft,mouthSmileLeft\n0,0.5,0.7\n1,0.25,0.1\n",
    )
    .unwrap();
    std::fs::write(
        dir.path().join("tracked.csv"),
        "frame,browDown_L,mouthSmile_L\n0,0.5,0.6\n1,0.25,0.1\n",
    )
    .unwrap();
    let out = run(&[
        "eval",
        "--controls",
        &p("tracked.csv"),
        "--truth",
        &p("truth.csv"),
        "--json",
    ]);
    assert!(out.contains("mouthSmile_L"), "{out}");
}

/// Runs the binary; (stdout, stderr) of a successful run.
fn run_both(args: &[&str]) -> (String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(args)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "{args:?}: {err}");
    (String::from_utf8_lossy(&o.stdout).into_owned(), err)
}

/// The demo rig with a shape for every control `arkit-full` names (the gazes, `mouthLeft`/
/// `Right`, `mouthShrug*` it lacks: smooth fields on the points of another shape).
fn every_arkit_shape() -> BlendshapeRig {
    let d = demo_rig();
    let full = ExpressionSet::load("arkit-full").unwrap();
    let mut shapes: Vec<Shape> = (0..d.n_controls())
        .map(|j| {
            Shape::from_dense(
                d.control_names()[j].clone(),
                &d.column_dense(j, d.params()),
                Some(0.0),
            )
        })
        .collect();
    let mut names: Vec<String> = full
        .expressions
        .iter()
        .flat_map(|e| e.controls.iter().map(|c| c.0.clone()))
        .filter(|n| arkit::resolve(n, d.control_names()).is_empty())
        .collect();
    names.sort();
    names.dedup();
    assert!(!names.is_empty(), "the demo rig has every shape");
    for (i, n) in names.iter().enumerate() {
        let base = d.column_dense(i % d.n_controls(), d.params());
        let field: Vec<f64> = base
            .iter()
            .enumerate()
            .map(|(k, &x)| {
                if x != 0.0 {
                    0.2 * ((k * (i + 2)) as f64 * 0.37).sin()
                } else {
                    0.0
                }
            })
            .collect();
        shapes.push(Shape::from_dense(n.clone(), &field, Some(0.0)));
    }
    let mut r = BlendshapeRig::new(d.neutral().to_vec(), shapes).unwrap();
    r.set_topology(d.topology().cloned());
    r
}

/// A rig with every ARKit shape: `synth performer` captures `arkit-full` by default, and
/// `calibrate` without --expressions takes them as the rig's default set; captures of
/// `arkit` (asked for by name) are found as the captures' set, with no flag either.
#[test]
fn a_rig_with_every_arkit_shape_defaults_to_one_capture_per_shape() {
    let dir = tempfile::tempdir().unwrap();
    let p = |f: &str| dir.path().join(f).to_str().unwrap().to_string();
    let rig = p("full.rig");
    RigFile::new(every_arkit_shape(), RigMeta::default())
        .save(&dir.path().join("full.rig"))
        .unwrap();
    for (set, flag, note) in [
        ("arkit-full", None, "the rig's default"),
        ("arkit", Some("arkit"), "the captures' set"),
    ] {
        let perf = p(&format!("perf-{set}"));
        let mut synth = vec!["synth", "performer", "--rig", &rig, "--seed", "2"];
        if let Some(f) = flag {
            synth.extend(["--expressions", f]);
        }
        synth.extend(["-o", &perf]);
        run(&synth);
        let toml = std::fs::read_to_string(format!("{perf}/expressions.toml")).unwrap();
        assert!(toml.contains(&format!("name = \"{set}\"")), "{toml}");
        let caps = format!("{perf}/captures");
        let cal = p(&format!("cal-{set}.rig"));
        let (_, err) = run_both(&[
            "calibrate",
            "--rig",
            &p("full.rig"),
            "--captures",
            &caps,
            "--no-select-tracker",
            "-o",
            &cal,
        ]);
        assert!(
            err.contains(&format!("expression set `{set}` ({note}")),
            "{set}: {err}"
        );
        // The recorded command reproduces the run: no --expressions, as none was given.
        let command = RigFile::load(std::path::Path::new(&cal))
            .unwrap()
            .meta
            .provenance
            .command
            .unwrap();
        assert!(
            command.starts_with("facecal calibrate --rig") && !command.contains("--expressions"),
            "{command}"
        );
        if flag.is_none() {
            // `finetune` shares calibrate's choice (`cli::calibrate::expression_set`): once.
            continue;
        }
        let (_, err) = run_both(&[
            "finetune",
            "--rig",
            &cal,
            "--captures",
            &caps,
            "--stages",
            "1",
            "--iterations",
            "2",
            "-o",
            &p(&format!("ft-{set}.rig")),
        ]);
        assert!(
            err.contains(&format!("expression set `{set}` ({note}")),
            "{set}: {err}"
        );
    }
    // Captures of neither set: the error names the default set's missing captures.
    std::fs::create_dir(dir.path().join("empty")).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args([
            "calibrate",
            "--rig",
            &p("full.rig"),
            "--captures",
            &p("empty"),
            "-o",
            &p("x.rig"),
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(
        err.contains("expression set `arkit-full`") && err.contains("missing captures for neutral"),
        "{err}"
    );
}
