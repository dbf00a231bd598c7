//! Robustness: readers return errors, never panic, on arbitrary or corrupted input.

use facecal::io::{obj, RigFile, RigMeta};
use facecal::rig::RigExt;
use proptest::prelude::*;
use std::path::Path;

fn demo_bytes() -> &'static [u8] {
    static BYTES: std::sync::OnceLock<Vec<u8>> = std::sync::OnceLock::new();
    BYTES.get_or_init(|| {
        let rig = facecal::rig::demo::demo_rig();
        RigFile::new(rig, RigMeta::default()).to_bytes().unwrap()
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn obj_parser_never_panics(s in "(v|vt|f|vn|#|g|x)?[ 0-9./eE+-naif\\n]{0,80}") {
        let _ = obj::parse_obj(Path::new("fuzz.obj"), s.as_bytes());
    }

    #[test]
    fn obj_parser_never_panics_on_bytes(b in proptest::collection::vec(any::<u8>(), 0..64)) {
        let _ = obj::parse_obj(Path::new("fuzz.obj"), &b);
    }

    #[test]
    fn rig_file_corruption_is_an_error_or_a_valid_rig(
        flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..4),
        cut in proptest::option::of(any::<prop::sample::Index>()),
    ) {
        let mut b = demo_bytes().to_vec();
        // Corrupt the header region mostly: that is where structure lives.
        let header_end = 8 + u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
        for (i, x) in flips {
            let k = i.index(header_end.min(b.len()));
            b[k] = x;
        }
        if let Some(c) = cut {
            b.truncate(c.index(b.len()));
        }
        if let Ok(f) = RigFile::from_bytes(Path::new("fuzz.rig"), &b) {
            // Whatever loads must be usable.
            let r = f.rig.as_rig();
            let c = vec![0.5; r.n_controls()];
            prop_assert_eq!(r.eval(&c, r.params()).len(), r.n_outputs());
        }
    }
}

/// A rig whose parameters hold a NaN is never written (it could not be read back), and the
/// message says why and what to do; nothing is left at the output path.
#[test]
fn rig_file_with_a_non_finite_parameter_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let mut rig = facecal::rig::demo::demo_rig();
    let mut theta = rig.params().to_vec();
    theta[3] = f64::NAN;
    rig.set_params(&theta);
    let out = dir.path().join("nan.rig");
    let e = RigFile::new(rig, RigMeta::default())
        .save(&out)
        .unwrap_err()
        .to_string();
    assert!(e.contains("nan.rig") && e.contains("not finite"), "{e}");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

/// Found by `cargo fuzz run gltf`: a primitive whose POSITION names a missing accessor made
/// the glTF crate's validation index out of bounds (a panic); it is a parse error naming the
/// field. (The reader now checks every index itself; the primitive has a morph target so that
/// the POSITION accessor is reached.)
#[test]
fn gltf_position_accessor_out_of_range_is_an_error() {
    let json = br#"{"asset":{"version":"2.0"},"meshes":[{"primitives":[{"attributes":{"POSITION":5},"targets":[{"POSITION":5}]}]}]}"#;
    for name in ["bad.gltf", "bad.glb"] {
        let e = facecal::io::gltf::parse_gltf_rig(Path::new(name), json, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains(name) && e.contains("POSITION"), "{e}");
    }
    let crash =
        include_bytes!("../fuzz/corpus/gltf/crash-65331424deca5859c550bf4f13658e33cbd55b6b");
    assert!(facecal::io::gltf::parse_gltf_rig(Path::new("crash.gltf"), crash, None).is_err());
}

/// Found by `cargo fuzz run npy` (a timeout): a `.npy` header of deeply nested brackets made
/// npyz's header parser backtrack exponentially; it is refused at once with a parse error.
#[test]
fn npy_header_with_deep_nesting_is_refused_quickly() {
    let input =
        include_bytes!("../fuzz/corpus/npy/timeout-06d0e75a6079efd845fe443752b5d4496f7ed0ce");
    let t = std::time::Instant::now();
    let e = facecal::io::npy::parse_array_bytes(Path::new("deep.npy"), input, None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("deep.npy") && e.contains("nests brackets"),
        "{e}"
    );
    assert!(t.elapsed().as_secs_f64() < 1.0);
    // A valid array still reads.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("ok.npy");
    facecal::io::npy::write_npy_f64(&p, &[2, 1], &[1.0, 2.0]).unwrap();
    assert_eq!(
        facecal::io::npy::read_array(&p, None).unwrap().data,
        [1.0, 2.0]
    );
}

/// Found by the second and third `cargo fuzz run gltf`: indices of a float accessor, and a
/// TEXCOORD_0 accessor of a type the glTF crate's reader does not expect, made it hit
/// `unreachable!`. Float indices are a parse error naming the file and the accessor; an int16
/// TEXCOORD_0 (valid under KHR_mesh_quantization) now reads, its UVs left out.
#[test]
fn gltf_accessors_of_unexpected_types_are_errors() {
    let crash =
        include_bytes!("../fuzz/corpus/gltf/crash-6847d8e5cc82788ae0b4c5a663492e52ccaea4bc");
    let e = facecal::io::gltf::parse_gltf_rig(Path::new("crash.glb"), crash, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("crash.glb") && e.contains("accessor"), "{e}");
    let crash =
        include_bytes!("../fuzz/corpus/gltf/crash-e1495f7bf47fe97466ca3bab6796afbed5d01151");
    let rig = facecal::io::gltf::parse_gltf_rig(Path::new("crash.glb"), crash, None).unwrap();
    assert!(rig.topology().is_none_or(|t| t.uvs.is_empty()));
    // Found by the fourth run: a relative buffer URI that does not percent-decode to UTF-8
    // (the glTF crate unwraps the decoding).
    let crash =
        include_bytes!("../fuzz/corpus/gltf/crash-c84e88c89c85d7114292c63a6fc2990e9d8a0b55");
    let e = facecal::io::gltf::parse_gltf_rig(Path::new("crash.glb"), crash, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("crash.glb"), "{e}");
}

/// Found by `cargo fuzz run npy` (an out-of-memory): a 67-byte `.npy` whose header length field
/// says 4 GB made npyz allocate it; a header asking for a huge shape over a few bytes of data
/// must not allocate the shape either. Both are errors naming the file.
#[test]
fn npy_lengths_beyond_the_file_are_refused() {
    let input: &[u8] =
        include_bytes!("../fuzz/corpus/npy/oom-79a51f66a794f614f2dcc57161887bba27dfc182");
    let e = facecal::io::npy::parse_array_bytes(Path::new("big.npy"), input, None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("big.npy") && e.contains("runs past the end"),
        "{e}"
    );
    let mut header =
        b"{'descr': '<f8', 'fortran_order': False, 'shape': (100000000000, 3), }".to_vec();
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(b' ');
    }
    header.push(b'\n');
    let mut npy = b"\x93NUMPY\x01\x00".to_vec();
    npy.extend_from_slice(&(header.len() as u16).to_le_bytes());
    npy.extend_from_slice(&header);
    npy.extend_from_slice(&[0u8; 48]);
    let e = facecal::io::npy::parse_array_bytes(Path::new("shape.npy"), &npy, None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("shape.npy") && e.contains("needs") && e.contains("holds 48"),
        "{e}"
    );
}
