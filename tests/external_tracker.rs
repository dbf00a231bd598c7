//! The external-tracker protocol end to end, with the example black box
//! `facecal-blackbox-tracker` (both modes), its failure modes, and a black-box implicit
//! gradient through it.

use facecal::implicit::broyden::{finite_differences, DirectionStream, Directions, LowRank};
use facecal::implicit::{implicit_gradient, Dvhat, ImplicitOptions};
use facecal::rig::{demo::demo_rig, BlendshapeRig, ParamSubset, Rig, RigExt, Shape};
use facecal::tracker::bounded::{BoundedOptions, BoundedTracker};
use facecal::tracker::external::{ExternalOptions, ExternalTracker, Mode};
use facecal::tracker::{tracker_from_spec, TrackRequest, Tracker};
use facecal::Error;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_facecal-blackbox-tracker");

fn tracker(mode: Mode, flags: &str, timeout_s: f64) -> ExternalTracker {
    let opts = ExternalOptions {
        mode,
        timeout: Duration::from_secs_f64(timeout_s),
        ..ExternalOptions::default()
    };
    ExternalTracker::new(&format!("'{BIN}' {flags}"), opts).unwrap()
}

/// Demo-rig targets from a few interior control vectors (lips not sealed: mouthClose = 0).
fn demo_targets(rig: &dyn Rig) -> Vec<Vec<f64>> {
    let names = [
        "jawOpen",
        "mouthSmile_L",
        "browInnerUp_R",
        "eyeBlink_L",
        "cheekPuff_R",
    ];
    (0..3)
        .map(|k| {
            let mut c = vec![0.0; rig.n_controls()];
            for (j, n) in names.iter().enumerate() {
                c[rig.control_index(n).unwrap()] = 0.2 + 0.1 * ((j + k) % 5) as f64;
            }
            rig.eval(&c, rig.params())
        })
        .collect()
}

fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[test]
fn black_box_tracks_close_to_the_bounded_tracker_in_both_modes() {
    let rig = demo_rig();
    let theta = rig.params().to_vec();
    let targets = demo_targets(&rig);
    let reqs: Vec<TrackRequest> = targets.iter().map(|t| TrackRequest::new(t)).collect();
    // The bounded tracker without its L1 term: the exact inverse within the bounds (the
    // default λ = 1e-4 on the per-point mean shrinks small-support shapes by 10-30%).
    let bounded = BoundedTracker::new(BoundedOptions {
        l1: 0.0,
        ..BoundedOptions::default()
    });
    let pb = bounded.prepare(&rig, &theta).unwrap();
    let exact = pb.track_many(&reqs).unwrap();
    for mode in [Mode::JsonLines, Mode::OneShot] {
        let t = tracker(mode, "", 60.0);
        let p = t.prepare(&rig, &theta).unwrap();
        let got = p.track_many(&reqs).unwrap();
        assert_eq!(got.len(), 3);
        let mut differs = false;
        for (g, e) in got.iter().zip(&exact) {
            assert!(g.converged && g.state.is_empty());
            assert!(
                g.residual.is_finite() && g.residual < 1e-4,
                "{}",
                g.residual
            );
            let d = max_diff(&g.controls, &e.controls);
            let bad: Vec<_> = (0..g.controls.len())
                .filter(|&i| (g.controls[i] - e.controls[i]).abs() > 0.01)
                .map(|i| (rig.control_names()[i].clone(), g.controls[i], e.controls[i]))
                .collect();
            assert!(
                d < 0.02,
                "{mode:?}: black box far from bounded: {d} {bad:?}"
            );
            eprintln!("{mode:?}: max difference to bounded {d:.2e}");
            differs |= d > 0.0;
        }
        assert!(differs, "{mode:?}: the black box should not invert exactly");
        // Deterministic, and `track` agrees with `track_many`.
        let again = p.track(&reqs[1]).unwrap();
        assert_eq!(again.controls, got[1].controls);
    }
}

#[test]
fn black_box_sees_the_current_theta() {
    let rig = demo_rig();
    let theta = rig.params().to_vec();
    let targets = demo_targets(&rig);
    let req = TrackRequest::new(&targets[0]);
    for mode in [Mode::JsonLines, Mode::OneShot] {
        let t = tracker(mode, "", 60.0);
        let scaled: Vec<f64> = theta.iter().map(|x| 1.25 * x).collect();
        let p0 = t.prepare(&rig, &theta).unwrap();
        let p1 = t.prepare(&rig, &scaled).unwrap();
        // Interleaved use of two prepared θ: each track must see its own θ.
        let c1 = p1.track(&req).unwrap().controls;
        let c0 = p0.track(&req).unwrap().controls;
        let c1b = p1.track(&req).unwrap().controls;
        assert_eq!(c1, c1b);
        let jaw = rig.control_index("jawOpen").unwrap();
        // Larger deltas → smaller controls for the same geometry.
        assert!(c1[jaw] < c0[jaw] - 0.02, "{} vs {}", c1[jaw], c0[jaw]);
    }
}

