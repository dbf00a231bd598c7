//! Tracker fine-tuning on a synthetic performer the linear rig cannot reproduce (nonlinear
//! responses, correctives, mixing): each stage lowers the Simon-Says control error, and the
//! fine-tuned tracking rig tracks a held-out range of motion better than the calibrated rig
//! while the geometry error through θ_R grows by less than 10%.

use facecal::calibrate::{align_all, align_capture, calibrate, static_points, CalibrateOptions};
use facecal::expressions::ExpressionSet;
use facecal::finetune::{finetune, FinetuneOptions};
use facecal::rig::demo::demo_rig;
use facecal::rig::{Rig, RigExt};
use facecal::synth::{self, Performer, SynthOptions};
use facecal::tracker::bounded::BoundedTracker;
use facecal::tracker::{TrackRequest, Tracker};

#[test]
fn stages_improve_and_held_out_rom_tracks_better() {
    let template = demo_rig();
    let set = ExpressionSet::load("arkit")
        .unwrap()
        .resolve(&template)
        .unwrap();
    let o = SynthOptions {
        seed: 11,
        ..Default::default()
    };
    let perf = Performer::new(&template, None, &o).unwrap();
    let (caps, _) = synth::captures(&template, &perf, &set, &o);
    let mut rig = template.clone();
    calibrate(&mut rig, &set, &caps, &CalibrateOptions::default()).unwrap();
    let set = ExpressionSet::load("arkit").unwrap().resolve(&rig).unwrap();
    let theta_r = rig.params().to_vec();
    let rest = rig.rest(&theta_r);
    let fixed = static_points(&set, rig.n_points());
    let aligned = align_all(&caps, &rest, fixed.as_deref());
    let tracker = BoundedTracker::default();
    let opts = FinetuneOptions {
        n_spurious: 8,
        ..FinetuneOptions::default()
    }
    .with_iterations(15);
    let (theta_t, rep) = finetune(&rig, &theta_r, &tracker, &set, &aligned, &opts).unwrap();
    for s in &rep.stages {
        eprintln!(
            "stage {}: total control error {:.4} → {:.4}; loss {:?}",
            s.stage,
            s.before.total(),
            s.after.total(),
            &s.loss[..s.loss.len().min(6)]
        );
        assert!(
            s.after.total() <= s.before.total() + 1e-12,
            "stage {} got worse",
            s.stage
        );
    }
    let first = rep.stages.first().unwrap().before.total();
    let last = rep.stages.last().unwrap().after.total();
    // Stages that fit the captures and track the performance-like frames made of them worse
    // are undone (`FinetuneOptions::validate`), so the gain on the captures is what carries.
    assert!(
        last < 0.95 * first,
        "fine-tuning should lower the Simon-Says control error: {first} → {last}"
    );

    // Held-out ROM.
    let truth = synth::range_of_motion(&set, 21, 7);
    let frames: Vec<Vec<f64>> = truth
        .iter()
        .map(|t| align_capture(&perf.geometry(&template, t), &rest, fixed.clone()).0)
        .collect();
    let track_err = |theta: &[f64]| -> (f64, f64) {
        let prep = tracker.prepare(&rig, theta).unwrap();
        let (mut ce, mut ge) = (0.0, 0.0);
        for (f, t) in frames.iter().zip(&truth) {
            let c = prep.track(&TrackRequest::new(f)).unwrap().controls;
            ce += c.iter().zip(t).map(|(a, b)| (a - b).abs()).sum::<f64>() / c.len() as f64;
            let v = rig.eval(&c, &theta_r);
            ge +=
                v.iter().zip(f).map(|(a, b)| (a - b).powi(2)).sum::<f64>() / rig.n_points() as f64;
        }
        (ce / frames.len() as f64, (ge / frames.len() as f64).sqrt())
    };
    let (c_cal, g_cal) = track_err(&theta_r);
    let (c_ft, g_ft) = track_err(&theta_t);
    eprintln!("ROM control error: calibrated {c_cal:.4}, fine-tuned {c_ft:.4}; geometry RMS {g_cal:.4} → {g_ft:.4}");
    assert!(c_ft < c_cal, "fine-tuned {c_ft} vs calibrated {c_cal}");
    assert!(
        g_ft < 1.1 * g_cal,
        "geometry error grew from {g_cal} to {g_ft}"
    );
}

/// A tracker that fails (an error, like a crashed black box) on chosen calls: its first
/// `first_n` track calls, and every call on the capture `bad` (matched by its target), or every
/// call after `after` calls.
struct Flaky {
    inner: BoundedTracker,
    first_n: usize,
    bad: Option<Vec<f64>>,
    after: Option<usize>,
    calls: std::sync::atomic::AtomicUsize,
}

struct FlakyPrepared<'a> {
    owner: &'a Flaky,
    inner: Box<dyn facecal::tracker::PreparedTracker + 'a>,
}

impl Tracker for Flaky {
    fn name(&self) -> String {
        "flaky".into()
    }
    fn differentiability(&self) -> facecal::tracker::Differentiability {
        self.inner.differentiability()
    }
    fn prepare<'a>(
        &'a self,
        rig: &'a dyn Rig,
        theta: &'a [f64],
    ) -> facecal::Result<Box<dyn facecal::tracker::PreparedTracker + 'a>> {
        Ok(Box::new(FlakyPrepared {
            owner: self,
            inner: self.inner.prepare(rig, theta)?,
        }))
    }
}

