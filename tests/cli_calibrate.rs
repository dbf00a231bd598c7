//! `facecal calibrate` from the command line, and its bad inputs.

use facecal::expressions::ExpressionSet;
use facecal::rig::demo::demo_rig;
use facecal::rig::RigExt;
use facecal::synth::{self, Performer, SynthOptions};
mod common;

use std::path::Path;
use std::process::Command;

fn facecal(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(args)
        .output()
        .expect("run facecal")
}

fn setup(dir: &Path) {
    let rig = demo_rig();
    let set = ExpressionSet::load("arkit").unwrap().resolve(&rig).unwrap();
    let o = SynthOptions {
        seed: 3,
        ..Default::default()
    };
    let p = Performer::new(&rig, None, &o).unwrap();
    let (caps, _) = synth::captures(&rig, &p, &set, &o);
    std::fs::create_dir_all(dir.join("captures")).unwrap();
    for (e, c) in set.expressions.iter().zip(&caps) {
        facecal::io::obj::write_obj(
            &dir.join("captures").join(format!("{}.obj", e.name)),
            c,
            rig.topology(),
        )
        .unwrap();
    }
    let out = facecal(&["rig", "demo", "-o", dir.join("demo.rig").to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn calibrate_cli_and_bad_inputs() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    setup(d);
    let rig = d.join("demo.rig");
    let caps = d.join("captures");
    let out_rig = d.join("cal.rig");
    let out = facecal(&[
        "calibrate",
        "--rig",
        rig.to_str().unwrap(),
        "--captures",
        caps.to_str().unwrap(),
        "--expressions",
        "arkit",
        "-o",
        out_rig.to_str().unwrap(),
        "--augment",
        "--json",
        "--report",
        d.join("report").to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["method"], "exact");
    // Every capture's decision, with its weight and its mistake check.
    for e in j["expressions"].as_array().unwrap() {
        let d = e["decision"].as_str().unwrap();
        assert!(["kept", "mistaken", "down-weighted"].contains(&d), "{e}");
        let w = e["robust_weight"].as_f64().unwrap();
        assert!(w > 0.0 && w <= 1.0, "{e}");
        assert_eq!(
            d == "down-weighted",
            w < 0.5 && e["spurious"].as_array().unwrap().is_empty(),
            "{e}"
        );
        assert_eq!(
            d == "mistaken",
            !e["spurious"].as_array().unwrap().is_empty(),
            "{e}"
        );
        assert!(e["check"].is_object(), "{e}");
    }
    for e in j["expressions"].as_array().unwrap() {
        // A capture the other captures of its shapes disagree with counts less (robust
        // weights): its own error may rise.
        if e["name"] != "neutral" && e["decision"] != "down-weighted" {
            assert!(
                e["masked_after"].as_f64().unwrap() < e["masked_before"].as_f64().unwrap(),
                "{e}"
            );
        }
    }
    assert!(
        out_rig.exists()
            && d.join("report/calibration.json").exists()
            && d.join("report/calibration.csv").exists()
    );
    let info = facecal(&["rig", "info", out_rig.to_str().unwrap(), "--json"]);
    assert!(info.status.success());

    // Missing capture: named.
    std::fs::rename(caps.join("jaw_left.obj"), d.join("jaw_left.obj")).unwrap();
    let bad = d.join("bad.rig");
    let out = facecal(&[
        "calibrate",
        "--rig",
        rig.to_str().unwrap(),
        "--captures",
        caps.to_str().unwrap(),
        "-o",
        bad.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("jaw_left") && !bad.exists(),
        "{err}"
    );
    std::fs::rename(d.join("jaw_left.obj"), caps.join("jaw_left.obj")).unwrap();

    // Wrong vertex count: the file is named.
    std::fs::write(caps.join("jaw_right.obj"), "v 0 0 0\nv 1 0 0\nv 0 1 0\n").unwrap();
    let out = facecal(&[
        "calibrate",
        "--rig",
        rig.to_str().unwrap(),
        "--captures",
        caps.to_str().unwrap(),
        "-o",
        bad.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("jaw_right.obj") && !bad.exists(),
        "{err}"
    );

    // Unknown built-in set; unknown control in a user set (file and line); no control of the rig.
    let out = facecal(&[
        "calibrate",
        "--rig",
        rig.to_str().unwrap(),
        "--captures",
        caps.to_str().unwrap(),
        "--expressions",
        "nope",
        "-o",
        bad.to_str().unwrap(),
    ]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("arkit"));
    let set = d.join("set.toml");
    std::fs::write(&set, "[[expression]]\nname = \"neutral\"\ncontrols = []\n\n[[expression]]\nname = \"smile\"\ncontrols = [\"mouthSmile_L\", \"mouthSmil_R\"]\n").unwrap();
    let out = facecal(&[
        "calibrate",
        "--rig",
        rig.to_str().unwrap(),
        "--captures",
        caps.to_str().unwrap(),
        "--expressions",
        set.to_str().unwrap(),
        "-o",
        bad.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("set.toml:7") && err.contains("mouthSmil_R"),
        "{err}"
    );
    std::fs::write(&set, "[[expression]]\nname = \"neutral\"\ncontrols = []\n").unwrap();
    let out = facecal(&[
        "calibrate",
        "--rig",
        rig.to_str().unwrap(),
        "--captures",
        caps.to_str().unwrap(),
        "--expressions",
        set.to_str().unwrap(),
        "-o",
        bad.to_str().unwrap(),
    ]);
    assert!(
        !out.status.success()
            && String::from_utf8_lossy(&out.stderr).contains("activates no control")
    );
    // Mask indices out of range (a .txt list: file and line), duplicate expression names.
    let mask = d.join("jaw_mask.txt");
    std::fs::write(&mask, "1 2 3\n4 99999999\n").unwrap();
    std::fs::write(
        &set,
        format!(
            "[[expression]]\nname = \"neutral\"\ncontrols = []\n\n[[expression]]\nname = \"jaw_open\"\ncontrols = [\"jawOpen\"]\nmask = \"{}\"\n",
            mask.display()
        ),
    )
    .unwrap();
    let run_set = || {
        facecal(&[
            "calibrate",
            "--rig",
            rig.to_str().unwrap(),
            "--captures",
            caps.to_str().unwrap(),
            "--expressions",
            set.to_str().unwrap(),
            "-o",
            bad.to_str().unwrap(),
        ])
    };
    let out = run_set();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains("jaw_mask.txt:2")
            && err.contains("99999999 is out of range")
            && !bad.exists(),
        "{err}"
    );
    std::fs::write(
        &set,
        "[[expression]]\nname = \"neutral\"\ncontrols = []\n\n[[expression]]\nname = \"jaw_open\"\ncontrols = [\"jawOpen\"]\n\n[[expression]]\nname = \"jaw_open\"\ncontrols = [\"jawOpen\"]\n",
    )
    .unwrap();
    let out = run_set();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains("jaw_open")
            && err.contains("set.toml")
            && !bad.exists(),
        "{err}"
    );
    // Never overwrite an input.
    let out = facecal(&[
        "calibrate",
        "--rig",
        rig.to_str().unwrap(),
        "--captures",
        caps.to_str().unwrap(),
        "-o",
        rig.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
}

#[test]
fn calibrate_reports_the_noise_and_the_prior_and_checks_its_options() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    setup(d);
    let run = |extra: &[&str]| {
        let mut a = vec![
            "calibrate".to_string(),
            "--rig".into(),
            d.join("demo.rig").to_str().unwrap().into(),
            "--captures".into(),
            d.join("captures").to_str().unwrap().into(),
            "-o".into(),
            d.join("cal.rig").to_str().unwrap().into(),
            "--json".into(),
        ];
        a.extend(extra.iter().map(|s| s.to_string()));
        let args: Vec<&str> = a.iter().map(|s| s.as_str()).collect();
        facecal(&args)
    };
    let json = |out: &std::process::Output| -> serde_json::Value {
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice(&out.stdout).unwrap()
    };
    // The default: σ estimated (the captures' noise is SynthOptions' 0.005), a prior per shape
    // group, the neutral as captured.
    let auto = json(&run(&[]));
    let sigma = auto["noise"]["sigma"].as_f64().unwrap();
    assert!((sigma / 0.005 - 1.0).abs() < 0.1, "σ̂ = {sigma}");
    assert_eq!(auto["noise"]["source"], "static points");
    assert!(auto["shapes_prior"]["lambda"].as_f64().unwrap() > 0.0);
    assert!(!auto["shapes_prior"]["groups"]
        .as_array()
        .unwrap()
        .is_empty());
    assert!(auto["neutral_prior"].is_null());
    // `--smooth-neutral`: the neutral gets the prior too.
    let smoothed = json(&run(&["--smooth-neutral"]));
    assert!(smoothed["neutral_prior"]["lambda"].as_f64().unwrap() > 0.0);
    // `--prior none`: the exact interpolating solve, which fits the captures more closely
    // (noise included).
    let none = json(&run(&["--prior", "none"]));
    assert!(none["shapes_prior"].is_null() && none["neutral_prior"].is_null());
    let masked = |j: &serde_json::Value| -> f64 {
        j["expressions"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| e["masked_after"].as_f64().unwrap())
            .sum()
    };
    assert!(masked(&none) < masked(&auto));
    // A given σ is used; a fixed λ is used.
    let given = json(&run(&["--noise", "0.02", "--prior", "3"]));
    assert_eq!(given["noise_used"].as_f64().unwrap(), 0.02);
    assert_eq!(given["shapes_prior"]["lambda"].as_f64().unwrap(), 3.0);
    for (flag, value) in [("--prior", "-1"), ("--prior", "smooth"), ("--noise", "nan")] {
        let out = run(&[&format!("{flag}={value}")]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(flag) && !err.contains("panicked"),
            "{flag} {value}: {err}"
        );
    }
}

/// `calibrate` records the tracker it chose on the captures (unless `--no-select-tracker`);
/// `finetune` and `track` use it unless `--tracker` says otherwise, and on a held-out
/// performer's range of motion it tracks better than the default tracker on the same
/// calibrated rig.
#[test]
fn the_tracker_chosen_on_the_captures_is_recorded_and_used() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let p = |s: &str| common::p(d, s);
    let run = |args: &[&str]| common::ok(args);
    common::demo_performer(d, 13);
    let calibrate = |out: &str, select: bool| {
        let mut args = vec![
            "calibrate".to_string(),
            "--rig".into(),
            p("demo.rig"),
            "--captures".into(),
            p("perf/captures"),
            "--expressions".into(),
            p("perf/expressions.toml"),
            "-o".into(),
            p(out),
            "--json".into(),
        ];
        if !select {
            args.push("--no-select-tracker".into());
        }
        let a: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
        serde_json::from_str::<serde_json::Value>(&run(&a)).unwrap()
    };
    let j = calibrate("sel.rig", true);
    let spec = j["tracker_choice"]["spec"].as_str().unwrap().to_string();
    assert!(spec.starts_with("bounded?l1="), "{spec}");
    assert_ne!(
        spec, "bounded?l1=0.0001",
        "the demo rig should not keep the default"
    );
    assert!(j["tracker_choice"]["candidates"].as_array().unwrap().len() >= 10);
    assert!(calibrate("plain.rig", false)["tracker_choice"].is_null());
    let info = run(&["rig", "info", &p("sel.rig"), "--json"]);
    assert!(info.contains(&spec), "rig info does not show {spec}");

    let mae = |rig: &str, extra: &[&str]| {
        let csv = p(&format!("{rig}.csv"));
        let (rig, frames) = (p(rig), p("perf/rom.npy"));
        let mut args = vec![
            "track", "--rig", &rig, "--frames", &frames, "-o", &csv, "--align",
        ];
        args.extend_from_slice(extra);
        let out = run(&args);
        let e = run(&[
            "eval",
            "--controls",
            &csv,
            "--truth",
            &p("perf/rom_truth.csv"),
            "--json",
        ]);
        let e: serde_json::Value = serde_json::from_str(&e).unwrap();
        (out, e["mae"].as_f64().unwrap())
    };
    let (out, chosen) = mae("sel.rig", &[]);
    assert!(out.contains(&format!("with `{spec}`")), "{out}");
    let (out, given) = mae("sel.rig", &["--tracker", "bounded"]);
    assert!(out.contains("with `bounded`"), "{out}");
    let (_, plain) = mae("plain.rig", &[]);
    assert_eq!(
        given, plain,
        "--tracker bounded on sel.rig = the plain calibrated rig"
    );
    assert!(
        chosen < 0.8 * given,
        "chosen tracker {chosen} vs the default {given}"
    );

    let out = run(&[
        "finetune",
        "--rig",
        &p("sel.rig"),
        "--captures",
        &p("perf/captures"),
        "--expressions",
        &p("perf/expressions.toml"),
        "--stages",
        "1",
        "--iterations",
        "2",
        "-o",
        &p("ft.rig"),
    ]);
    assert!(out.contains(&format!("with `{spec}`")), "{out}");
    let (out, _) = mae("ft.rig", &[]);
    assert!(out.contains(&format!("with `{spec}`")), "{out}");
    // finetune adds its record to the rig's metadata and keeps the rest (here the choice's
    // candidates; for a glTF import, the record that exports need).
    let info = run(&["rig", "info", &p("ft.rig"), "--json"]);
    assert!(
        info.contains("tracker_choice") && info.contains("animation_rig"),
        "{info}"
    );
    // A bad recorded tracker is an error naming the file and the field.
    let mut f = facecal::io::RigFile::load(Path::new(&p("sel.rig"))).unwrap();
    f.meta.extra["tracker"] = "nope".into();
    f.save(Path::new(&p("bad.rig"))).unwrap();
    let out = facecal(&[
        "track",
        "--rig",
        &p("bad.rig"),
        "--frames",
        &p("perf/rom.npy"),
        "-o",
        &p("bad.csv"),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("bad.rig") && err.contains("extra.tracker"),
        "{err}"
    );
}
