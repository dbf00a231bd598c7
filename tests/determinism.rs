//! Determinism: every pipeline command gives bit-identical output files with one and with two
//! rayon threads (DEVELOPERS.md: parallel work is collected in order). Each run happens in its
//! own folder with the same relative paths, so the provenance stored in rig files (the command
//! line) is the same too; outputs that hold wall-clock timings are compared without them.

use std::path::{Path, PathBuf};
use std::process::Command;

fn run(dir: &Path, threads: usize, args: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(args)
        .current_dir(dir)
        .env("RAYON_NUM_THREADS", threads.to_string())
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{args:?} with {threads} thread(s): {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

/// Every file under `dir`, relative, sorted.
fn files(dir: &Path) -> Vec<PathBuf> {
    fn walk(root: &Path, d: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                out.push(p.strip_prefix(root).unwrap().to_path_buf());
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out);
    out.sort();
    out
}

/// JSON without the keys that hold wall-clock measurements.
fn strip_timings(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Object(m) => {
            m.retain(|k, _| {
                !(k.contains("seconds")
                    || k.contains("time")
                    || k.contains("elapsed")
                    || k == "fps"
                    || k.ends_with("_s")
                    || k.ends_with("_ms"))
            });
            m.values_mut().for_each(strip_timings);
        }
        serde_json::Value::Array(a) => {
            // Report sections: key numbers as [name, value] pairs and tables of run times.
            a.retain(|x| {
                let pair_named = |x: &serde_json::Value| {
                    x.as_array()
                        .and_then(|p| p.first())
                        .and_then(|n| n.as_str())
                        .is_some_and(|n| n.contains("seconds"))
                };
                let timing_table = x
                    .get("title")
                    .and_then(|t| t.as_str())
                    .is_some_and(|t| t.starts_with("Seconds"));
                !(pair_named(x) || timing_table)
            });
            a.iter_mut().for_each(strip_timings)
        }
        _ => {}
    }
}

fn same_json(a: &str, b: &str, what: &str) {
    let mut a: serde_json::Value = serde_json::from_str(a).unwrap();
    let mut b: serde_json::Value = serde_json::from_str(b).unwrap();
    strip_timings(&mut a);
    strip_timings(&mut b);
    assert_eq!(a, b, "{what} differs between 1 and 2 threads");
}

/// The pipeline of the README (synth performer → calibrate --augment → finetune → track →
/// eval → retarget) in `dir` with `threads` rayon threads; returns the JSON printed by the
/// commands that print results rather than write them.
fn pipeline(dir: &Path, threads: usize) -> Vec<String> {
    let r = |args: &[&str]| run(dir, threads, args);
    r(&["rig", "demo", "-o", "demo.rig"]);
    r(&[
        "synth",
        "performer",
        "--rig",
        "demo.rig",
        "--seed",
        "4",
        "-o",
        "perf",
    ]);
    let cal = r(&[
        "calibrate",
        "--rig",
        "demo.rig",
        "--captures",
        "perf/captures",
        "--expressions",
        "perf/expressions.toml",
        "-o",
        "cal.rig",
        "--augment",
        "--json",
    ]);
    let ft = r(&[
        "finetune",
        "--rig",
        "cal.rig",
        "--captures",
        "perf/captures",
        "--expressions",
        "perf/expressions.toml",
        "-o",
        "track.rig",
        "--iterations",
        "3",
        "--json",
    ]);
    let tr = r(&[
        "track",
        "--rig",
        "track.rig",
        "--frames",
        "perf/rom.npy",
        "-o",
        "rom.csv",
        "--npy",
        "rom_controls.npy",
        "--align",
        "--chunk",
        "16",
        "--json",
    ]);
    let ev = r(&[
        "eval",
        "--controls",
        "rom.csv",
        "--truth",
        "perf/rom_truth.csv",
        "--json",
    ]);
    r(&[
        "retarget",
        "--controls",
        "rom.csv",
        "--rig",
        "demo.rig",
        "-o",
        "anim.glb",
    ]);
    r(&[
        "rig",
        "eval",
        "track.rig",
        "--controls",
        "perf/speech_truth.csv",
        "-o",
        "speech_geometry.npy",
    ]);
    vec![cal, ft, tr, ev]
}

#[test]
fn pipeline_is_bit_identical_for_one_and_two_threads() {
    let t = tempfile::tempdir().unwrap();
    let (d1, d2) = (t.path().join("t1"), t.path().join("t2"));
    std::fs::create_dir_all(&d1).unwrap();
    std::fs::create_dir_all(&d2).unwrap();
    let out1 = pipeline(&d1, 1);
    let out2 = pipeline(&d2, 2);
    let (f1, f2) = (files(&d1), files(&d2));
    assert_eq!(f1, f2, "the two runs wrote different sets of files");
    assert!(f1.len() > 30, "{f1:?}");
    for f in &f1 {
        let (a, b) = (
            std::fs::read(d1.join(f)).unwrap(),
            std::fs::read(d2.join(f)).unwrap(),
        );
        assert!(a == b, "{} differs between 1 and 2 threads", f.display());
    }
    for (what, (a, b)) in ["calibrate", "finetune", "track", "eval"]
        .iter()
        .zip(out1.iter().zip(&out2))
    {
        same_json(a, b, what);
    }
}

#[test]
fn demo_is_bit_identical_for_one_and_two_threads() {
    let t = tempfile::tempdir().unwrap();
    let mut printed = Vec::new();
    for threads in [1, 2] {
        let dir = t.path().join(format!("t{threads}"));
        std::fs::create_dir_all(&dir).unwrap();
        printed.push(run(
            &dir,
            threads,
            &["demo", "-o", "out", "--iterations", "2", "--json"],
        ));
    }
    let (d1, d2) = (t.path().join("t1/out"), t.path().join("t2/out"));
    let (f1, f2) = (files(&d1), files(&d2));
    assert_eq!(f1, f2);
    for f in &f1 {
        let (a, b) = (
            std::fs::read(d1.join(f)).unwrap(),
            std::fs::read(d2.join(f)).unwrap(),
        );
        if f.extension().is_some_and(|e| e == "json") {
            same_json(
                std::str::from_utf8(&a).unwrap(),
                std::str::from_utf8(&b).unwrap(),
                &f.display().to_string(),
            );
        } else if f.extension().is_some_and(|e| e == "html") {
            // The report page shows run times; its data is demo.json, compared above.
            continue;
        } else {
            assert!(a == b, "{} differs between 1 and 2 threads", f.display());
        }
    }
    same_json(&printed[0], &printed[1], "demo --json");
}