fn expect_external(r: facecal::Result<impl std::fmt::Debug>, says: &[&str]) -> String {
    match r {
        Err(e @ Error::External { .. }) => {
            let m = e.to_string();
            eprintln!("--- {m}");
            for s in says {
                assert!(m.contains(s), "expected `{s}` in: {m}");
            }
            m
        }
        other => panic!("expected an External error, got {other:?}"),
    }
}

#[test]
fn failures_are_clear_errors_never_hangs() {
    let rig = demo_rig();
    let theta = rig.params().to_vec();
    let targets = demo_targets(&rig);
    let reqs: Vec<TrackRequest> = targets.iter().map(|t| TrackRequest::new(t)).collect();
    let start = Instant::now();

    // JSON lines: a crash after one batch; the next request restarts the process.
    let t = tracker(Mode::JsonLines, "--crash-after 1", 10.0);
    let p = t.prepare(&rig, &theta).unwrap();
    p.track_many(&reqs).unwrap();
    expect_external(
        p.track_many(&reqs),
        &[
            "exited before answering `track`",
            "exit status 3",
            "crashing on purpose",
        ],
    );
    p.track_many(&reqs).unwrap();

    let cases: [(Mode, &str, &[&str]); 13] = [
        (
            Mode::JsonLines,
            "--no-id",
            &["without the request's `id` (0)", "protocol version 2"],
        ),
        (
            Mode::JsonLines,
            "--first-control 1e30",
            &["outside its bounds [0, 1]", "frame 0"],
        ),
        (
            Mode::OneShot,
            "--first-control -5",
            &["returned -5 for control", "outside its bounds"],
        ),
        (Mode::JsonLines, "--first-control 1.0000001", &[]),
        (Mode::JsonLines, "--hang", &["timeout", "killed"]),
        (
            Mode::JsonLines,
            "--garbage",
            &["malformed answer", "garbage"],
        ),
        (Mode::JsonLines, "--nan", &["non-finite control", "frame 0"]),
        (
            Mode::JsonLines,
            "--wrong-shape",
            &["shape [3, 42]", "expected (3, 41)"],
        ),
        (
            Mode::OneShot,
            "--crash-after 0",
            &["exit status 3", "crashing on purpose"],
        ),
        (Mode::OneShot, "--hang", &["timeout", "killed"]),
        (Mode::OneShot, "--garbage", &["unreadable controls file"]),
        (Mode::OneShot, "--nan", &["non-finite control"]),
        (Mode::OneShot, "--wrong-shape", &["expected (3, 41)"]),
    ];
    for (mode, flags, says) in cases {
        let t = tracker(mode, flags, 1.5);
        let r = t.prepare(&rig, &theta).and_then(|p| p.track_many(&reqs));
        if says.is_empty() {
            // Just outside the bounds (rounding): clamped back, not an error.
            let c = r.unwrap();
            assert!(c.iter().all(|r| r.controls[0] == 1.0), "{flags}");
            continue;
        }
        expect_external(r, says);
    }
    // A second answer to a request: caught on the next request, and the tracker given up.
    let t = tracker(Mode::JsonLines, "--answer-twice", 5.0);
    let p = t.prepare(&rig, &theta).unwrap();
    p.track_many(&reqs).unwrap();
    expect_external(
        p.track_many(&reqs),
        &["answered request 2 a second time", "request 3"],
    );
    assert!(p.given_up().is_some());
    expect_external(p.track_many(&reqs), &["given up"]);
    // Timeouts in a row: given up after MAX_TIMEOUTS, then every request fails at once.
    let t = tracker(Mode::JsonLines, "--hang", 0.2);
    let p = t.prepare(&rig, &theta).unwrap();
    for k in 1..=facecal::tracker::external::MAX_TIMEOUTS {
        let e = expect_external(p.track_many(&reqs), &["timeout"]);
        assert_eq!(
            e.contains("gave up after"),
            k == facecal::tracker::external::MAX_TIMEOUTS,
            "{k}: {e}"
        );
    }
    let quick = Instant::now();
    expect_external(p.track_many(&reqs), &["gave up after 3 timeouts in a row"]);
    assert!(quick.elapsed() < Duration::from_millis(100));
    // A tracker that answers ok:false, and one that is not there at all.
    let t = tracker(Mode::JsonLines, "--no-such-flag", 5.0);
    expect_external(
        t.prepare(&rig, &theta).map(|_| ()),
        &["error: unexpected argument"],
    );
    let t = ExternalTracker::new("/no/such/tracker", ExternalOptions::default()).unwrap();
    expect_external(t.prepare(&rig, &theta).map(|_| ()), &["could not start"]);
    assert!(
        start.elapsed() < Duration::from_secs(30),
        "{:?}",
        start.elapsed()
    );
}

