//! The pipeline from the command line: synth performer → calibrate → finetune → track → eval →
//! retarget, and `facecal demo` (the README's first command).

use std::path::Path;
use std::process::Command;

fn facecal(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(args)
        .output()
        .expect("run facecal")
}

fn ok(args: &[&str]) -> String {
    let out = facecal(args);
    assert!(
        out.status.success(),
        "facecal {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn p(d: &Path, f: &str) -> String {
    d.join(f).to_str().unwrap().to_string()
}

#[test]
fn pipeline_from_the_command_line() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    ok(&["rig", "demo", "-o", &p(d, "demo.rig")]);
    ok(&[
        "synth",
        "performer",
        "--rig",
        &p(d, "demo.rig"),
        "--seed",
        "3",
        "-o",
        &p(d, "perf"),
    ]);
    let set = p(d, "perf/expressions.toml");
    ok(&[
        "calibrate",
        "--rig",
        &p(d, "demo.rig"),
        "--captures",
        &p(d, "perf/captures"),
        "--expressions",
        &set,
        "-o",
        &p(d, "cal.rig"),
    ]);
    let j: serde_json::Value = serde_json::from_str(&ok(&[
        "finetune",
        "--rig",
        &p(d, "cal.rig"),
        "--captures",
        &p(d, "perf/captures"),
        "--expressions",
        &set,
        "-o",
        &p(d, "track.rig"),
        "--iterations",
        "10",
        "--json",
    ]))
    .unwrap();
    let stages = j["stages"].as_array().unwrap();
    assert_eq!(stages.len(), 4);
    for s in stages {
        let tot = |e: &serde_json::Value| -> f64 {
            e["primary"]
                .as_array()
                .unwrap()
                .iter()
                .chain(e["spurious"].as_array().unwrap())
                .map(|x| x.as_f64().unwrap().powi(2))
                .sum()
        };
        assert!(
            tot(&s["after"]) <= tot(&s["before"]),
            "stage {} got worse",
            s["stage"]
        );
    }
    let summary: serde_json::Value = serde_json::from_str(&ok(&[
        "track",
        "--rig",
        &p(d, "track.rig"),
        "--frames",
        &p(d, "perf/rom.npy"),
        "-o",
        &p(d, "rom.csv"),
        "--align",
        "--json",
    ]))
    .unwrap();
    assert_eq!(
        summary["frames"].as_u64().unwrap() as usize,
        std::fs::read_to_string(d.join("perf/rom_truth.csv"))
            .unwrap()
            .lines()
            .count()
            - 1
    );
    assert!(summary["failed"].as_array().unwrap().is_empty());
    let ev: serde_json::Value = serde_json::from_str(&ok(&[
        "eval",
        "--controls",
        &p(d, "rom.csv"),
        "--truth",
        &p(d, "perf/rom_truth.csv"),
        "--json",
    ]))
    .unwrap();
    assert!(ev.is_object());
    ok(&[
        "retarget",
        "--controls",
        &p(d, "rom.csv"),
        "--rig",
        &p(d, "demo.rig"),
        "-o",
        &p(d, "anim.glb"),
    ]);
    assert!(d.join("anim.glb").exists());
    // Frames of another rig: a clear error.
    let out = facecal(&[
        "track",
        "--rig",
        &p(d, "track.rig"),
        "--frames",
        &p(d, "perf/rom_truth.csv"),
        "-o",
        &p(d, "x.csv"),
    ]);
    assert!(!out.status.success() && !d.join("x.csv").exists());
}

#[test]
fn demo_prints_the_three_rigs() {
    let tmp = tempfile::tempdir().unwrap();
    let out = ok(&["demo", "-o", tmp.path().to_str().unwrap()]);
    for needle in [
        "generic",
        "calibrated",
        "fine-tuned",
        "control MAE",
        "geometry RMS",
        "retarget_speech.glb",
    ] {
        assert!(out.contains(needle), "demo output lacks `{needle}`:\n{out}");
    }
    assert!(
        tmp.path().join("index.html").exists()
            && tmp.path().join("demo.json").exists()
            && tmp.path().join("retarget_speech.glb").exists()
    );
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(tmp.path().join("demo.json")).unwrap())
            .unwrap();
    let score = |rig: &str| -> f64 {
        j["scores"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["rig"] == rig && s["performance"] == "rom")
            .unwrap()["control_mae"]
            .as_f64()
            .unwrap()
    };
    assert!(
        score("calibrated") < score("generic"),
        "calibration must beat the generic rig"
    );
}
