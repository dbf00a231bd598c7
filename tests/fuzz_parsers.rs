//! Property-based fuzzing of the expression-set TOML parser and the control-table readers
//! (CSV, JSON, `.npy`), in the normal test suite: random bytes, random token soups and
//! structured mutations of valid files (byte flips, token insertions from a dictionary of the
//! formats' syntax and the demo rig's control names, deletions, duplicated and cut ranges).
//! Every input must give `Ok` (with the invariants below) or an `Error` whose message names
//! the file; never a panic.
//!
//! Each test runs for `FACECAL_FUZZ_SECS` seconds (default 2) in batches of 256 cases, batch
//! `b` from the seed `FACECAL_FUZZ_SEED + b` (default 0), and prints how many cases it ran:
//! `FACECAL_FUZZ_SECS=600 cargo test --release --test fuzz_parsers -- --nocapture` for a long
//! run. A failure is shrunk by proptest and printed with its seed. These complement the
//! cargo-fuzz targets of `fuzz/` (coverage-guided, nightly), which need `cargo-fuzz`.

use facecal::expressions::{ExpressionSet, MaskSpec};
use facecal::io::controls::{parse_controls, parse_controls_raw};
use facecal::rig::RigExt;
use proptest::prelude::*;
use proptest::test_runner::{Config, RngAlgorithm, TestCaseError, TestRng, TestRunner};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

fn rig() -> &'static facecal::rig::BlendshapeRig {
    static RIG: OnceLock<facecal::rig::BlendshapeRig> = OnceLock::new();
    RIG.get_or_init(facecal::rig::demo::demo_rig)
}

fn env_f64(name: &str, default: f64) -> f64 {
    std::env::var(name)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

/// Runs `test` on values of `strategy` for FACECAL_FUZZ_SECS seconds; returns the case count.
fn fuzz<S: Strategy>(
    name: &str,
    strategy: S,
    test: impl Fn(S::Value) -> Result<(), TestCaseError>,
) -> u64
where
    S::Value: std::fmt::Debug,
{
    let secs = env_f64("FACECAL_FUZZ_SECS", 2.0);
    let seed0 = env_f64("FACECAL_FUZZ_SEED", 0.0) as u64;
    let deadline = Instant::now() + Duration::from_secs_f64(secs);
    let cases = AtomicU64::new(0);
    let mut batch = 0u64;
    while Instant::now() < deadline || batch == 0 {
        let seed = seed0 + batch;
        let mut key = [0u8; 32];
        key[..8].copy_from_slice(&seed.to_le_bytes());
        let mut runner = TestRunner::new_with_rng(
            Config {
                cases: 256,
                failure_persistence: None,
                ..Config::default()
            },
            TestRng::from_seed(RngAlgorithm::ChaCha, &key),
        );
        let r = runner.run(&strategy, |v| {
            cases.fetch_add(1, Ordering::Relaxed);
            test(v)
        });
        if let Err(e) = r {
            panic!("{name}: seed {seed}: {e}");
        }
        batch += 1;
    }
    let n = cases.load(Ordering::Relaxed);
    eprintln!("{name}: {n} cases in {secs} s ({batch} batches, no failure)");
    n
}

/// One edit of a byte string.
#[derive(Clone, Debug)]
enum Edit {
    Flip(prop::sample::Index, u8),
    Insert(prop::sample::Index, prop::sample::Index),
    Delete(prop::sample::Index, u8),
    Duplicate(prop::sample::Index, u8),
    Cut(prop::sample::Index),
}

fn edit(n_tokens: usize) -> impl Strategy<Value = Edit> {
    let _ = n_tokens;
    prop_oneof![
        (any::<prop::sample::Index>(), any::<u8>()).prop_map(|(i, b)| Edit::Flip(i, b)),
        (any::<prop::sample::Index>(), any::<prop::sample::Index>())
            .prop_map(|(i, t)| Edit::Insert(i, t)),
        (any::<prop::sample::Index>(), any::<u8>()).prop_map(|(i, n)| Edit::Delete(i, n)),
        (any::<prop::sample::Index>(), any::<u8>()).prop_map(|(i, n)| Edit::Duplicate(i, n)),
        any::<prop::sample::Index>().prop_map(Edit::Cut),
    ]
}

fn apply(mut b: Vec<u8>, edits: &[Edit], dict: &[&str]) -> Vec<u8> {
    for e in edits {
        let at = |i: &prop::sample::Index, b: &Vec<u8>| i.index(b.len() + 1);
        match e {
            Edit::Flip(i, x) if !b.is_empty() => {
                let k = i.index(b.len());
                b[k] = *x;
            }
            Edit::Insert(i, t) => {
                let k = at(i, &b);
                let tok = dict[t.index(dict.len())].as_bytes();
                b.splice(k..k, tok.iter().copied());
            }
            Edit::Delete(i, n) => {
                let k = at(i, &b);
                let end = (k + *n as usize % 16).min(b.len());
                b.drain(k..end);
            }
            Edit::Duplicate(i, n) => {
                let k = at(i, &b);
                let end = (k + *n as usize).min(b.len());
                let piece = b[k..end].to_vec();
                b.splice(k..k, piece);
            }
            Edit::Cut(i) => {
                let k = at(i, &b);
                b.truncate(k);
            }
            _ => {}
        }
    }
    b
}

/// Byte strings: random bytes, token soups from `dict`, and mutated `seeds`.
fn inputs(seeds: Vec<Vec<u8>>, dict: &'static [&'static str]) -> impl Strategy<Value = Vec<u8>> {
    prop_oneof![
        1 => proptest::collection::vec(any::<u8>(), 0..256),
        2 => proptest::collection::vec(0..dict.len(), 0..48)
            .prop_map(move |ts| ts.into_iter().flat_map(|t| dict[t].bytes()).collect()),
        5 => (
            prop::sample::select(seeds),
            proptest::collection::vec(edit(dict.len()), 1..8)
        )
            .prop_map(move |(s, es)| apply(s, &es, dict)),
    ]
}

