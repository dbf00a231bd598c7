//! Sequence tracking (issue 5): temporal smoothness (`--smooth`), NaN frames, bad frame
//! files, and the glTF animation of `facecal track --glb`.

use facecal::rig::{Rig, RigExt};
use facecal::track::{track_sequence, SequenceOptions};
use facecal::tracker::bounded::BoundedTracker;
use facecal::tracker::{TrackRequest, Tracker};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::Path;
use std::process::Command;

/// A slow, smooth motion of six controls on the demo rig, its geometry with Gaussian noise.
fn noisy_sequence(rig: &dyn Rig, frames: usize, noise: f64) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
    let n = rig.n_controls();
    let truth: Vec<Vec<f64>> = (0..frames)
        .map(|t| {
            (0..n)
                .map(|j| {
                    if j % 7 == 0 {
                        0.4 + 0.3 * (std::f64::consts::TAU * t as f64 / 48.0 + j as f64).sin()
                    } else {
                        0.0
                    }
                })
                .collect()
        })
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let geo = truth
        .iter()
        .map(|c| {
            rig.eval(c, rig.params())
                .into_iter()
                .map(|x| {
                    // Box-Muller from two uniforms.
                    let (u1, u2): (f64, f64) = (
                        rand::Rng::gen::<f64>(&mut rng).max(1e-300),
                        rand::Rng::gen(&mut rng),
                    );
                    x + noise * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
                })
                .collect()
        })
        .collect();
    (truth, geo)
}

/// Frame-to-frame jitter of the control error: mean over t of ‖e_t − e_{t−1}‖², e = c − truth.
fn jitter(c: &[Vec<f64>], truth: &[Vec<f64>]) -> f64 {
    let e: Vec<Vec<f64>> = c
        .iter()
        .zip(truth)
        .map(|(a, b)| a.iter().zip(b).map(|(x, y)| x - y).collect())
        .collect();
    e.windows(2)
        .map(|w| {
            w[0].iter()
                .zip(&w[1])
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
        })
        .sum::<f64>()
        / (e.len() - 1) as f64
}

