//! Validates exported glTF files with the Khronos glTF-Validator. Runs only when the env var
//! `FACECAL_GLTF_VALIDATOR` names `scripts/validate-gltf.mjs` (`.ci/run` sets it); otherwise the test
//! is reported as ignored with that reason (`build.rs`).

use facecal::io::gltf::{write_gltf_with, GltfAnimation, Interpolation};
use facecal::rig::RigExt;
use std::io::Write;
use std::path::Path;
use std::process::Command;

fn validate(script: &str, file: &Path) {
    let out = Command::new("node")
        .arg(script)
        .arg(file)
        .output()
        .expect("run node");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("{text}");
    assert!(
        out.status.success(),
        "glTF-Validator reported errors for {}:\n{text}",
        file.display()
    );
}

#[test]
#[cfg_attr(
    facecal_no_gltf_validator,
    ignore = "needs FACECAL_GLTF_VALIDATOR=scripts/validate-gltf.mjs (and node with gltf-validator)"
)]
fn exported_gltf_passes_the_khronos_validator() {
    let Ok(script) = std::env::var("FACECAL_GLTF_VALIDATOR") else {
        // The real stderr, not the harness's captured eprintln, so the skip is visible.
        let _ = writeln!(
            std::io::stderr(),
            "SKIPPED: set FACECAL_GLTF_VALIDATOR=scripts/validate-gltf.mjs to validate glTF exports"
        );
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let rig = facecal::rig::demo::demo_rig();
    let n = rig.n_controls();
    let frames: Vec<Vec<f64>> = (0..12)
        .map(|k| {
            (0..n)
                .map(|j| if (j + k) % 5 == 0 { 0.8 } else { 0.0 })
                .collect()
        })
        .collect();
    for (name, interp) in [
        ("demo.glb", Interpolation::Linear),
        ("demo.gltf", Interpolation::Step),
    ] {
        let p = dir.path().join(name);
        let anim = GltfAnimation {
            frames: &frames,
            fps: 24.0,
            interpolation: interp,
        };
        write_gltf_with(&p, &rig, Some(&anim)).unwrap();
        validate(&script, &p);
    }
    let p = dir.path().join("static.glb");
    facecal::io::gltf::write_gltf(&p, &rig, None).unwrap();
    validate(&script, &p);
    // A rig whose UV indices differ from its vertex indices (vertex splitting) with a quad,
    // a triangle and a zero shape.
    let neutral = vec![
        0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 0.0, 2.0, 0.5, 0.0,
    ];
    let mut d = vec![0.0; 15];
    d[14] = 0.5;
    let shapes = vec![
        facecal::rig::Shape::from_dense("lift", &d, Some(0.0)),
        facecal::rig::Shape::from_dense("nothing", &[0.0; 15], Some(0.0)),
    ];
    let mut r = facecal::rig::BlendshapeRig::new(neutral, shapes).unwrap();
    r.set_topology(Some(facecal::rig::Topology {
        faces: vec![vec![0, 1, 2, 3], vec![1, 4, 2]],
        uvs: vec![
            [0.0, 0.0],
            [0.5, 0.0],
            [0.5, 1.0],
            [0.0, 1.0],
            [0.6, 0.0],
            [1.0, 0.5],
            [0.6, 1.0],
        ],
        face_uvs: vec![vec![0, 1, 2, 3], vec![4, 5, 6]],
    }));
    let p = dir.path().join("split.glb");
    facecal::io::gltf::write_gltf(&p, &r, None).unwrap();
    validate(&script, &p);
    let back = facecal::io::gltf::read_gltf_rig(&p).unwrap();
    assert_eq!(back.topology().unwrap().faces, r.topology().unwrap().faces);
    assert_eq!(back.n_vertices(), 5);
}
