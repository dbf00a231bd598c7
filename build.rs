//! Marks the build when the ICT-FaceKit data is missing, so that the tests that read it are
//! reported as ignored (with the reason) instead of passing without running: `cfg
//! facecal_no_ict` is set when neither `$FACECAL_ICT_DIR` nor `../shared/data/ict-facekit`
//! holds `generic_neutral_mesh.obj`, unless `FACECAL_REQUIRE_DATA=1` (then those tests run
//! and fail naming the folder). Nothing else in the crate reads the flag.

use std::path::PathBuf;

fn main() {
    println!("cargo::rustc-check-cfg=cfg(facecal_no_ict)");
    println!("cargo::rerun-if-changed=build.rs");
    println!("cargo::rerun-if-env-changed=FACECAL_ICT_DIR");
    println!("cargo::rerun-if-env-changed=FACECAL_REQUIRE_DATA");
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
}