#[test]
fn smoothing_lowers_jitter_and_zero_weight_is_the_old_tracker() {
    let rig = facecal::rig::demo::demo_rig();
    let theta = rig.params().to_vec();
    let (truth, geo) = noisy_sequence(&rig, 96, 0.02);
    let tracker = BoundedTracker::default();
    // W = 0: exactly the warm-started per-chunk tracking (reference written out here).
    let (c0, s0) =
        track_sequence(&rig, &theta, &tracker, &geo, &SequenceOptions::default()).expect("track");
    assert!(s0.failed.is_empty() && s0.non_finite.is_empty());
    let prep = tracker.prepare(&rig, &theta).unwrap();
    let mut reference = Vec::new();
    let mut one_by_one = Vec::new();
    for ch in geo.chunks(32) {
        // The chunk read together (what track_sequence does), and each frame on its own.
        let targets: Vec<&[f64]> = ch.iter().map(|f| f.as_slice()).collect();
        let batch = prep
            .batch(&targets)
            .expect("the bounded tracker batches an affine rig");
        let (mut warm, mut warm1): (Option<Vec<f64>>, Option<Vec<f64>>) = (None, None);
        for (i, f) in ch.iter().enumerate() {
            let r = batch.track(i, warm.as_deref(), None).unwrap();
            warm = Some(r.controls.clone());
            reference.push(r.controls);
            let r1 = prep
                .track(&TrackRequest {
                    warm: warm1.as_deref(),
                    ..TrackRequest::new(f)
                })
                .unwrap();
            warm1 = Some(r1.controls.clone());
            one_by_one.push(r1.controls);
        }
    }
    assert_eq!(c0, reference, "W = 0 must be the old tracker bit for bit");
    // Batching changes only the rounding of Jᵀ(v − R(0)).
    let diff = c0
        .iter()
        .flatten()
        .zip(one_by_one.iter().flatten())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(
        diff < 1e-9,
        "batched vs per-frame tracking differ by {diff}"
    );

    // The data term's curvature per control, to pick W on the problem's scale.
    let gram = rig.gram_c(&vec![0.0; rig.n_controls()], &theta);
    let curv = (0..rig.n_controls()).map(|i| gram[(i, i)]).sum::<f64>() * 2.0
        / (rig.n_controls() * rig.n_points()) as f64;
    let w = 5e-3 * curv;
    let smooth = SequenceOptions {
        smooth: w,
        ..Default::default()
    };
    let (c1, s1) = track_sequence(&rig, &theta, &tracker, &geo, &smooth).unwrap();
    assert!(s1.failed.is_empty());
    let (j0, j1) = (jitter(&c0, &truth), jitter(&c1, &truth));
    eprintln!("control-error jitter: W = 0 {j0:.3e}, W = {w:.3e} {j1:.3e}");
    assert!(
        j1 < 0.6 * j0,
        "smoothing must lower the jitter: {j0} → {j1}"
    );
    // On a slow motion the noise dominates the frame-to-frame change, so the control error
    // must not grow either.
    let err = |c: &[Vec<f64>]| {
        c.iter()
            .zip(&truth)
            .map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum::<f64>())
            .sum::<f64>()
    };
    eprintln!(
        "control error (sum |c − truth|): W = 0 {}, W > 0 {}",
        err(&c0),
        err(&c1)
    );
    assert!(err(&c1) < 1.05 * err(&c0), "{} vs {}", err(&c1), err(&c0));

    // Identical for any thread count, and the chunk seams (built by the lead-in) are close to
    // one sequential pass over all frames.
    let pool = |t: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build()
            .unwrap()
    };
    let one = pool(1).install(|| {
        track_sequence(&rig, &theta, &tracker, &geo, &smooth)
            .unwrap()
            .0
    });
    let two = pool(2).install(|| {
        track_sequence(&rig, &theta, &tracker, &geo, &smooth)
            .unwrap()
            .0
    });
    assert_eq!(one, c1);
    assert_eq!(two, c1);
    let sequential = SequenceOptions {
        chunk: geo.len(),
        ..smooth.clone()
    };
    let (cs, _) = track_sequence(&rig, &theta, &tracker, &geo, &sequential).unwrap();
    let seam = (0..geo.len())
        .flat_map(|t| c1[t].iter().zip(&cs[t]).map(|(a, b)| (a - b).abs()))
        .fold(0.0, f64::max);
    let without_lead_in = SequenceOptions {
        lead_in: 0,
        ..smooth.clone()
    };
    let (cn, _) = track_sequence(&rig, &theta, &tracker, &geo, &without_lead_in).unwrap();
    let seam0 = (0..geo.len())
        .flat_map(|t| cn[t].iter().zip(&cs[t]).map(|(a, b)| (a - b).abs()))
        .fold(0.0, f64::max);
    eprintln!("largest difference to one sequential pass: lead-in 16 {seam:.2e}, none {seam0:.2e}");
    assert!(seam < 0.1 * seam0 && seam < 1e-3, "{seam} vs {seam0}");

    // Trackers that cannot honour a prior refuse --smooth instead of ignoring it.
    let ext = facecal::tracker::tracker_from_spec("external:/nonexistent-tracker").unwrap();
    let e = track_sequence(&rig, &theta, ext.as_ref(), &geo[..4], &smooth).unwrap_err();
    assert!(e.to_string().contains("smooth"), "{e}");
}

