//! Marks the build when a test's data or outside tool is missing, so that the tests needing it
//! are reported as ignored (with the reason) instead of passing without running:
//! - `facecal_no_ict`: neither `$FACECAL_ICT_DIR` nor `../shared/data/ict-facekit` holds
//!   `generic_neutral_mesh.obj`, and `FACECAL_REQUIRE_DATA` is not `1` (with it, those tests
//!   run and fail naming the folder);
//! - `facecal_no_gltf_validator`: `FACECAL_GLTF_VALIDATOR` is not set (`.ci/run` sets it);
//! - `facecal_no_blender`: `$FACECAL_BLENDER` (default `blender`) does not run and
//!   `FACECAL_REQUIRE_BLENDER` is not set;
//! - `facecal_no_script`: util-linux `script` (a terminal for the progress test) does not run.
//!
//! Nothing but tests reads these flags.

use std::path::PathBuf;
use std::process::Command;

fn runs(program: &str) -> bool {
    Command::new(program)
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success())
}

fn main() {
    for flag in [
        "facecal_no_ict",
        "facecal_no_gltf_validator",
        "facecal_no_blender",
        "facecal_no_script",
    ] {
        println!("cargo::rustc-check-cfg=cfg({flag})");
    }
    println!("cargo::rerun-if-changed=build.rs");
    for var in [
        "FACECAL_ICT_DIR",
        "FACECAL_REQUIRE_DATA",
        "FACECAL_GLTF_VALIDATOR",
        "FACECAL_BLENDER",
        "FACECAL_REQUIRE_BLENDER",
        "PATH",
    ] {
        println!("cargo::rerun-if-env-changed={var}");
    }
    let dir = std::env::var_os("FACECAL_ICT_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_default())
                .join("../shared/data/ict-facekit")
        });
    let marker = dir.join("generic_neutral_mesh.obj");
    // A path that does not exist makes Cargo rerun this script on every build, so the data
    // appearing later is noticed.
    println!("cargo::rerun-if-changed={}", marker.display());
    let required = std::env::var("FACECAL_REQUIRE_DATA").as_deref() == Ok("1");
    if !marker.is_file() && !required {
        println!("cargo::rustc-cfg=facecal_no_ict");
    }
    if std::env::var_os("FACECAL_GLTF_VALIDATOR").is_none() {
        println!("cargo::rustc-cfg=facecal_no_gltf_validator");
    }
    let blender = std::env::var("FACECAL_BLENDER").unwrap_or_else(|_| "blender".into());
    if std::env::var_os("FACECAL_REQUIRE_BLENDER").is_none() && !runs(&blender) {
        println!("cargo::rustc-cfg=facecal_no_blender");
    }
    if !runs("script") {
        println!("cargo::rustc-cfg=facecal_no_script");
    }
}
