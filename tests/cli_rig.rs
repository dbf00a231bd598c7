//! `facecal rig …` end to end through the built binary: the happy path on the demo rig and
//! every bad-input case (exit code ≠ 0, a message naming the file, no output left behind).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn facecal(args: &[&str], cwd: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(args)
        .current_dir(cwd)
        .output()
        .expect("run facecal")
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Runs a command that must fail: non-zero exit, stderr mentions every needle, and `output`
/// (relative to `cwd`) does not exist afterwards; no stray temporary file either.
fn fails(cwd: &Path, args: &[&str], output: &str, needles: &[&str]) {
    let before: Vec<PathBuf> = list(cwd);
    let o = facecal(args, cwd);
    let e = stderr(&o);
    assert!(!o.status.success(), "{args:?} should fail; stderr: {e}");
    assert!(!e.contains("panicked"), "{args:?} panicked: {e}");
    for n in needles {
        assert!(e.contains(n), "{args:?}: stderr should mention `{n}`: {e}");
    }
    assert!(
        !cwd.join(output).exists(),
        "{args:?} left `{output}` behind"
    );
    assert_eq!(list(cwd), before, "{args:?} left files behind");
}

fn list(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    v.sort();
    v
}

const QUAD: &str =
    "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nf 1/1 2/2 3/3 4/4\n";

fn folder(root: &Path, name: &str, files: &[(&str, &str)]) -> PathBuf {
    let d = root.join(name);
    std::fs::create_dir_all(&d).unwrap();
    for (f, content) in files {
        std::fs::write(d.join(f), content).unwrap();
    }
    d
}