#[test]
fn nan_frames_are_reported_and_skipped_without_poisoning_neighbours() {
    let rig = facecal::rig::demo::demo_rig();
    let theta = rig.params().to_vec();
    let (_, mut geo) = noisy_sequence(&rig, 40, 0.005);
    let clean = geo.clone();
    geo[5][30] = f64::NAN;
    geo[33][0] = f64::INFINITY;
    let tracker = BoundedTracker::default();
    for w in [0.0, 1e-3] {
        let o = SequenceOptions {
            smooth: w,
            chunk: 8,
            ..Default::default()
        };
        let (c, s) = track_sequence(&rig, &theta, &tracker, &geo, &o).unwrap();
        assert_eq!(s.non_finite, vec![5, 33]);
        assert_eq!(
            s.failed.iter().map(|f| f.0).collect::<Vec<_>>(),
            vec![5, 33]
        );
        assert!(s.failed[0].1.contains("vertex 10"), "{:?}", s.failed);
        assert!(!s.restarted.contains(&5));
        // Without smoothing, only the rest of a bad frame's chunk can change (its warm start
        // is the last good frame); with smoothing the prior chain carries the last good frame
        // on, so neighbours stay close to the clean result. Every output is finite.
        let (cc, _) = track_sequence(&rig, &theta, &tracker, &clean, &o).unwrap();
        assert!(c.iter().flatten().all(|x| x.is_finite()));
        for t in (0..40).filter(|t| *t != 5 && *t != 33) {
            let d = c[t]
                .iter()
                .zip(&cc[t])
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            if w == 0.0 && !(5..8).contains(&t) && t < 33 {
                assert_eq!(c[t], cc[t], "frame {t} changed");
            }
            assert!(d < 0.05, "frame {t} differs by {d} (W = {w})");
        }
        // The bad frame is the average of its neighbours.
        for ((m, a), b) in c[5].iter().zip(&c[4]).zip(&c[6]) {
            assert!((m - 0.5 * (a + b)).abs() < 1e-12);
        }
    }
}

fn facecal(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(args)
        .output()
        .expect("run facecal")
}

fn p(d: &Path, f: &str) -> String {
    d.join(f).to_str().unwrap().to_string()
}

#[test]
fn track_cli_nan_frames_bad_shapes_and_glb() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let rig = facecal::rig::demo::demo_rig();
    let out = facecal(&["rig", "demo", "-o", &p(d, "demo.rig")]);
    assert!(out.status.success());
    let (_, mut geo) = noisy_sequence(&rig, 12, 0.005);
    geo[4][7] = f64::NAN;
    let m = geo[0].len();
    facecal::io::npy::write_npy_f64(&d.join("f.npy"), &[12, m / 3, 3], &geo.concat()).unwrap();
    let out = facecal(&[
        "track",
        "--rig",
        &p(d, "demo.rig"),
        "--frames",
        &p(d, "f.npy"),
        "-o",
        &p(d, "t.csv"),
        "--glb",
        &p(d, "t.glb"),
        "--smooth",
        "1e-3",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(j["non_finite"], serde_json::json!([4]));
    assert_eq!(j["failed"][0][0], 4);
    let t = facecal::io::read_controls(&d.join("t.csv"), rig.control_names()).unwrap();
    assert_eq!(t.frames.len(), 12);
    assert!(t.frames.iter().flatten().all(|x| x.is_finite()));
    // The glTF animation: the rig's mesh and morph targets, one keyframe per frame.
    let back = facecal::io::gltf::read_gltf_rig(&d.join("t.glb")).unwrap();
    assert_eq!(back.n_controls(), rig.n_controls());
    assert_eq!(back.n_points(), rig.n_points());
    let (doc, buffers, _) = gltf::import(d.join("t.glb")).unwrap();
    let anim = doc.animations().next().expect("an animation");
    let ch = anim.channels().next().unwrap();
    let reader = ch.reader(|b| Some(&buffers[b.index()]));
    let times: Vec<f32> = reader.read_inputs().unwrap().collect();
    assert_eq!(times.len(), 12);
    assert!((times[11] - 11.0 / 30.0).abs() < 1e-6);
    if let Ok(script) = std::env::var("FACECAL_GLTF_VALIDATOR") {
        let v = Command::new("node")
            .arg(script)
            .arg(d.join("t.glb"))
            .output()
            .unwrap();
        assert!(
            v.status.success(),
            "{}{}",
            String::from_utf8_lossy(&v.stdout),
            String::from_utf8_lossy(&v.stderr)
        );
    }

    // Another vertex count (frames of another rig): an error naming the file and both counts.
    facecal::io::npy::write_npy_f64(&d.join("small.npy"), &[2, 5, 3], &[0.0; 30]).unwrap();
    let out = facecal(&[
        "track",
        "--rig",
        &p(d, "demo.rig"),
        "--frames",
        &p(d, "small.npy"),
        "-o",
        &p(d, "s.csv"),
    ]);
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        e.contains("small.npy")
            && e.contains("5 vertices")
            && e.contains(&rig.n_points().to_string()),
        "{e}"
    );
    // Frames of another rig with the same vertex count: tracked, with a warning.
    let other: Vec<f64> = geo[..2].concat().iter().map(|x| 3.0 * x + 1.0).collect();
    let other: Vec<f64> = other
        .iter()
        .map(|x| if x.is_finite() { *x } else { 0.0 })
        .collect();
    facecal::io::npy::write_npy_f64(&d.join("other.npy"), &[2, m / 3, 3], &other).unwrap();
    let out = facecal(&[
        "track",
        "--rig",
        &p(d, "demo.rig"),
        "--frames",
        &p(d, "other.npy"),
        "-o",
        &p(d, "o.csv"),
    ]);
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && e.contains("warning") && e.contains("other.npy"),
        "{e}"
    );
    let out = facecal(&[
        "track",
        "--rig",
        &p(d, "demo.rig"),
        "--frames",
        &p(d, "f.npy"),
        "-o",
        &p(d, "g.csv"),
    ]);
    assert!(!String::from_utf8_lossy(&out.stderr).contains("warning"));
    // An unsupported tracker with --smooth, and a bad --glb extension: clear errors.
    for (extra, want) in [
        (
            vec!["--smooth", "1", "--tracker", "external:/nonexistent-x"],
            "smooth",
        ),
        (vec!["--glb", "x.obj"], "--glb"),
    ] {
        let mut args = vec![
            "track",
            "--rig",
            &p(d, "demo.rig"),
            "--frames",
            &p(d, "f.npy"),
            "-o",
            &p(d, "u.csv"),
        ]
        .into_iter()
        .map(String::from)
        .collect::<Vec<_>>();
        args.extend(extra.iter().map(|s| s.to_string()));
        let a: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
        let out = facecal(&a);
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && e.contains(want), "{e}");
    }
}

