//! Core benchmarks on a blendshape rig of ICT size (26,719 vertices × 53 controls):
//! one bounded-tracker solve (prepared once per θ, as in tracking) and one implicit gradient.

/// The allocator of the `facecal` binary (src/main.rs), so the benches time what users run.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use criterion::{criterion_group, criterion_main, Criterion};
use facecal::implicit::{implicit_gradient, Dvhat, ImplicitOptions};
use facecal::rig::{BlendshapeRig, RigExt, Shape};
use facecal::tracker::bounded::BoundedTracker;
use facecal::tracker::{TrackRequest, Tracker};
use rand::{Rng, SeedableRng};

/// A synthetic rig with ICT's sizes: localized shapes (each moves ~15% of the vertices).
fn ict_sized_rig() -> BlendshapeRig {
    let nv = 26_719;
    let n = 53;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let neutral: Vec<f64> = (0..3 * nv).map(|_| rng.gen_range(-10.0..10.0)).collect();
    let shapes = (0..n)
        .map(|j| {
            let centre = rng.gen_range(0..nv);
            let d: Vec<f64> = (0..3 * nv)
                .map(|i| {
                    let dist = ((i / 3) as i64 - centre as i64).unsigned_abs() as f64;
                    if dist < 2000.0 {
                        (1.0 - dist / 2000.0) * ((i + j) as f64 * 0.37).sin()
                    } else {
                        0.0
                    }
                })
                .collect();
            Shape::from_dense(format!("s{j}"), &d, Some(0.0))
        })
        .collect();
    BlendshapeRig::new(neutral, shapes).expect("valid rig")
}

fn benches(c: &mut Criterion) {
    let rig = ict_sized_rig();
    let theta = rig.params().to_vec();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let ctrue: Vec<f64> = (0..rig.n_controls())
        .map(|_| rng.gen_range(-0.2..1.0f64).max(0.0))
        .collect();
    let mut target = rig.eval(&ctrue, &theta);
    target
        .iter_mut()
        .for_each(|v| *v += rng.gen_range(-0.01..0.01));
    let tracker = BoundedTracker::default();
    c.bench_function("bounded_tracker_prepare_ict_size", |b| {
        b.iter(|| tracker.prepare(&rig, &theta).expect("prepare"))
    });
    let prep = tracker.prepare(&rig, &theta).expect("prepare");
    c.bench_function("bounded_tracker_solve_ict_size", |b| {
        b.iter(|| prep.track(&TrackRequest::new(&target)).expect("track"))
    });
    let req = TrackRequest::new(&target);
    let res = prep.track(&req).expect("track");
    let g: Vec<f64> = res
        .controls
        .iter()
        .zip(&ctrue)
        .map(|(a, b)| a - b)
        .collect();
    let subset = rig.active_param_blocks(&ctrue);
    // Stage-1 style (decimated tracker T_D): an expression with four primary controls.
    let free: Vec<bool> = (0..rig.n_controls()).map(|i| i < 4).collect();
    let req_d = TrackRequest {
        target: &target,
        warm: None,
        free: Some(&free),
        prior: None,
        carry: None,
    };
    let res_d = prep.track(&req_d).expect("track");
    let sub_d = rig.active_param_blocks(&res_d.controls);
    c.bench_function("implicit_gradient_decimated_4_controls_ict_size", |b| {
        b.iter(|| {
            implicit_gradient(
                prep.as_ref(),
                &req_d,
                &res_d,
                &g,
                None,
                &Dvhat::Exact,
                None,
                Some(&sub_d),
                &ImplicitOptions::default(),
            )
            .expect("gradient")
        })
    });
    for (name, dv) in [
        ("implicit_gradient_exact_inverse_ict_size", Dvhat::None),
        ("implicit_gradient_exact_ict_size", Dvhat::Exact),
    ] {
        c.bench_function(name, |b| {
            b.iter(|| {
                implicit_gradient(
                    prep.as_ref(),
                    &req,
                    &res,
                    &g,
                    None,
                    &dv,
                    None,
                    Some(&subset),
                    &ImplicitOptions::default(),
                )
                .expect("gradient")
            })
        });
    }
}

criterion_group! {
    name = core;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(4));
    targets = benches
}
criterion_main!(core);