impl facecal::tracker::PreparedTracker for FlakyPrepared<'_> {
    fn rig(&self) -> &dyn Rig {
        self.inner.rig()
    }
    fn theta(&self) -> &[f64] {
        self.inner.theta()
    }
    fn track(&self, req: &TrackRequest) -> facecal::Result<facecal::tracker::TrackResult> {
        let o = self.owner;
        let k = o.calls.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        let bad = o.bad.as_deref().is_some_and(|b| b == req.target);
        if k < o.first_n || bad || o.after.is_some_and(|a| k >= a) {
            return Err(facecal::Error::invalid("flaky tracker: failing on purpose"));
        }
        self.inner.track(req)
    }
    fn tracker_vjp(
        &self,
        req: &TrackRequest,
        result: &facecal::tracker::TrackResult,
        w: &[f64],
        subset: Option<&facecal::rig::ParamSubset>,
    ) -> Option<facecal::Result<Vec<f64>>> {
        self.inner.tracker_vjp(req, result, w, subset)
    }
    fn tracker_adjoint(
        &self,
        req: &TrackRequest,
        result: &facecal::tracker::TrackResult,
        w: &[f64],
    ) -> Option<facecal::Result<facecal::tracker::Adjoint>> {
        self.inner.tracker_adjoint(req, result, w)
    }
}

/// `finetune` survives tracker failures like `track` (issue 18): a tracker failing on its
/// first calls recovers by the retry; one failing on one capture every time leaves that
/// expression out (named in each stage's `left_out` and its errors' `failed`) and the run
/// finishes; one failing on everything stops the run with an error, after handing the best
/// θ_T so far (that of the completed stages) to the checkpoint sink.
#[test]
fn finetune_survives_tracker_failures() {
    use facecal::finetune::{finetune_with, Checkpoint, RunControl};
    let rig = demo_rig();
    let set = ExpressionSet::load("arkit").unwrap().resolve(&rig).unwrap();
    let o = SynthOptions {
        seed: 3,
        ..Default::default()
    };
    let perf = Performer::new(&rig, None, &o).unwrap();
    let (caps, _) = synth::captures(&rig, &perf, &set, &o);
    let theta_r = rig.params().to_vec();
    let rest = rig.rest(&theta_r);
    let fixed = static_points(&set, rig.n_points());
    let caps = align_all(&caps, &rest, fixed.as_deref());
    let opts = FinetuneOptions {
        n_spurious: 2,
        stages: vec![2, 3],
        denoise: false,
        noise: Some(0.0),
        ..FinetuneOptions::default()
    }
    .with_iterations(3);
    let flaky = |first_n, bad: Option<usize>, after| Flaky {
        inner: BoundedTracker::default(),
        first_n,
        bad: bad.map(|k| caps[k].clone()),
        after,
        calls: Default::default(),
    };
    let (clean, clean_rep) =
        finetune(&rig, &theta_r, &flaky(0, None, None), &set, &caps, &opts).unwrap();
    assert!(clean_rep.stages.iter().all(|s| s.left_out.is_empty()));

    // Three failures at the start: each retried once, nothing left out, the same θ_T.
    let (t, rep) = finetune(&rig, &theta_r, &flaky(3, None, None), &set, &caps, &opts).unwrap();
    assert!(rep.stages.iter().all(|s| s.left_out.is_empty()));
    assert_eq!(t, clean);

    // One capture that always fails: left out, named, the run finishes.
    let bad = 5;
    let (t, rep) = finetune(
        &rig,
        &theta_r,
        &flaky(0, Some(bad), None),
        &set,
        &caps,
        &opts,
    )
    .unwrap();
    assert!(t.iter().all(|x| x.is_finite()));
    assert_eq!(rep.stages.len(), 2);
    for s in &rep.stages {
        assert_eq!(s.left_out, vec![set.expressions[bad].name.clone()]);
        assert_eq!(s.before.failed, vec![bad]);
        assert!(s.after.total() <= s.before.total() + 1e-12);
    }

    // Failing on everything after the first stage: an error, and the checkpoint sink got the
    // θ_T of stage 2 (the best so far) marked as an interruption of stage 3.
    let got = std::sync::Mutex::new(Vec::<Checkpoint>::new());
    let sink = |c: &Checkpoint| -> facecal::Result<()> {
        got.lock().unwrap().push(c.clone());
        Ok(())
    };
    let ctl = RunControl {
        checkpoint: Some(&sink),
        ..Default::default()
    };
    // Calls of the clean run up to the end of stage 2: count them with a tracker that never
    // fails, stopping after stage 2.
    let count = flaky(0, None, None);
    let two = FinetuneOptions {
        stages: vec![2],
        ..opts.clone()
    };
    finetune(&rig, &theta_r, &count, &set, &caps, &two).unwrap();
    let n2 = count.calls.load(std::sync::atomic::Ordering::SeqCst);
    let e = finetune_with(
        &rig,
        &theta_r,
        &flaky(0, None, Some(n2)),
        &set,
        &caps,
        &opts,
        &ctl,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("failed on every"), "{e}");
    let got = got.into_inner().unwrap();
    let last = got.last().expect("a checkpoint before the error");
    assert!(last.info.interrupted, "{:?}", last.info);
    assert_eq!(last.info.completed_stages, vec![2]);
    assert_eq!(last.info.stage, Some(3));
    assert_eq!(got[0].theta_t, last.theta_t);
    assert!(last.theta_t.iter().all(|x| x.is_finite()));
}