#[test]
fn spec_selects_the_external_tracker() {
    let rig = demo_rig();
    let theta = rig.params().to_vec();
    let targets = demo_targets(&rig);
    let t = tracker_from_spec(&format!("external-oneshot?timeout=30:'{BIN}'")).unwrap();
    let p = t.prepare(&rig, &theta).unwrap();
    let r = p.track(&TrackRequest::new(&targets[0])).unwrap();
    assert!(r.residual < 1e-4);
}

/// A small blendshape rig (no `mouthClose`: the black box is smooth away from its clamps).
fn small_rig() -> BlendshapeRig {
    let nv = 8;
    let neutral: Vec<f64> = (0..3 * nv).map(|i| ((i * 7) % 5) as f64 * 0.3).collect();
    let shapes = (0..3)
        .map(|k| {
            let d: Vec<f64> = (0..3 * nv)
                .map(|i| (((i + 3 * k) * (k + 2)) % 7) as f64 * 0.2 - 0.5)
                .collect();
            Shape::from_dense(format!("s{k}"), &d, None)
        })
        .collect();
    BlendshapeRig::new(neutral, shapes).unwrap()
}

#[test]
fn black_box_implicit_gradient_agrees_with_finite_differences() {
    let rig = small_rig();
    let theta = rig.params().to_vec();
    let p_len = theta.len();
    let mut target = rig.eval(&[0.35, 0.55, 0.7], &theta);
    // Geometry the rig cannot reach, so v̂ ≠ v and ∂v̂/∂θ matters.
    for (i, v) in target.iter_mut().enumerate() {
        *v += 0.01 * ((i % 3) as f64 - 1.0);
    }
    let w = [1.0, -0.5, 0.25];
    let loss = |c: &[f64]| c.iter().zip(&w).map(|(a, b)| a * b).sum::<f64>();
    let t = tracker(Mode::JsonLines, "", 30.0);
    let req = TrackRequest::new(&target);
    let at = |th: &[f64]| -> facecal::Result<Vec<f64>> {
        Ok(t.prepare(&rig, th)?.track(&req)?.controls)
    };
    let shifted =
        |d: &[f64], s: f64| -> Vec<f64> { theta.iter().zip(d).map(|(a, b)| a + s * b).collect() };
    let p = t.prepare(&rig, &theta).unwrap();
    let res = p.track(&req).unwrap();
    let vhat0 = rig.eval(&res.controls, &theta);
    let mut ds = DirectionStream::new(7);
    let d = ds.next_unit(p_len);
    // Broyden estimate from a few random directions, the direction of interest last.
    let mut est = LowRank::zero();
    let mut dirs: Vec<Vec<f64>> = (0..3).map(|_| ds.next_unit(p_len)).collect();
    dirs.push(d.clone());
    for dk in &dirs {
        let (fds, _, best) = finite_differences(&vhat0, &[1e-5, 1e-4, 1e-3], |s| {
            let th = shifted(dk, s);
            Ok(rig.eval(&at(&th)?, &th))
        })
        .unwrap();
        est.update(dk, &fds[best]);
    }
    let g = implicit_gradient(
        p.as_ref(),
        &req,
        &res,
        &w,
        None,
        &Dvhat::Broyden(Directions::SteepestDescent),
        Some(&est),
        None,
        &ImplicitOptions::default(),
    )
    .unwrap();
    assert_eq!(g.len(), p_len);
    assert!(g.iter().all(|x| x.is_finite()));
    let along: f64 = g.iter().zip(&d).map(|(a, b)| a * b).sum();
    let h = 1e-4;
    let fd =
        (loss(&at(&shifted(&d, h)).unwrap()) - loss(&at(&shifted(&d, -h)).unwrap())) / (2.0 * h);
    assert!(fd.abs() > 1e-3, "degenerate test direction: {fd}");
    assert_eq!(along.signum(), fd.signum(), "implicit {along} vs FD {fd}");
    assert!(
        (along - fd).abs() < 0.1 * fd.abs(),
        "implicit {along} vs FD {fd}"
    );
}

