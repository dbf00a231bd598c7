//! Helpers shared by the integration tests that run the `facecal` binary.
#![allow(dead_code)]

use std::path::Path;
use std::process::Command;

/// Runs the binary with `args`.
pub fn facecal(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(args)
        .output()
        .expect("run facecal")
}

/// Runs the binary, asserts success, returns stdout.
pub fn ok(args: &[&str]) -> String {
    let out = facecal(args);
    assert!(
        out.status.success(),
        "facecal {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The control MAE of `rig` on `take` in a `demo.json` (its `scores`).
pub fn demo_mae(demo: &serde_json::Value, rig: &str, take: &str) -> f64 {
    demo["scores"]
        .as_array()
        .expect("demo.json has scores")
        .iter()
        .find(|s| s["rig"] == rig && s["take"] == take)
        .unwrap_or_else(|| panic!("demo.json scores {rig} on {take}"))["control_mae"]
        .as_f64()
        .expect("a control MAE")
}

/// `d/f` as a string argument.
pub fn p(d: &Path, f: &str) -> String {
    d.join(f).to_str().unwrap().to_string()
}

/// `rig demo -o d/demo.rig`, then `synth performer --seed SEED -o d/perf` on it; returns the
/// path of the performer's expression set (`d/perf/expressions.toml`).
pub fn demo_performer(d: &Path, seed: u64) -> String {
    ok(&["rig", "demo", "-o", &p(d, "demo.rig")]);
    let seed = seed.to_string();
    ok(&[
        "synth",
        "performer",
        "--rig",
        &p(d, "demo.rig"),
        "--seed",
        &seed,
        "-o",
        &p(d, "perf"),
    ]);
    p(d, "perf/expressions.toml")
}

/// The ICT-FaceKit folder: `$FACECAL_ICT_DIR`, else `<repo>/../shared/data/ict-facekit`.
/// `None` (with a visible SKIPPED message) when it is missing, unless `FACECAL_REQUIRE_DATA=1`,
/// which makes a missing data set a failure. The tests that call it are marked
/// `#[cfg_attr(facecal_no_ict, ignore = …)]`, so without the data at build time (`build.rs`)
/// they are reported as ignored; this check covers data removed after the build.
pub fn ict_dir() -> Option<std::path::PathBuf> {
    use std::io::Write;
    let dir = std::env::var_os("FACECAL_ICT_DIR")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| {
            std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/data/ict-facekit")
        });
    if dir.join("generic_neutral_mesh.obj").is_file() {
        return Some(dir);
    }
    assert!(
        std::env::var("FACECAL_REQUIRE_DATA").as_deref() != Ok("1"),
        "ICT data not found at {} and FACECAL_REQUIRE_DATA=1",
        dir.display()
    );
    let _ = writeln!(
        std::io::stderr(),
        "SKIPPED: ICT data not found at {}",
        dir.display()
    );
    None
}