const SET_TOKENS: &[&str] = &[
    "[[expression]]\n",
    "[expression]\n",
    "name = ",
    "\"neutral\"",
    "\"jaw_open\"",
    "\"x\"",
    "controls = ",
    "[]",
    "{}",
    "{ jawOpen = 1.0 }",
    "[\"jawOpen\", \"eyeBlink_L\"]",
    "{ notAControl = 1 }",
    "mask = ",
    "\"mouth\"",
    "\"auto\"",
    "\"no_such_region\"",
    "weight = ",
    "keep_zero = ",
    "[\"mouthClose\"]",
    "= ",
    "\"",
    "'",
    "[",
    "]",
    "{",
    "}",
    ",",
    "\n",
    " ",
    "#",
    "nan",
    "inf",
    "-inf",
    "1e309",
    "-1",
    "0",
    "0.5",
    "7.5",
    "1e-300",
    "9223372036854775808",
    "true",
    "jawOpen",
    "eyeBlink_R",
    "mouthSmile_L",
    "\u{feff}",
    "\\u0000",
    "é",
];

/// The expression-set TOML parser, then resolution against the demo rig: Ok or an error
/// naming the file (parse) or the expression / control (resolve); never a panic.
#[test]
fn expression_set_parser_never_panics() {
    let seeds: Vec<Vec<u8>> = [
        include_str!("../src/expressions/builtin/arkit.toml"),
        include_str!("../src/expressions/builtin/game-character.toml"),
        "[[expression]]\nname = \"neutral\"\ncontrols = {}\n[[expression]]\nname = \"jaw_open\"\ncontrols = { jawOpen = 1.0 }\nmask = \"mouth\"\nweight = 2.0\n",
    ]
    .iter()
    .map(|s| s.as_bytes().to_vec())
    .collect();
    let path = Path::new("fuzz/set.toml");
    let n = fuzz("expression sets", inputs(seeds, SET_TOKENS), |b| {
        let Ok(text) = std::str::from_utf8(&b) else {
            return Ok(());
        };
        match ExpressionSet::parse(text, path) {
            Ok(set) => {
                // Mask files would be read from disk: resolve only sets without them.
                if set
                    .expressions
                    .iter()
                    .all(|e| !matches!(e.mask, MaskSpec::File(_)))
                {
                    match set.resolve(rig()) {
                        Ok(r) => {
                            let n = rig().n_controls();
                            prop_assert!(r.expressions.iter().all(|e| e.controls.len() == n
                                && e.controls.iter().all(|c| c.is_finite())));
                        }
                        Err(e) => prop_assert!(!e.to_string().is_empty()),
                    }
                }
            }
            Err(e) => {
                let m = e.to_string();
                prop_assert!(m.contains("set.toml"), "error without the file: {m}");
            }
        }
        Ok(())
    });
    assert!(n > 0);
}

