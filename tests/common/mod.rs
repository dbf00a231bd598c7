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