#[test]
fn demo_info_eval_export_import() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path();
    let o = facecal(&["rig", "demo", "-o", "demo.rig"], d);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = facecal(&["rig", "info", "demo.rig", "--json"], d);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["framework"], "blendshape");
    assert!(v["vertices"].as_u64().unwrap() >= 5000);
    assert!(v["faces"].as_u64().unwrap() > 0);
    assert!(v["controls"].as_array().unwrap().len() >= 24);
    assert!(v["parameters"].as_u64().unwrap() > 0);
    std::fs::write(
        d.join("c.csv"),
        "frame,jawOpen,mouthSmile_L\n0,1,0\n1,0.5,1\n2,0,0\n",
    )
    .unwrap();
    let o = facecal(
        &[
            "rig",
            "eval",
            "demo.rig",
            "--controls",
            "c.csv",
            "-o",
            "g.npy",
        ],
        d,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let frames = facecal::io::read_geometry_sequence(
        &d.join("g.npy"),
        v["vertices"].as_u64().unwrap() as usize,
    )
    .unwrap();
    assert_eq!(frames.len(), 3);
    let o = facecal(
        &[
            "rig",
            "eval",
            "demo.rig",
            "--controls",
            "c.csv",
            "-o",
            "frames",
        ],
        d,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        facecal::io::read_geometry_sequence(&d.join("frames"), 0).unwrap(),
        frames
    );
    for out in ["demo.glb", "demo.gltf", "objs"] {
        let o = facecal(&["rig", "export", "demo.rig", "-o", out], d);
        assert!(o.status.success(), "{out}: {}", stderr(&o));
        let back = format!("{out}.rig");
        let o = facecal(&["rig", "import", out, "-o", &back], d);
        assert!(o.status.success(), "{out}: {}", stderr(&o));
        let o = facecal(
            &[
                "rig",
                "eval",
                &back,
                "--controls",
                "c.csv",
                "-o",
                &format!("{out}.npy"),
            ],
            d,
        );
        assert!(o.status.success(), "{out}: {}", stderr(&o));
        let g = facecal::io::read_geometry_sequence(&d.join(format!("{out}.npy")), 0).unwrap();
        let tol = if out == "objs" { 1e-12 } else { 1e-5 };
        for (a, b) in g.iter().flatten().zip(frames.iter().flatten()) {
            assert!((a - b).abs() < tol, "{out}: {a} vs {b}");
        }
    }
    let o = facecal(
        &[
            "rig",
            "import",
            "demo.glb",
            "-o",
            "ex.rig",
            "--exclude",
            "jawOpen,jawLeft",
            "--json",
        ],
        d,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let e: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        e["controls"].as_array().unwrap().len(),
        v["controls"].as_array().unwrap().len() - 2
    );
    std::fs::write(
        d.join("anim.json"),
        r#"{"controls": ["jawOpen"], "frames": [[0], [1], [0]], "fps": 24}"#,
    )
    .unwrap();
    let o = facecal(
        &[
            "rig",
            "export",
            "demo.rig",
            "-o",
            "anim.glb",
            "--animation",
            "anim.json",
            "--step",
        ],
        d,
    );
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn bad_obj_folders() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path();
    let out = "r.rig";
    fails(
        d,
        &["rig", "import", "missing", "-o", out],
        out,
        &["missing"],
    );
    folder(d, "empty", &[]);
    fails(
        d,
        &["rig", "import", "empty", "-o", out],
        out,
        &["empty", "no .obj"],
    );
    folder(d, "noneutral", &[("a.obj", QUAD)]);
    fails(
        d,
        &["rig", "import", "noneutral", "-o", out],
        out,
        &["noneutral", "--neutral"],
    );
    folder(d, "emptyobj", &[("neutral.obj", ""), ("a.obj", QUAD)]);
    fails(
        d,
        &["rig", "import", "emptyobj", "-o", out],
        out,
        &["neutral.obj", "empty"],
    );
    folder(
        d,
        "notobj",
        &[("neutral.obj", QUAD), ("a.obj", "<html>hello</html>\n")],
    );
    fails(
        d,
        &["rig", "import", "notobj", "-o", out],
        out,
        &["a.obj:1", "unknown statement"],
    );
    folder(
        d,
        "trunc",
        &[
            ("neutral.obj", QUAD),
            ("a.obj", "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1"),
        ],
    );
    fails(
        d,
        &["rig", "import", "trunc", "-o", out],
        out,
        &["a.obj:4", "truncated"],
    );
    folder(
        d,
        "nan",
        &[
            ("neutral.obj", QUAD),
            ("a.obj", &QUAD.replace("v 1 1 0", "v 1 NaN 0")),
        ],
    );
    fails(
        d,
        &["rig", "import", "nan", "-o", out],
        out,
        &["a.obj:3", "finite"],
    );
    folder(
        d,
        "inf",
        &[
            ("neutral.obj", &QUAD.replace("v 1 0 0", "v inf 0 0")),
            ("a.obj", QUAD),
        ],
    );
    fails(
        d,
        &["rig", "import", "inf", "-o", out],
        out,
        &["neutral.obj:2", "finite"],
    );
    folder(
        d,
        "count",
        &[
            ("neutral.obj", QUAD),
            ("a.obj", &format!("{QUAD}v 2 2 2\n")),
        ],
    );
    fails(
        d,
        &["rig", "import", "count", "-o", out],
        out,
        &["a.obj", "5 vertices; expected 4"],
    );
    folder(
        d,
        "faces",
        &[
            ("neutral.obj", QUAD),
            (
                "a.obj",
                &QUAD.replace("f 1/1 2/2 3/3 4/4", "f 1/1 2/2 4/4 3/3"),
            ),
        ],
    );
    fails(
        d,
        &["rig", "import", "faces", "-o", out],
        out,
        &["a.obj", "face 1"],
    );
    folder(
        d,
        "ok",
        &[("neutral.obj", QUAD), ("a.obj", QUAD), ("b.obj", QUAD)],
    );
    fails(
        d,
        &["rig", "import", "ok", "-o", out, "--controls", "a,a"],
        out,
        &["`a`", "twice"],
    );
    fails(
        d,
        &["rig", "import", "ok", "-o", out, "--controls", "a,zz"],
        out,
        &["zz"],
    );
    fails(
        d,
        &["rig", "import", "ok", "-o", out, "--exclude", "zz"],
        out,
        &["zz", "known controls"],
    );
    fails(
        d,
        &["rig", "import", "ok", "-o", "nodir/r.rig"],
        "nodir",
        &["nodir"],
    );
    fails(
        d,
        &["rig", "import", "ok", "-o", "ok"],
        out,
        &["ok", "input"],
    );
    fails(
        d,
        &["rig", "import", "ok", "-o", "empty"],
        out,
        &["empty", "directory"],
    );
    fails(
        d,
        &[
            "rig",
            "import",
            "ok",
            "-o",
            out,
            "--identity",
            "faces/a.obj",
        ],
        out,
        &["faces/a.obj", "face 1"],
    );
    folder(
        d,
        "dupjson",
        &[
            ("neutral.obj", QUAD),
            ("a.obj", QUAD),
            ("facecal_controls.json", r#"{"controls": ["a", "a"]}"#),
        ],
    );
    fails(
        d,
        &["rig", "import", "dupjson", "-o", out],
        out,
        &["`a`", "twice"],
    );
    let before = std::fs::read(d.join("ok/a.obj")).unwrap();
    fails(
        d,
        &["rig", "import", "ok", "-o", "ok/a.obj"],
        "never",
        &["ok/a.obj", "overwrite"],
    );
    fails(
        d,
        &["rig", "import", "ok", "-o", "ok/new.obj"],
        "ok/new.obj",
        &["ok/new.obj"],
    );
    assert_eq!(std::fs::read(d.join("ok/a.obj")).unwrap(), before);
    // An output path that cannot be written (even as root).
    let o = facecal(&["rig", "import", "ok", "-o", "/proc/facecal-test.rig"], d);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("/proc/facecal-test.rig"),
        "{}",
        stderr(&o)
    );
    assert!(!Path::new("/proc/facecal-test.rig").exists());
    // A vertex-only folder is a valid point-cloud rig.
    folder(
        d,
        "points",
        &[
            ("neutral.obj", "v 0 0 0\nv 1 0 0\n"),
            ("a.obj", "v 0 0 1\nv 1 0 0\n"),
        ],
    );
    let o = facecal(&["rig", "import", "points", "-o", "p.rig", "--json"], d);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["faces"], 0);
    assert_eq!(v["vertices"], 2);
}