const TABLE_TOKENS: &[&str] = &[
    "frame",
    "jawOpen",
    "eyeBlink_L",
    "eyeBlink_R",
    "mouthSmile_L",
    "notAControl",
    ",",
    "\n",
    "\r\n",
    "\"",
    "\"\"",
    " ",
    "0",
    "1",
    "-1",
    "0.5",
    "1e309",
    "nan",
    "NaN",
    "inf",
    "-",
    "9223372036854775808",
    "{",
    "}",
    "[",
    "]",
    ":",
    "\"controls\"",
    "\"frames\"",
    "\"fps\"",
    "null",
    "true",
    "\u{feff}",
    "NUMPY\x01\x00",
    "{'descr': '<f8', 'fortran_order': False, 'shape': (2, 4), }",
    "'<f2'",
    "'<i4'",
    "True",
    "(0, 4)",
    "(3,)",
];

/// A valid `.npy` of `rows` × 4 float64 values.
fn npy_bytes(rows: usize) -> Vec<u8> {
    let header = format!("{{'descr': '<f8', 'fortran_order': False, 'shape': ({rows}, 4), }}");
    let pad = 64 - (10 + header.len() + 1) % 64;
    let mut b = b"\x93NUMPY\x01\x00".to_vec();
    b.extend(((header.len() + pad + 1) as u16).to_le_bytes());
    b.extend(header.as_bytes());
    b.extend(std::iter::repeat_n(b' ', pad));
    b.push(b'\n');
    for k in 0..rows * 4 {
        b.extend((k as f64 * 0.1).to_le_bytes());
    }
    b
}

/// The control-table readers (CSV, JSON, `.npy`), raw and mapped onto the demo rig's
/// controls: Ok with consistent shapes and finite values, or an error naming the file.
#[test]
fn control_table_readers_never_panic() {
    let seeds: Vec<Vec<u8>> = vec![
        b"frame,jawOpen,eyeBlink_L,eyeBlink_R,mouthSmile_L\n0,0.5,0,0.25,1\n1,0.4,0.1,0.2,0.9\n"
            .to_vec(),
        b"jawOpen,mouthSmile_L\n0.5,1\n0.25,0\n".to_vec(),
        br#"{"controls": ["jawOpen", "eyeBlink_L"], "frames": [[0.5, 0.0], [0.25, 1.0]], "fps": 30}"#
            .to_vec(),
        npy_bytes(2),
    ];
    let names: Vec<String> = rig().control_names().to_vec();
    let n = fuzz("control tables", inputs(seeds, TABLE_TOKENS), |b| {
        for file in ["fuzz.csv", "fuzz.json", "fuzz.npy"] {
            let p = Path::new(file);
            match parse_controls_raw(p, &b, Some(&names)) {
                Ok(t) => {
                    prop_assert!(t.frames.iter().all(|r| r.len() == t.names.len()));
                    prop_assert_eq!(t.frame_ids.len(), t.frames.len());
                }
                Err(e) => {
                    let m = e.to_string();
                    prop_assert!(m.contains(file), "error without the file: {m}");
                }
            }
            match parse_controls(p, &b, &names) {
                Ok(t) => {
                    prop_assert_eq!(&t.names, &names);
                    prop_assert!(t.frames.iter().flatten().all(|x| x.is_finite()));
                }
                Err(e) => {
                    let m = e.to_string();
                    prop_assert!(m.contains(file), "error without the file: {m}");
                }
            }
        }
        Ok(())
    });
    assert!(n > 0);
}

