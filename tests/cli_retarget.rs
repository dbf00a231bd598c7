//! `facecal synth performer`, `facecal eval`, `facecal retarget` and `facecal rig fit` end to
//! end through the built binary on the demo rig: happy paths, determinism, and bad inputs
//! (exit code ≠ 0, a message naming the file / field, no output left behind).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn facecal(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(args)
        .current_dir(cwd)
        .output()
        .expect("run facecal")
}

fn ok(args: &[&str], cwd: &Path) -> String {
    let o = facecal(args, cwd);
    assert!(
        o.status.success(),
        "{args:?} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn list(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    v.sort();
    v
}

/// A command that must fail: non-zero exit, stderr names every needle, nothing written.
fn fails(cwd: &Path, args: &[&str], needles: &[&str]) {
    let before = list(cwd);
    let o = facecal(args, cwd);
    let e = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "{args:?} should fail; stderr: {e}");
    assert!(!e.contains("panicked"), "{args:?} panicked: {e}");
    for n in needles {
        assert!(e.contains(n), "{args:?}: stderr should mention `{n}`: {e}");
    }
    assert_eq!(list(cwd), before, "{args:?} left files behind");
}

/// All files under `dir`, relative, with their bytes.
fn tree(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((
                    p.strip_prefix(dir).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                ));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn synth_eval_retarget_fit_on_the_demo_rig() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path();
    ok(&["rig", "demo", "-o", "demo.rig"], d);
    ok(
        &[
            "synth",
            "performer",
            "--rig",
            "demo.rig",
            "--seed",
            "7",
            "-o",
            "p1",
        ],
        d,
    );
    ok(
        &[
            "synth",
            "performer",
            "--rig",
            "demo.rig",
            "--seed",
            "7",
            "-o",
            "p2",
            "--json",
        ],
        d,
    );
    let (a, b) = (tree(&d.join("p1")), tree(&d.join("p2")));
    assert_eq!(
        a.iter().map(|x| &x.0).collect::<Vec<_>>(),
        b.iter().map(|x| &x.0).collect::<Vec<_>>()
    );
    for ((pa, ba), (_, bb)) in a.iter().zip(&b) {
        assert!(
            ba == bb,
            "{} differs between two runs of one seed",
            pa.display()
        );
    }
    let names: Vec<String> = a.iter().map(|x| x.0.display().to_string()).collect();
    for f in [
        "expressions.toml",
        "rom.npy",
        "rom_truth.csv",
        "speech.npy",
        "speech_truth.csv",
        "truth/performer.json",
        "truth/performer.rig",
        "truth/oracle.rig",
        "singles.npy",
        "singles_truth.csv",
    ] {
        assert!(names.iter().any(|n| n == f), "missing {f}: {names:?}");
    }
    assert!(names
        .iter()
        .any(|n| n.starts_with("captures/") && n.ends_with(".obj")));
    let pj: serde_json::Value =
        serde_json::from_slice(&std::fs::read(d.join("p1/truth/performer.json")).unwrap()).unwrap();
    // A quarter of the expressions that move something (the default profile), at most one
    // per expression.
    let moving = names
        .iter()
        .filter(|n| n.starts_with("captures/") && !n.ends_with("neutral.obj"))
        .count();
    assert_eq!(
        pj["mistakes"].as_array().unwrap().len(),
        (0.25 * moving as f64).round() as usize
    );
    assert!(pj["performer"]["theta"].as_array().unwrap().len() > 100);
    let header = std::fs::read_to_string(d.join("p1/speech_truth.csv")).unwrap();
    assert!(header.starts_with("frame,browDown_L"));
    assert_eq!(header.lines().count(), 241);
    ok(&["rig", "info", "p1/truth/performer.rig"], d);

    // eval: the truth against itself is perfect; the geometry of the true rig is close.
    let out = ok(
        &[
            "eval",
            "--controls",
            "p1/speech_truth.csv",
            "--truth",
            "p1/speech_truth.csv",
            "--json",
        ],
        d,
    );
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["mae"], 0.0);
    assert_eq!(v["false_activations"], 0);
    assert_eq!(v["frames"], 240);
    let out = ok(
        &[
            "eval",
            "--controls",
            "p1/speech_truth.csv",
            "--truth",
            "p1/speech_truth.csv",
            "--rig",
            "demo.rig",
            "--frames",
            "p1/speech.npy",
        ],
        d,
    );
    assert!(out.contains("geometry RMS per vertex"), "{out}");
    assert!(out.contains("sparsity"), "{out}");
    // A tracked table with an error and a spurious control.
    std::fs::write(
        d.join("tracked.csv"),
        "frame,jawOpen,tweakA\n0,0.4,0.2\n1,0,0.05\n",
    )
    .unwrap();
    std::fs::write(
        d.join("truth.csv"),
        "frame,tweakA,jawOpen\n0,0,0.5\n1,0,0\n",
    )
    .unwrap();
    let out = ok(
        &[
            "eval",
            "--controls",
            "tracked.csv",
            "--truth",
            "truth.csv",
            "--json",
        ],
        d,
    );
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["false_activations"], 1);
    assert_eq!(v["n_tweakers"], 1);
    assert_eq!(v["spurious_active"], 2);
    std::fs::write(d.join("classes.toml"), "tweakers = [\"jawOpen\"]\n").unwrap();
    let out = ok(
        &[
            "eval",
            "--controls",
            "tracked.csv",
            "--truth",
            "truth.csv",
            "--classes",
            "classes.toml",
            "--json",
        ],
        d,
    );
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["per_control"][0]["class"], "tweaker");

    // retarget: by name to csv, OBJ folder and glb; with a map.
    ok(
        &[
            "retarget",
            "--controls",
            "p1/rom_truth.csv",
            "--rig",
            "p1/truth/performer.rig",
            "-o",
            "r.csv",
        ],
        d,
    );
    assert_eq!(
        std::fs::read_to_string(d.join("r.csv")).unwrap(),
        std::fs::read_to_string(d.join("p1/rom_truth.csv")).unwrap()
    );
    std::fs::write(d.join("two.csv"), "frame,a,jawOpen\n0,0.5,0.25\n1,1,0\n").unwrap();
    std::fs::write(d.join("map.toml"), "[map]\na = \"mouthPucker\"\n").unwrap();
    ok(
        &[
            "retarget",
            "--controls",
            "two.csv",
            "--rig",
            "demo.rig",
            "--map",
            "map.toml",
            "-o",
            "frames",
        ],
        d,
    );
    // Two frames, and the marker that makes the folder a facecal output (replaced whole by
    // the next run into it).
    let names: Vec<String> = list(&d.join("frames"))
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        [".facecal-output", "frame_00000.obj", "frame_00001.obj"]
    );
    ok(
        &[
            "retarget",
            "--controls",
            "two.csv",
            "--rig",
            "demo.rig",
            "--map",
            "map.toml",
            "-o",
            "anim.glb",
            "--fps",
            "24",
        ],
        d,
    );
    if let Ok(script) = std::env::var("FACECAL_GLTF_VALIDATOR") {
        let o = Command::new("node")
            .arg(&script)
            .arg(d.join("anim.glb"))
            .output()
            .expect("run node");
        assert!(
            o.status.success(),
            "glTF-Validator: {}{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
    } else {
        let _ = writeln!(
            std::io::stderr(),
            "SKIPPED: glTF validation of retarget output (set FACECAL_GLTF_VALIDATOR)"
        );
    }
    let glb = std::fs::read(d.join("anim.glb")).unwrap();
    assert_eq!(&glb[..4], b"glTF");

    // rig fit: plain and RBF.
    ok(
        &[
            "rig",
            "fit",
            "--rig",
            "demo.rig",
            "--neutral",
            "p1/captures/neutral.obj",
            "-o",
            "fit.rig",
        ],
        d,
    );
    let out = ok(
        &[
            "rig",
            "fit",
            "--rig",
            "demo.rig",
            "--neutral",
            "p1/captures/neutral.obj",
            "-o",
            "fit_rbf.rig",
            "--warp",
            "rbf",
            "--json",
        ],
        d,
    );
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["warp"], "rbf");
    assert!(v["centres"].as_u64().unwrap() >= 200);

    // Bad inputs.
    std::fs::write(d.join("short.csv"), "frame,jawOpen,tweakA\n0,0.4,0.2\n").unwrap();
    fails(
        d,
        &["eval", "--controls", "short.csv", "--truth", "truth.csv"],
        &["short.csv", "truth.csv", "frames"],
    );
    std::fs::write(
        d.join("other.csv"),
        "frame,jawOpen,browDown_L\n0,0.4,0.2\n1,0,0\n",
    )
    .unwrap();
    fails(
        d,
        &["eval", "--controls", "other.csv", "--truth", "truth.csv"],
        &["browDown_L", "tweakA", "differ"],
    );
    fails(
        d,
        &[
            "eval",
            "--controls",
            "tracked.csv",
            "--truth",
            "truth.csv",
            "--rig",
            "demo.rig",
            "--frames",
            "p1/speech.npy",
        ],
        &["tweakA", "unknown"],
    );
    std::fs::write(d.join("badclasses.toml"), "tweakers = [\"nope\"]\n").unwrap();
    fails(
        d,
        &[
            "eval",
            "--controls",
            "tracked.csv",
            "--truth",
            "truth.csv",
            "--classes",
            "badclasses.toml",
        ],
        &["badclasses.toml:1", "nope"],
    );
    fails(
        d,
        &[
            "retarget",
            "--controls",
            "two.csv",
            "--rig",
            "demo.rig",
            "-o",
            "x.glb",
        ],
        &["`a`", "map"],
    );
    std::fs::write(d.join("badmap.toml"), "[map]\na = \"nope\"\n").unwrap();
    fails(
        d,
        &[
            "retarget",
            "--controls",
            "two.csv",
            "--rig",
            "demo.rig",
            "--map",
            "badmap.toml",
            "-o",
            "x.glb",
        ],
        &["badmap.toml:2", "nope"],
    );
    std::fs::write(d.join("badmap2.toml"), "[map]\nzzz = \"jawOpen\"\n").unwrap();
    fails(
        d,
        &[
            "retarget",
            "--controls",
            "two.csv",
            "--rig",
            "demo.rig",
            "--map",
            "badmap2.toml",
            "-o",
            "x.csv",
        ],
        &["badmap2.toml:2", "zzz"],
    );
    fails(
        d,
        &[
            "retarget",
            "--controls",
            "two.csv",
            "--rig",
            "demo.rig",
            "-o",
            "two.csv",
        ],
        &["two.csv", "input"],
    );
    fails(
        d,
        &[
            "synth",
            "performer",
            "--rig",
            "demo.rig",
            "--seed",
            "1",
            "-o",
            "q",
            "--expressions",
            "nope.toml",
        ],
        &["nope.toml"],
    );
    std::fs::write(d.join("tiny.obj"), "v 0 0 0\nv 1 0 0\nv 0 1 0\n").unwrap();
    fails(
        d,
        &[
            "synth",
            "performer",
            "--rig",
            "demo.rig",
            "--seed",
            "1",
            "-o",
            "q",
            "--identity",
            "tiny.obj",
        ],
        &["tiny.obj", "vertices"],
    );
    fails(
        d,
        &[
            "rig",
            "fit",
            "--rig",
            "demo.rig",
            "--neutral",
            "tiny.obj",
            "-o",
            "f2.rig",
        ],
        &["different topology: correspondence not supported yet"],
    );
    fails(
        d,
        &[
            "rig",
            "fit",
            "--rig",
            "demo.rig",
            "--neutral",
            "tiny.obj",
            "-o",
            "f2.rig",
            "--warp",
            "tps",
        ],
        &["--warp tps"],
    );
}