#[test]
fn bad_gltf_and_rig_files() {
    let t = tempfile::tempdir().unwrap();
    let d = t.path();
    let out = "r.rig";
    let plain = r#"{"asset":{"version":"2.0"},"buffers":[{"byteLength":36,"uri":"data:application/octet-stream;base64,AAAAAAAAAAAAAAAAAACAPwAAAAAAAAAAAAAAAAAAgD8AAAAA"}],
        "bufferViews":[{"buffer":0,"byteLength":36}],
        "accessors":[{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3","min":[0,0,0],"max":[1,1,0]}],
        "meshes":[{"primitives":[{"attributes":{"POSITION":0}}]}]}"#;
    std::fs::write(d.join("plain.gltf"), plain).unwrap();
    fails(
        d,
        &["rig", "import", "plain.gltf", "-o", out],
        out,
        &["plain.gltf", "no morph targets"],
    );
    std::fs::write(d.join("junk.glb"), b"glTF\x02\0\0\0garbage").unwrap();
    fails(
        d,
        &["rig", "import", "junk.glb", "-o", out],
        out,
        &["junk.glb"],
    );
    fails(
        d,
        &["rig", "import", "plain.gltf", "-o", "plain.gltf"],
        "never",
        &["plain.gltf", "input"],
    );
    assert_eq!(
        std::fs::read_to_string(d.join("plain.gltf")).unwrap(),
        plain
    );
    std::fs::write(d.join("x.stl"), "solid").unwrap();
    fails(
        d,
        &["rig", "import", "x.stl", "-o", out],
        out,
        &["x.stl", "expected"],
    );

    // Rig files: corrupt, truncated, newer version, not a rig.
    let o = facecal(&["rig", "demo", "-o", "demo.rig"], d);
    assert!(o.status.success());
    let good = std::fs::read(d.join("demo.rig")).unwrap();
    std::fs::write(d.join("trunc.rig"), &good[..good.len() / 2]).unwrap();
    std::fs::write(d.join("junk.rig"), b"\x01\x02\x03 not a rig").unwrap();
    std::fs::write(d.join("empty.rig"), b"").unwrap();
    // The JSON header is a string inside the safetensors JSON: its quotes are escaped.
    let needle = br#"format_version\":1"#;
    let at = good
        .windows(needle.len())
        .position(|w| w == needle)
        .expect("version in header");
    let mut newer = good.clone();
    newer[at + needle.len() - 1] = b'7';
    std::fs::write(d.join("newer.rig"), &newer).unwrap();
    std::fs::write(d.join("c.csv"), "frame,jawOpen\n0,1\n").unwrap();
    for (rig, msg) in [
        ("trunc.rig", "not a facecal rig"),
        ("junk.rig", "not a facecal rig"),
        ("empty.rig", "empty"),
        ("newer.rig", "newer"),
    ] {
        fails(d, &["rig", "info", rig], "never", &[rig, msg]);
        fails(
            d,
            &["rig", "eval", rig, "--controls", "c.csv", "-o", "g.npy"],
            "g.npy",
            &[rig, msg],
        );
        fails(
            d,
            &["rig", "export", rig, "-o", "e.glb"],
            "e.glb",
            &[rig, msg],
        );
    }
    fails(
        d,
        &["rig", "info", "nothere.rig"],
        "never",
        &["nothere.rig"],
    );
    // Control tables.
    std::fs::write(d.join("bad.csv"), "frame,jawOpen,notAControl\n0,1,0\n").unwrap();
    fails(
        d,
        &[
            "rig",
            "eval",
            "demo.rig",
            "--controls",
            "bad.csv",
            "-o",
            "g.npy",
        ],
        "g.npy",
        &["bad.csv", "notAControl", "known controls"],
    );
    std::fs::write(d.join("num.csv"), "frame,jawOpen\n0,1\n1,abc\n").unwrap();
    fails(
        d,
        &[
            "rig",
            "eval",
            "demo.rig",
            "--controls",
            "num.csv",
            "-o",
            "g.npy",
        ],
        "g.npy",
        &["num.csv:3", "jawOpen", "abc"],
    );
    fails(
        d,
        &[
            "rig",
            "eval",
            "demo.rig",
            "--controls",
            "c.csv",
            "-o",
            "c.csv",
        ],
        "never",
        &["c.csv", "input"],
    );
    fails(
        d,
        &[
            "rig",
            "eval",
            "demo.rig",
            "--controls",
            "c.csv",
            "-o",
            "nodir/g.npy",
        ],
        "nodir",
        &["nodir"],
    );
    fails(
        d,
        &["rig", "export", "demo.rig", "-o", "demo.rig"],
        "never",
        &["demo.rig", "input"],
    );
    fails(
        d,
        &["rig", "export", "demo.rig", "-o", "x.fbx"],
        "x.fbx",
        &["x.fbx", "expected .glb"],
    );
    fails(
        d,
        &["rig", "export", "demo.rig", "-o", "nodir/x.glb"],
        "nodir",
        &["nodir"],
    );
    fails(
        d,
        &["rig", "demo", "-o", "nodir/demo.rig"],
        "nodir",
        &["nodir"],
    );
}

/// A neutral given as a (V, 3) `.npy` (what NumPy users write) is one mesh of V vertices for
/// `rig fit`, not V frames of one vertex.
#[test]
fn rig_fit_takes_a_vertices_by_3_npy_neutral() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let o = facecal(&["rig", "demo", "-o", "demo.rig"], d);
    assert!(o.status.success(), "{}", stderr(&o));
    use facecal::rig::RigExt;
    let rig = facecal::io::rigfile::RigFile::load(&d.join("demo.rig")).unwrap();
    let r = rig.rig.as_rig();
    let mut neutral = r.rest(r.params());
    for (i, x) in neutral.iter_mut().enumerate() {
        *x += 0.01 * ((i % 7) as f64 - 3.0);
    }
    let nv = neutral.len() / 3;
    facecal::io::npy::write_npy_f64(&d.join("n.npy"), &[nv, 3], &neutral).unwrap();
    let o = facecal(
        &[
            "rig",
            "fit",
            "--rig",
            "demo.rig",
            "--neutral",
            "n.npy",
            "-o",
            "fit.rig",
        ],
        d,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let fit = facecal::io::rigfile::RigFile::load(&d.join("fit.rig")).unwrap();
    let f = fit.rig.as_rig();
    let rest = f.rest(f.params());
    let err = rest
        .iter()
        .zip(&neutral)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(err < 1e-9, "the fitted rest is {err} off the neutral");
}