/// Frames under head motion (a rotation of a few degrees and a translation per frame) are
/// flagged as not in the rig's rigid frame when tracked without `align`; the same frames in
/// place, or with `align`, are not.
#[test]
fn head_motion_without_align_is_flagged() {
    let rig = facecal::rig::demo::demo_rig();
    let theta = rig.params().to_vec();
    let (_, geo) = noisy_sequence(&rig, 24, 0.005);
    let tracker = BoundedTracker::default();
    let o = SequenceOptions::default();
    let (_, s) = track_sequence(&rig, &theta, &tracker, &geo, &o).unwrap();
    let c = s.rigid_check.expect("a vertex rig is checked");
    assert!(!c.misaligned, "{c:?}");
    let moved: Vec<Vec<f64>> = geo
        .iter()
        .enumerate()
        .map(|(t, f)| {
            let (s, co) = (0.05 + 0.01 * t as f64).sin_cos();
            f.chunks_exact(3)
                .flat_map(|p| {
                    [
                        co * p[0] + s * p[2] + 0.5,
                        p[1] - 0.3,
                        -s * p[0] + co * p[2],
                    ]
                })
                .collect()
        })
        .collect();
    let (_, s) = track_sequence(&rig, &theta, &tracker, &moved, &o).unwrap();
    let c = s.rigid_check.unwrap();
    assert!(c.misaligned && c.rms_aligned < 0.5 * c.rms, "{c:?}");
    // A small head motion (about 1.5-3°, a shift of 1% of the face), much of which the
    // tracker absorbs into the controls: still flagged, by the rotation and shift.
    let size = 15.0;
    let nodding: Vec<Vec<f64>> = geo
        .iter()
        .enumerate()
        .map(|(t, f)| {
            let (s, co) = (0.025 + 0.001 * t as f64).sin_cos();
            f.chunks_exact(3)
                .flat_map(|p| {
                    [
                        p[0] + 0.01 * size,
                        co * p[1] - s * p[2],
                        s * p[1] + co * p[2],
                    ]
                })
                .collect()
        })
        .collect();
    let (_, s) = track_sequence(&rig, &theta, &tracker, &nodding, &o).unwrap();
    let c = s.rigid_check.unwrap();
    assert!(c.misaligned && c.rotation_deg > 1.0, "{c:?}");
    let aligned = SequenceOptions {
        align: true,
        ..SequenceOptions::default()
    };
    let (_, s) = track_sequence(&rig, &theta, &tracker, &moved, &aligned).unwrap();
    assert!(s.rigid_check.is_none());
}
