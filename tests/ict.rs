//! The ICT-FaceKit folder, imported unchanged. Data: `$FACECAL_ICT_DIR`, else
//! `<repo>/../shared/data/ict-facekit`. When missing, the tests are reported as ignored
//! with that reason (`build.rs`), unless `FACECAL_REQUIRE_DATA=1` (CI), where they fail.

use facecal::io::{self, ImportOptions, RigFile, RigMeta};
use facecal::rig::{BlendshapeRig, LandmarkSet, RigExt};
use rayon::prelude::*;
use std::path::PathBuf;
use std::sync::OnceLock;

mod common;
use common::ict_dir;

/// The import, once per test binary: the folder, the rig and its landmark set.
fn ict() -> Option<&'static (PathBuf, BlendshapeRig, Option<LandmarkSet>)> {
    static RIG: OnceLock<Option<(PathBuf, BlendshapeRig, Option<LandmarkSet>)>> = OnceLock::new();
    RIG.get_or_init(|| {
        let dir = ict_dir()?;
        let (rig, report) = io::import_rig(&dir, &ImportOptions::default()).expect("ICT import");
        assert_eq!(report.units, "cm");
        Some((dir, rig, report.landmarks))
    })
    .as_ref()
}

#[test]
#[cfg_attr(
    facecal_no_ict,
    ignore = "needs the ICT-FaceKit data (FACECAL_ICT_DIR or ../shared/data/ict-facekit)"
)]
fn ict_records_its_68_landmarks_and_a_2d_landmark_tracker_inverts_them() {
    use facecal::rig::LandmarkRig;
    use facecal::tracker::{bounded::BoundedTracker, TrackRequest, Tracker};
    let Some((dir, rig, set)) = ict() else { return };
    let set = set.clone().expect("ICT ships landmarks");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("vertex_indices.json")).unwrap())
            .unwrap();
    let verts: Vec<u32> = json["idx_to_landmark_verts"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as u32)
        .collect();
    assert_eq!(set.len(), 68);
    assert_eq!(set.rigid.len(), 9);
    for (l, v) in set.points.iter().zip(&verts) {
        assert_eq!(l.vertices[0], *v);
    }
    let theta = rig.params().to_vec();
    let (set, cam) = facecal::synth::view::default_view(rig, &theta, Some(set));
    let view = LandmarkRig::new(rig, &theta, set, Some(cam)).unwrap();
    let unseen = facecal::experiment::unseen_controls(&view, &theta);
    // The eyes' gaze and a few others move no landmark; the mouth, jaw, brows and lids do.
    for name in ["jawOpen", "mouthSmile_L", "browInnerUp_R", "eyeBlink_L"] {
        let j = rig.control_index(name).unwrap();
        assert!(!unseen.contains(&j), "{name} is unseen");
    }
    let n = rig.n_controls();
    let mut c = vec![0.0; n];
    for (name, v) in [
        ("jawOpen", 0.6),
        ("mouthSmile_L", 0.5),
        ("browInnerUp_R", 0.4),
    ] {
        c[rig.control_index(name).unwrap()] = v;
    }
    let target = view.eval(&c, &theta);
    let tracker = BoundedTracker::new(Default::default());
    let prep = tracker.prepare(&view, &theta).unwrap();
    let r = prep.track(&TrackRequest::new(&target)).unwrap();
    assert!(r.converged);
    for name in ["jawOpen", "mouthSmile_L", "browInnerUp_R"] {
        let j = rig.control_index(name).unwrap();
        assert!(
            (r.controls[j] - c[j]).abs() < 0.1,
            "{name}: {} vs {}",
            r.controls[j],
            c[j]
        );
    }
    // In pixels, the tracked landmarks sit on the target.
    let px = view.pixels_of(&facecal::linalg::sub(
        &view.eval(&r.controls, &theta),
        &target,
    ));
    let rms = (px.iter().map(|x| x * x).sum::<f64>() / px.len() as f64).sqrt();
    assert!(rms < 0.05, "landmark RMS {rms} px");
}

#[test]
#[cfg_attr(
    facecal_no_ict,
    ignore = "needs the ICT-FaceKit data (FACECAL_ICT_DIR or ../shared/data/ict-facekit)"
)]
fn ict_imports_unchanged() {
    let Some((dir, rig, _)) = ict() else { return };
    assert_eq!(rig.n_vertices(), 26_719);
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("vertex_indices.json")).unwrap())
            .unwrap();
    let listed: Vec<String> = json["expressions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    assert_eq!(listed.len(), 53);
    // The 53 listed expressions first, in order, then the extra shape files of the folder.
    assert_eq!(&rig.control_names()[..53], &listed[..]);
    let extra: Vec<&str> = rig.control_names()[53..]
        .iter()
        .map(String::as_str)
        .collect();
    for name in extra.iter() {
        assert!(dir.join(format!("{name}.obj")).is_file());
        assert!(!name.starts_with("identity"));
    }
    for n in [
        "cheekRaiser_L",
        "cheekRaiser_R",
        "PupilDilate_L",
        "PupilDilate_R",
    ] {
        if dir.join(format!("{n}.obj")).is_file() {
            assert!(extra.contains(&n), "{n} should be a control");
        }
    }
    let t = rig.topology().expect("faces kept");
    assert_eq!(t.n_faces(), 26_384);
    assert!(
        t.faces.iter().filter(|f| f.len() == 4).count() > 25_000,
        "quads kept"
    );
    assert!(
        !t.face_uvs.is_empty() && t.uvs.len() > rig.n_vertices(),
        "separate UV indices kept"
    );
    // Sparse storage: exact zero deltas dropped.
    assert!(rig.n_params() < 3 * rig.n_vertices() * rig.n_controls());
}

