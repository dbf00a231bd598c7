//! Units from the command line: `facecal synth performer`, `calibrate` and `track` on a rig
//! file in metres give the controls they give on the same rig in cm, with default options
//! (the rig's recorded unit, or `--units`, sets the length scale of every length default;
//! docs/formats.md, "Units"). Tolerance 1e-9 on controls in [0, 1], as in tests/units.rs: the
//! runs differ only by round-off (0.01 is not a power of two).

mod common;
use common::{facecal, ok, p};
use facecal::io::import::scale_rig;
use facecal::io::{AnyRig, RigFile};
use std::path::Path;

fn controls(path: &str) -> Vec<f64> {
    facecal::io::npy::read_array(Path::new(path), None)
        .unwrap()
        .data
}

/// synth performer → calibrate → track the performer's range of motion, all with defaults;
/// returns the tracked controls (calibrated rig).
fn pipeline(d: &Path, rig: &str, tag: &str, extra: &[&str]) -> Vec<f64> {
    let perf = p(d, &format!("perf_{tag}"));
    let mut a = vec![
        "synth",
        "performer",
        "--rig",
        rig,
        "--seed",
        "4",
        "-o",
        &perf,
    ];
    a.extend_from_slice(extra);
    ok(&a);
    let cal = p(d, &format!("cal_{tag}.rig"));
    let caps = format!("{perf}/captures");
    let exprs = format!("{perf}/expressions.toml");
    let mut a = vec![
        "calibrate",
        "--rig",
        rig,
        "--captures",
        &caps,
        "--expressions",
        &exprs,
        "-o",
        &cal,
    ];
    a.extend_from_slice(extra);
    ok(&a);
    let out = p(d, &format!("rom_{tag}.npy"));
    let frames = format!("{perf}/rom.npy");
    let mut a = vec!["track", "--rig", &cal, "--frames", &frames, "-o", &out];
    a.extend_from_slice(extra);
    ok(&a);
    controls(&out)
}

fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// The rig file `cm` with every length ×0.01, recording `units`.
fn metre_copy(cm: &str, out: &str, units: &str) {
    let mut f = RigFile::load(Path::new(cm)).unwrap();
    let AnyRig::Blendshape(r) = &mut f.rig else {
        panic!("the demo rig is a blendshape rig")
    };
    scale_rig(r, 0.01).unwrap();
    let mut meta = f.meta.clone();
    meta.units = units.into();
    RigFile::new(f.rig, meta).save(Path::new(out)).unwrap();
}

#[test]
fn metre_rig_file_tracks_like_the_cm_one() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let cm = p(d, "cm.rig");
    ok(&["rig", "demo", "-o", &cm]);
    let info = ok(&["rig", "info", &cm]);
    assert!(info.contains("units      cm"), "{info}");
    let m = p(d, "m.rig");
    metre_copy(&cm, &m, "m");
    let a = pipeline(d, &cm, "cm", &[]);
    let b = pipeline(d, &m, "m", &[]);
    let moved = a.iter().filter(|x| **x > 0.05).count();
    assert!(moved > 10, "the range of motion moves controls ({moved})");
    let dm = max_diff(&a, &b);
    eprintln!("max |Δc| cm vs m (recorded unit): {dm:.3e}");
    assert!(dm < 1e-9, "cm and m controls differ by {dm}");

    // A metre rig that does not record its unit, the unit given by --units.
    let u = p(d, "u.rig");
    metre_copy(&cm, &u, "unknown");
    let c = pipeline(d, &u, "u", &["--units", "m"]);
    let du = max_diff(&a, &c);
    eprintln!("max |Δc| cm vs m (--units m): {du:.3e}");
    assert!(du < 1e-9, "cm and --units m controls differ by {du}");

    // An unknown unit is an error naming the option.
    let out = facecal(&[
        "track",
        "--rig",
        &m,
        "--frames",
        &p(d, "perf_m/rom.npy"),
        "-o",
        &p(d, "x.npy"),
        "--units",
        "furlong",
    ]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--units furlong") && err.contains("`m`, `cm` or `mm`"),
        "{err}"
    );
    assert!(!d.join("x.npy").exists());
}