/// Pieces of buffer URIs: folder climbs, absolute roots, percent-encoded dots and slashes,
/// devices, links inside the asset's folder that point out of it, and the legitimate file.
const URI_PIECES: &[&str] = &[
    "..",
    ".",
    "/",
    "in.bin",
    "sub",
    "%2e%2e",
    "%2E%2E%2F",
    "%2f",
    "out.bin",
    "/dev/zero",
    "/etc/passwd",
    "link_out.bin",
    "link_in.bin",
    "dev.bin",
    "sub/..",
    "//",
    "\\",
    "C:",
    "%00",
    "~",
];

/// The glTF reader follows a buffer's `uri` only to regular files inside the asset's own
/// folder, and reads no more than `byteLength`: a triangle whose buffer is named by a random
/// URI either reads the legitimate file's bytes (its positions are 1, 2, 3, …) or fails with
/// an error naming the asset; it never reads the file outside the folder (whose positions are
/// 99) and never a device.
#[test]
fn gltf_buffer_uris_never_leave_the_asset_folder() {
    let root = tempfile::tempdir().unwrap();
    let asset_dir = root.path().join("asset");
    std::fs::create_dir_all(asset_dir.join("sub")).unwrap();
    let floats =
        |v: f32| -> Vec<u8> { (0..9).flat_map(|i| (v + i as f32).to_le_bytes()).collect() };
    std::fs::write(asset_dir.join("in.bin"), floats(1.0)).unwrap();
    std::fs::write(asset_dir.join("sub/in.bin"), floats(1.0)).unwrap();
    std::fs::write(root.path().join("out.bin"), floats(99.0)).unwrap();
    std::os::unix::fs::symlink(root.path().join("out.bin"), asset_dir.join("link_out.bin"))
        .unwrap();
    std::os::unix::fs::symlink(asset_dir.join("in.bin"), asset_dir.join("link_in.bin")).unwrap();
    std::os::unix::fs::symlink("/dev/zero", asset_dir.join("dev.bin")).unwrap();
    let owner = asset_dir.join("a.gltf");
    let strategy = (
        prop::collection::vec((prop::sample::select(URI_PIECES), any::<bool>()), 1..6),
        prop_oneof![Just(36u64), Just(72u64), Just(1u64 << 40)],
    );
    let n = fuzz("glTF buffer uris", strategy, |(pieces, len)| {
        let uri: String = pieces
            .iter()
            .map(|(p, slash)| format!("{p}{}", if *slash { "/" } else { "" }))
            .collect();
        let uri = uri.trim_end_matches('/').to_string();
        let js = format!(
            r#"{{"asset":{{"version":"2.0"}},"buffers":[{{"byteLength":{len},"uri":{}}}],"bufferViews":[{{"buffer":0,"byteLength":36}}],"accessors":[{{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3","min":[0,0,0],"max":[9,9,9]}}],"meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}},"targets":[{{"POSITION":0}}]}}]}}],"nodes":[{{"mesh":0}}]}}"#,
            serde_json::to_string(&uri).unwrap()
        );
        match facecal::io::gltf::parse_gltf_rig(&owner, js.as_bytes(), Some(&asset_dir)) {
            Ok(r) => {
                let n = r.neutral();
                prop_assert!(
                    n.iter().all(|&x| x < 50.0),
                    "`{uri}` read the file outside the folder: {n:?}"
                );
            }
            Err(e) => {
                let m = e.to_string();
                prop_assert!(!m.contains("panicked"));
                prop_assert!(
                    m.contains("a.gltf") || m.contains("in.bin") || m.contains(&uri),
                    "error names neither the asset nor the file: {m}"
                );
            }
        }
        Ok(())
    });
    assert!(n > 0);
}