#[test]
#[cfg_attr(
    facecal_no_ict,
    ignore = "needs the ICT-FaceKit data (FACECAL_ICT_DIR or ../shared/data/ict-facekit)"
)]
fn ict_each_control_reproduces_its_obj() {
    let Some((dir, rig, _)) = ict() else { return };
    let theta = rig.params();
    let worst: Vec<(String, f64)> = (0..rig.n_controls())
        .into_par_iter()
        .map(|j| {
            let name = &rig.control_names()[j];
            let m = io::read_mesh(&dir.join(format!("{name}.obj"))).unwrap();
            let mut c = vec![0.0; rig.n_controls()];
            c[j] = 1.0;
            let v = rig.eval(&c, theta);
            let err = v
                .iter()
                .zip(&m.positions)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            (name.clone(), err)
        })
        .collect();
    for (name, err) in worst {
        assert!(err < 1e-5, "{name}: max error {err}");
    }
    let n = io::read_mesh(&dir.join("generic_neutral_mesh.obj")).unwrap();
    assert_eq!(rig.rest(theta), n.positions);
}

#[test]
#[cfg_attr(
    facecal_no_ict,
    ignore = "needs the ICT-FaceKit data (FACECAL_ICT_DIR or ../shared/data/ict-facekit)"
)]
fn ict_rig_file_round_trip_and_exports() {
    let Some((dir, rig, _)) = ict() else { return };
    let t = tempfile::tempdir().unwrap();
    let p = t.path().join("ict.rig");
    RigFile::new(
        rig.clone(),
        RigMeta {
            units: "cm".into(),
            ..Default::default()
        },
    )
    .save(&p)
    .unwrap();
    let t0 = std::time::Instant::now();
    let back = RigFile::load(&p).unwrap();
    eprintln!("ICT rig file load: {:.3} s", t0.elapsed().as_secs_f64());
    let b = back.rig.as_blendshape().unwrap();
    assert_eq!(b.params(), rig.params());
    assert_eq!(b.neutral(), rig.neutral());
    assert_eq!(b.control_names(), rig.control_names());
    assert_eq!(b.topology(), rig.topology());
    // glTF export → import: same controls, same faces (quads restored), f32 precision.
    let g = t.path().join("ict.glb");
    io::gltf::write_gltf(&g, rig, None).unwrap();
    let from_gltf = io::gltf::read_gltf_rig(&g).unwrap();
    assert_eq!(from_gltf.control_names(), rig.control_names());
    assert_eq!(
        from_gltf.topology().unwrap().faces,
        rig.topology().unwrap().faces
    );
    let c: Vec<f64> = (0..rig.n_controls())
        .map(|j| if j % 7 == 0 { 0.6 } else { 0.0 })
        .collect();
    // The export is in metres (glTF's unit; its node scales ICT's cm by 0.01).
    let k = io::gltf::metres_per_unit(rig).unwrap();
    assert!((k - 0.01).abs() < 1e-15, "{k}");
    let a = from_gltf.eval(&c, from_gltf.params());
    let e = rig.eval(&c, rig.params());
    let err = a
        .iter()
        .zip(&e)
        .map(|(x, y)| (x / k - y).abs())
        .fold(0.0, f64::max);
    assert!(err < 1e-4, "glTF round trip error {err}");
    // Identity: the neutral of another person, same topology.
    let id = dir.join("identity000.obj");
    if id.is_file() {
        let opts = ImportOptions {
            identity: Some(id.clone()),
            ..Default::default()
        };
        let (r, _) = io::import_rig(dir, &opts).unwrap();
        assert_eq!(r.neutral(), io::read_mesh(&id).unwrap().positions);
        assert_eq!(r.params(), rig.params());
    }
    // The result does not depend on the number of threads.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let (one, _) = pool
        .install(|| io::import_rig(dir, &ImportOptions::default()))
        .unwrap();
    assert_eq!(one.params(), rig.params());
    assert_eq!(one.neutral(), rig.neutral());
    assert_eq!(one.control_names(), rig.control_names());
    // --exclude.
    let opts = ImportOptions {
        exclude: vec!["jawOpen".into()],
        ..Default::default()
    };
    let (r, rep) = io::import_rig(dir, &opts).unwrap();
    assert_eq!(r.n_controls(), rig.n_controls() - 1);
    assert!(r.control_index("jawOpen").is_none());
    assert_eq!(rep.excluded, vec!["jawOpen".to_string()]);
}
