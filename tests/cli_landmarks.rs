//! Tracking from what a camera sees, as a user runs it: `synth performer` writes its takes as
//! 2D landmarks through a camera; `track --landmarks --camera [--align]` tracks them;
//! `finetune --landmarks --camera` fine-tunes the tracking rig for that landmark tracker and
//! stores the view, which `track` then uses by default. Bad landmark input is refused naming
//! the file and the culprit, with no output left behind.

mod common;
use common::{demo_performer, facecal, ok, p};

fn mae(controls: &str, truth: &str) -> f64 {
    let out = ok(&["eval", "--controls", controls, "--truth", truth, "--json"]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    v["mae"].as_f64().unwrap()
}

#[test]
fn landmark_takes_track_and_finetune_end_to_end() {
    let d = tempfile::tempdir().unwrap();
    let d = d.path();
    demo_performer(d, 4);
    for f in [
        "landmarks.json",
        "camera.json",
        "rom_landmarks.npy",
        "speech_landmarks.npy",
        "singles_landmarks.npy",
    ] {
        assert!(d.join("perf").join(f).is_file(), "synth wrote {f}");
    }
    let lm = p(d, "perf/landmarks.json");
    let cam = p(d, "perf/camera.json");
    let frames = p(d, "perf/rom_landmarks.npy");
    let truth = p(d, "perf/rom_truth.csv");
    // The performer's own linear rig from its 2D landmarks (pose per frame) beats the
    // template's, and both report what they saw.
    let mut err = Vec::new();
    for (name, rig) in [
        ("template", p(d, "demo.rig")),
        ("oracle", p(d, "perf/truth/oracle.rig")),
    ] {
        let out_csv = p(d, &format!("{name}.csv"));
        let poses = p(d, &format!("{name}_poses.npy"));
        let out = ok(&[
            "track",
            "--rig",
            &rig,
            "--frames",
            &frames,
            "--landmarks",
            &lm,
            "--camera",
            &cam,
            "--align",
            "--poses",
            &poses,
            "-o",
            &out_csv,
            "--json",
        ]);
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        assert_eq!(v["landmarks"]["dim"], 2);
        assert_eq!(v["landmarks"]["landmarks"], 68);
        assert!(v["failed"].as_array().unwrap().is_empty(), "{v}");
        let a = facecal::io::read_array(std::path::Path::new(&poses), None).unwrap();
        assert_eq!(a.shape[1..], [3, 4]);
        err.push(mae(&out_csv, &truth));
    }
    assert!(
        err[1] < 0.6 * err[0],
        "oracle {} vs template {}",
        err[1],
        err[0]
    );

    // Calibrate on the meshes, fine-tune for the 2D landmark tracker.
    ok(&[
        "calibrate",
        "--rig",
        &p(d, "demo.rig"),
        "--captures",
        &p(d, "perf/captures"),
        "-o",
        &p(d, "cal.rig"),
    ]);
    let said = ok(&[
        "finetune",
        "--rig",
        &p(d, "cal.rig"),
        "--captures",
        &p(d, "perf/captures"),
        "--landmarks",
        &lm,
        "--camera",
        &cam,
        "--iterations",
        "5",
        "-o",
        &p(d, "ft.rig"),
    ]);
    // A landmark tracker's stages are judged on captures they did not train on.
    assert!(said.contains("kept out of their training"), "{said}");
    let info = ok(&["rig", "info", &p(d, "ft.rig")]);
    assert!(
        info.contains("tracking view") && info.contains("68 landmarks"),
        "{info}"
    );
    // `track` takes the stored view: no --landmarks, no --camera.
    let out = ok(&[
        "track",
        "--rig",
        &p(d, "ft.rig"),
        "--frames",
        &frames,
        "--align",
        "-o",
        &p(d, "ft.csv"),
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["landmarks"]["set"], "spread68");
    let ft = mae(&p(d, "ft.csv"), &truth);
    assert!(ft < err[0], "fine-tuned {ft} vs template {}", err[0]);
}

#[test]
fn bad_landmark_input_names_the_file_and_the_culprit_and_leaves_nothing() {
    let d = tempfile::tempdir().unwrap();
    let d = d.path();
    demo_performer(d, 2);
    let lm = p(d, "perf/landmarks.json");
    let cam = p(d, "perf/camera.json");
    let frames = p(d, "perf/rom_landmarks.npy");
    let out = p(d, "out.csv");
    let fails = |args: &[&str], want: &[&str]| {
        let o = facecal(args);
        assert!(!o.status.success(), "{args:?} should fail");
        let e = String::from_utf8_lossy(&o.stderr).to_string();
        for w in want {
            assert!(e.contains(w), "{args:?}: `{w}` not in {e}");
        }
        assert!(
            !std::path::Path::new(&out).exists(),
            "{args:?} left an output"
        );
    };
    let rig = p(d, "demo.rig");
    // `track` of `frames` with the set `set` and the camera `camera` (None: none).
    let track = |frames: &str, set: &str, camera: Option<&str>| -> Vec<String> {
        let mut v: Vec<String> = [
            "track",
            "--rig",
            &rig,
            "--frames",
            frames,
            "--landmarks",
            set,
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        if let Some(c) = camera {
            v.extend(["--camera".to_string(), c.to_string()]);
        }
        v.extend(["-o".to_string(), out.clone()]);
        v
    };
    let run = |args: Vec<String>, want: &[&str]| {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        fails(&a, want)
    };
    // 2D frames without a camera.
    run(
        track(&frames, &lm, None),
        &["rom_landmarks.npy", "need a camera"],
    );
    // A set of another size than the frames.
    std::fs::write(d.join("few.json"), r#"{"vertices": [1, 2, 3]}"#).unwrap();
    run(
        track(&frames, &p(d, "few.json"), Some(&cam)),
        &["rom_landmarks.npy", "68 landmarks per frame", "has 3"],
    );
    // An index out of range.
    std::fs::write(d.join("far.json"), r#"{"vertices": [1, 2, 99999999]}"#).unwrap();
    run(
        track(&frames, &p(d, "far.json"), Some(&cam)),
        &["far.json", "landmark 2 uses vertex 99999999"],
    );
    // A NaN pixel.
    let mut csv = String::from("frame");
    for i in 0..68 {
        csv += &format!(",x{i},y{i}");
    }
    csv += "\n0";
    for i in 0..136 {
        csv += if i == 81 { ",nan" } else { ",300" };
    }
    std::fs::write(d.join("nan.csv"), csv + "\n").unwrap();
    run(
        track(&p(d, "nan.csv"), &lm, Some(&cam)),
        &["nan.csv", "frame 0, landmark 40", "coordinate y"],
    );
    // A camera behind the face, and one whose K cannot be inverted.
    let c: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cam).unwrap()).unwrap();
    let mut behind = c.clone();
    behind["t"][2] = serde_json::json!(-behind["t"][2].as_f64().unwrap() - 100.0);
    std::fs::write(d.join("behind.json"), behind.to_string()).unwrap();
    run(
        track(&frames, &lm, Some(&p(d, "behind.json"))),
        &["behind.json", "behind the camera", "landmark 0"],
    );
    let mut flat = c.clone();
    flat["K"][0][0] = serde_json::json!(0.0);
    std::fs::write(d.join("flat.json"), flat.to_string()).unwrap();
    run(
        track(&frames, &lm, Some(&p(d, "flat.json"))),
        &["flat.json", "not invertible"],
    );
    // A camera naming `K` twice (which one would be used?).
    let text = std::fs::read_to_string(&cam).unwrap();
    let twice = text.replacen('{', r#"{"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "#, 1);
    std::fs::write(d.join("twice.json"), twice).unwrap();
    run(
        track(&frames, &lm, Some(&p(d, "twice.json"))),
        &["twice.json", "`K` is given twice"],
    );
    // `default` on a rig that records no set.
    run(
        track(&frames, "default", Some(&cam)),
        &["records no landmark set"],
    );
}