#[test]
fn black_box_gradient_on_a_demo_expression_is_finite() {
    // One control's parameter block of the demo rig, a few Broyden directions.
    let rig = demo_rig();
    let theta = rig.params().to_vec();
    let jaw = rig.control_index("jawOpen").unwrap();
    let sub: ParamSubset = rig.control_param_blocks(jaw);
    let target = demo_targets(&rig).remove(0);
    let t = tracker(Mode::JsonLines, "", 60.0);
    let req = TrackRequest::new(&target);
    let p = t.prepare(&rig, &theta).unwrap();
    let res = p.track(&req).unwrap();
    let vhat0 = rig.eval(&res.controls, &theta);
    let mut ds = DirectionStream::new(3);
    let mut est = LowRank::zero();
    for _ in 0..2 {
        let d = ds.next_unit(sub.len());
        let (fds, _, best) = finite_differences(&vhat0, &[1e-4, 1e-3, 1e-2], |s| {
            let mut th = theta.clone();
            sub.scatter_add(&d, s, &mut th);
            let c = t.prepare(&rig, &th)?.track(&req)?.controls;
            Ok(rig.eval(&c, &th))
        })
        .unwrap();
        est.update(&d, &fds[best]);
    }
    let mut dl_dc = vec![0.0; rig.n_controls()];
    dl_dc[jaw] = 1.0;
    let g = implicit_gradient(
        p.as_ref(),
        &req,
        &res,
        &dl_dc,
        None,
        &Dvhat::Broyden(Directions::SteepestDescent),
        Some(&est),
        Some(&sub),
        &ImplicitOptions::default(),
    )
    .unwrap();
    assert_eq!(g.len(), sub.len());
    assert!(g.iter().all(|x| x.is_finite()));
    assert!(g.iter().any(|x| *x != 0.0));
}

#[test]
fn example_black_box_clamps_dead_zones_and_seals_lips() {
    let rig = demo_rig();
    let theta = rig.params().to_vec();
    let idx = |n: &str| rig.control_index(n).unwrap();
    let t = tracker(Mode::JsonLines, "", 60.0);
    let p = t.prepare(&rig, &theta).unwrap();
    let track = |set: &[(&str, f64)]| {
        let mut c = vec![0.0; rig.n_controls()];
        for (n, v) in set {
            c[idx(n)] = *v;
        }
        p.track(&TrackRequest::new(&rig.eval(&c, &theta)))
            .unwrap()
            .controls
    };
    // Below the seal threshold mouthClose is tracked; above it, it snaps to jawOpen.
    let open = track(&[("jawOpen", 0.3), ("mouthClose", 0.45)]);
    assert!(
        (open[idx("mouthClose")] - 0.45).abs() < 0.01,
        "{}",
        open[idx("mouthClose")]
    );
    let sealed = track(&[("jawOpen", 0.3), ("mouthClose", 0.55)]);
    assert_eq!(sealed[idx("mouthClose")], sealed[idx("jawOpen")]);
    assert!((sealed[idx("mouthClose")] - 0.3).abs() < 0.01);
    // Dead zone and clamping.
    let small = track(&[
        ("jawOpen", 0.3),
        ("mouthSmile_L", 0.01),
        ("eyeBlink_L", 1.3),
    ]);
    assert_eq!(small[idx("mouthSmile_L")], 0.0);
    assert_eq!(small[idx("eyeBlink_L")], 1.0);
    assert!(small.iter().all(|c| (0.0..=1.0).contains(c)));
}

#[test]
fn warm_starts_and_decimation_masks_reach_the_black_box() {
    let rig = demo_rig();
    let theta = rig.params().to_vec();
    let targets = demo_targets(&rig);
    let jaw = rig.control_index("jawOpen").unwrap();
    let mut free = vec![true; rig.n_controls()];
    free[jaw] = false;
    let warm = vec![0.5; rig.n_controls()];
    for mode in [Mode::JsonLines, Mode::OneShot] {
        let t = tracker(mode, "", 60.0);
        let p = t.prepare(&rig, &theta).unwrap();
        let cold = p.track(&TrackRequest::new(&targets[0])).unwrap().controls;
        let reqs = [
            TrackRequest {
                target: &targets[0],
                warm: Some(&warm),
                free: None,
                prior: None,
                carry: None,
            },
            TrackRequest {
                target: &targets[0],
                warm: None,
                free: Some(&free),
                prior: None,
                carry: None,
            },
        ];
        let out = p.track_many(&reqs).unwrap();
        // Affine rig: the warm start does not change the answer.
        assert_eq!(out[0].controls, cold);
        assert_eq!(out[1].controls[jaw], 0.0);
        assert!(out[1].residual > out[0].residual);
        // A mask of the wrong length is refused before anything is sent.
        let bad = TrackRequest {
            target: &targets[0],
            warm: None,
            free: Some(&free[1..]),
            prior: None,
            carry: None,
        };
        assert!(matches!(p.track(&bad), Err(facecal::Error::Shape { .. })));
    }
}
