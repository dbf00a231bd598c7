//! The pipeline from the command line: synth performer → calibrate → finetune → track → eval →
//! retarget, and `facecal demo` (the README's first command).

use std::path::Path;

mod common;
use common::{demo_performer, facecal, ok, p};

#[test]
fn pipeline_from_the_command_line() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let set = demo_performer(d, 3);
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
        "--report",
        &p(d, "report"),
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
        "--report",
        &p(d, "report"),
        "--json",
    ]))
    .unwrap();
    let stages = j["stages"].as_array().unwrap();
    assert_eq!(stages.len(), 4);
    // What the stages had to correct, measured before them: the tracker's own part of the
    // error on the performance-like frames is at most the whole.
    let h = &j["headroom"];
    let (own, all) = (
        h["tracker_error"].as_f64().unwrap(),
        h["capture_error"].as_f64().unwrap(),
    );
    assert!(all > 0.0 && own >= 0.0 && own <= all, "{h}");
    for s in stages {
        // A stage is kept only when the validation frames do not get worse.
        let (vb, va) = (
            s["validation"][0].as_f64().unwrap(),
            s["validation"][1].as_f64().unwrap(),
        );
        if va > vb {
            assert_eq!(s["reverted"], true, "{s}");
        }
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
        "--report",
        &p(d, "report"),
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
        "--rig",
        &p(d, "cal.rig"),
        "--frames",
        &p(d, "perf/rom.npy"),
        "--report",
        &p(d, "report"),
        "--json",
    ]))
    .unwrap();
    assert!(ev.is_object());
    check_report(&d.join("report"));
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

/// The shared report folder of the pipeline: one section per command, every image present and
/// a real PNG, and `facecal report` re-renders deleted charts.
fn check_report(r: &Path) {
    let page = std::fs::read_to_string(r.join("index.html")).unwrap();
    for (id, pngs) in [
        (
            "calibration",
            &["calibration_masked.png", "calibration_whole.png"][..],
        ),
        (
            "finetune",
            &[
                "finetune_stage1_primary.png",
                "finetune_stage4_spurious.png",
            ][..],
        ),
        ("track", &["track_controls.png"][..]),
        (
            "eval",
            &[
                "eval_per_control.png",
                "eval_curves.png",
                "eval_geometry_error.png",
            ][..],
        ),
    ] {
        assert!(page.contains(&format!("id=\"{id}\"")), "index lacks {id}");
        for f in pngs {
            assert!(page.contains(f), "index lacks {f}");
            let img = image::open(r.join(f)).unwrap_or_else(|e| panic!("{f}: {e}"));
            assert!(img.width() >= 300 && img.height() >= 200, "{f} is tiny");
        }
    }
    std::fs::remove_file(r.join("eval_curves.png")).unwrap();
    let out = ok(&["report", r.to_str().unwrap()]);
    assert!(out.contains("4 sections"), "{out}");
    assert!(r.join("eval_curves.png").exists());
    // A folder without sections, and a file, are clear errors.
    let empty = tempfile::tempdir().unwrap();
    let e = facecal(&["report", empty.path().to_str().unwrap()]);
    assert!(!e.status.success());
    assert!(String::from_utf8_lossy(&e.stderr).contains("no report section"));
    let e = facecal(&["report", r.join("index.html").to_str().unwrap()]);
    assert!(!e.status.success());
    assert!(String::from_utf8_lossy(&e.stderr).contains("not a folder"));
}

/// Mean of R+G over the non-white pixels of one panel of a heat map: viridis gets brighter
/// with the value, so this orders panels by their error.
fn panel_brightness(img: &image::RgbImage, x0: u32, x1: u32) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for y in 50..img.height() - 40 {
        for x in x0..x1 {
            let p = img.get_pixel(x, y).0;
            if p != [255, 255, 255] {
                s += p[0] as f64 + p[1] as f64;
                n += 1;
            }
        }
    }
    s / n.max(1) as f64
}

/// `demo` tracks the calibrated and fine-tuned rigs with the tracker chosen on the captures,
/// which the summary names, and on this performer it beats the plain `bounded` tracker's
/// calibrated rig (`--no-select-tracker`) on both takes.
#[test]
fn demo_with_the_tracker_chosen_on_the_captures() {
    let tmp = tempfile::tempdir().unwrap();
    let run = |dir: &str, extra: &[&str]| {
        let d = tmp.path().join(dir);
        let mut args = vec!["demo", "-o", d.to_str().unwrap(), "--iterations", "3"];
        args.extend_from_slice(extra);
        let out = ok(&args);
        let j: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("demo.json")).unwrap()).unwrap();
        (out, j)
    };
    let (out, sel) = run("sel", &[]);
    assert!(
        out.contains("tracker chosen on the captures: calibrated and fine-tuned `bounded?l1=")
            && out.contains("oracle `bounded"),
        "{out}"
    );
    // The report says which tracker scored which rig.
    let html = std::fs::read_to_string(tmp.path().join("sel").join("index.html")).unwrap();
    assert!(
        html.contains("tracker chosen on the captures: calibrated and fine-tuned"),
        "the report does not name the trackers"
    );
    let (out, plain) = run("plain", &["--no-select-tracker"]);
    assert!(!out.contains("tracker chosen on the captures"), "{out}");
    let mae = common::demo_mae;
    for take in ["rom", "speech"] {
        assert_eq!(mae(&sel, "fitted", take), mae(&plain, "fitted", take));
        assert!(
            mae(&sel, "calibrated", take) < 0.8 * mae(&plain, "calibrated", take),
            "{take}: {} vs {}",
            mae(&sel, "calibrated", take),
            mae(&plain, "calibrated", take)
        );
    }
}

#[test]
fn demo_prints_the_six_rigs() {
    let tmp = tempfile::tempdir().unwrap();
    let out = ok(&["demo", "-o", tmp.path().to_str().unwrap()]);
    for needle in [
        "template",
        "fitted",
        "calibrated",
        "fine-tuned",
        "true",
        "oracle",
        "capture noise",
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
    let score = |rig: &str| common::demo_mae(&j, rig, "rom");
    assert!(
        score("calibrated") < score("fitted") && score("fitted") < score("template"),
        "calibration must beat the fitted rig, which beats the template"
    );
    // The report shows what the numbers say: the template rig's heat-map panel is the
    // brightest (largest geometry error), and every figure of the page exists.
    let page = std::fs::read_to_string(tmp.path().join("index.html")).unwrap();
    for id in ["demo", "calibration", "finetune"] {
        assert!(page.contains(&format!("id=\"{id}\"")), "index lacks {id}");
    }
    for f in page.split("src=\"").skip(1) {
        let f = &f[..f.find('"').unwrap()];
        assert!(tmp.path().join(f).exists(), "{f} missing");
    }
    let geo = |rig: &str| -> f64 {
        j["scores"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["rig"] == rig && s["take"] == "rom")
            .unwrap()["geometry_rms"]
            .as_f64()
            .unwrap()
    };
    let img = image::open(tmp.path().join("demo_rom_heatmap.png"))
        .unwrap()
        .to_rgb8();
    // Five 360-px panels side by side: template, fitted, calibrated, fine-tuned, true.
    let b: Vec<f64> = (0..5)
        .map(|k| panel_brightness(&img, 360 * k, 360 * (k + 1)))
        .collect();
    assert!(geo("template") > geo("calibrated") && geo("fitted") > geo("calibrated"));
    assert!(
        b[1..].iter().all(|x| b[0] > *x) && b[1] > b[2],
        "heat map brightness {b:?}"
    );
}
