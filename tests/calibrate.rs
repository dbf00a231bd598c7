//! Simon-Says calibration on synthetic performers: masked errors drop for every expression,
//! the performer's expressions are recovered to within the noise, the mistake check finds the
//! injected mistakes that move the face where the asked-for controls do not and nothing on a
//! performer who makes none, and tracking a held-out range of motion with the calibrated rig
//! beats the uncalibrated rig — while the naive calibration does worse.

use facecal::calibrate::{calibrate, CalibrateOptions};
use facecal::expressions::ExpressionSet;
use facecal::rig::demo::demo_rig;
use facecal::rig::{BlendshapeRig, Rig, RigExt};
use facecal::synth::{self, MistakeKind, MistakeOptions, Performer, Profile, SynthOptions};
use facecal::tracker::bounded::BoundedTracker;
use facecal::tracker::{TrackRequest, Tracker};

/// Tracks each frame after aligning it rigidly to the rig's neutral on the static points (the
/// rig's rigid frame, Section 5.5), and returns the mean absolute control error.
fn mean_abs_control_error(
    rig: &dyn Rig,
    frames: &[Vec<f64>],
    truth: &[Vec<f64>],
    set: &facecal::expressions::ResolvedSet,
) -> f64 {
    let tracker = BoundedTracker::default();
    let theta = rig.params().to_vec();
    let prep = tracker.prepare(rig, &theta).unwrap();
    let rest = rig.rest(&theta);
    let fixed = facecal::calibrate::static_points(set, rig.n_points());
    let mut s = 0.0;
    let mut n = 0usize;
    for (f, t) in frames.iter().zip(truth) {
        let (f, _) = facecal::calibrate::align_capture(f, &rest, fixed.clone());
        let c = prep.track(&TrackRequest::new(&f)).unwrap().controls;
        s += c.iter().zip(t).map(|(a, b)| (a - b).abs()).sum::<f64>();
        n += c.len();
    }
    s / n as f64
}

struct Case {
    rig: BlendshapeRig,
    performer: Performer,
    set: facecal::expressions::ResolvedSet,
    captures: Vec<Vec<f64>>,
    mistakes: Vec<synth::Mistake>,
    opts: SynthOptions,
}

fn case(profile: Profile, mistakes: bool) -> Case {
    let rig = demo_rig();
    let set = ExpressionSet::load("arkit").unwrap().resolve(&rig).unwrap();
    let mut opts = SynthOptions {
        seed: 5,
        ..SynthOptions::of_profile(profile)
    };
    if !mistakes {
        opts.mistakes = MistakeOptions::none();
    }
    let performer = Performer::new(&rig, None, &opts).unwrap();
    let (captures, mistakes) = synth::captures(&rig, &performer, &set, &opts);
    Case {
        rig,
        performer,
        set,
        captures,
        mistakes,
        opts,
    }
}

#[test]
fn calibration_lowers_masked_error_and_recovers_expressions() {
    let c = case(Profile::Hard, false);
    let mut rig = c.rig.clone();
    let rep = calibrate(&mut rig, &c.set, &c.captures, &CalibrateOptions::default()).unwrap();
    assert_eq!(rep.method, "exact");
    assert!(rep.neutral_replaced);
    let noise_rms = c.opts.noise * 3f64.sqrt();
    for (e, r) in c.set.expressions.iter().zip(&rep.expressions) {
        eprintln!(
            "{}: masked {:.4} -> {:.4}, whole {:.4} -> {:.4}",
            r.name, r.masked_before, r.masked_after, r.whole_before, r.whole_after
        );
        let _ = e;
    }
    for (k, (e, r)) in c.set.expressions.iter().zip(&rep.expressions).enumerate() {
        // A capture the other captures of its shapes disagree with (the b-pop phoneme's
        // fractional strengths through the performer's response curves) counts less: its own
        // error may rise.
        if e.controls.iter().all(|v| *v == 0.0)
            || r.decision == facecal::calibrate::Decision::DownWeighted
        {
            continue;
        }
        assert!(
            r.masked_after < r.masked_before,
            "{}: {} → {}",
            r.name,
            r.masked_before,
            r.masked_after
        );
        // An expression whose controls no other expression uses is recovered to within the
        // noise of one capture (RMS per vertex of isotropic noise σ is √3·σ): the calibrated
        // expression's *shape* R(c) − R(0) is closer to the performer's true (noise-free)
        // change from its neutral than a capture's difference to the neutral capture (√2
        // times that noise). The rest itself is the neutral as captured, noise included.
        let exclusive = c.set.expressions.iter().enumerate().all(|(l, o)| {
            l == k
                || o.controls
                    .iter()
                    .zip(&e.controls)
                    .all(|(a, b)| *a == 0.0 || *b == 0.0)
        });
        if exclusive {
            // The performer's geometry in the calibrated rig's rigid frame (static points).
            let fixed = facecal::calibrate::static_points(&c.set, rig.n_points());
            let rest = rig.rest(rig.params());
            let n = c.rig.n_controls();
            let true_neutral = facecal::calibrate::align_capture(
                &c.performer.geometry(&c.rig, &vec![0.0; n]),
                &rest,
                fixed.clone(),
            )
            .0;
            let truth_expr = facecal::calibrate::align_capture(
                &c.performer.geometry(&c.rig, &e.controls),
                &rest,
                fixed,
            )
            .0;
            let truth = facecal::linalg::sub(&truth_expr, &true_neutral);
            let got = facecal::linalg::sub(&rig.eval(&e.controls, rig.params()), &rest);
            let mask = e.mask.as_ref().unwrap();
            let err = (mask
                .iter()
                .map(|&p| {
                    (0..3)
                        .map(|d| (got[3 * p as usize + d] - truth[3 * p as usize + d]).powi(2))
                        .sum::<f64>()
                })
                .sum::<f64>()
                / mask.len() as f64)
                .sqrt();
            assert!(
                err <= noise_rms && r.masked_after <= 2.0 * noise_rms,
                "{}: {err} from the truth, {} from the capture, vs noise {noise_rms}",
                r.name,
                r.masked_after
            );
        }
    }
}

/// The mistakes found per expression by the default calibration (its report).
fn found(rep: &facecal::calibrate::CalibrationReport, expression: &str) -> Vec<(String, f64)> {
    rep.expressions
        .iter()
        .find(|r| r.name == expression)
        .unwrap()
        .spurious
        .clone()
}

#[test]
fn the_mistake_check_finds_other_region_mistakes_and_proper_beats_naive_on_held_out_rom() {
    let c = case(Profile::Classic, true);
    assert_eq!(c.mistakes.len(), 3);
    let mut augmented = c.rig.clone();
    let rep = calibrate(
        &mut augmented,
        &c.set,
        &c.captures,
        &CalibrateOptions::default(),
    )
    .unwrap();
    for m in &c.mistakes {
        let spurious = found(&rep, &m.expression);
        let hit = spurious.iter().find(|(n, _)| *n == m.control);
        assert!(
            hit.is_some(),
            "mistake {m:?} not found; spurious reported: {spurious:?}"
        );
        let (_, v) = hit.unwrap();
        assert!((v - m.value).abs() < 0.25, "{m:?} found at {v}");
    }
    // Masks and c⁺ keep the mistakes (and everything outside an expression's region) out of
    // the fit.
    let proper = augmented;
    let mut naive = c.rig.clone();
    calibrate(&mut naive, &c.set, &c.captures, &CalibrateOptions::naive()).unwrap();
    // Held-out range of motion in the performer's (rig) frame.
    let truth = synth::range_of_motion(&c.set, 9, 7);
    let frames: Vec<Vec<f64>> = truth
        .iter()
        .map(|t| c.performer.geometry(&c.rig, t))
        .collect();
    let e_generic = mean_abs_control_error(&c.rig, &frames, &truth, &c.set);
    let e_naive = mean_abs_control_error(&naive, &frames, &truth, &c.set);
    let e_proper = mean_abs_control_error(&proper, &frames, &truth, &c.set);
    eprintln!("ROM mean |control error|: uncalibrated {e_generic:.4}, naive {e_naive:.4}, proper {e_proper:.4}");
    assert!(
        e_proper < e_generic,
        "calibrated {e_proper} vs uncalibrated {e_generic}"
    );
    assert!(e_proper < e_naive, "proper {e_proper} vs naive {e_naive}");
}

/// A performer of every kind of mistake (the default profile): each stray of another region or
/// of the other side of a one-sided expression large enough to matter (0.2 and more) is found,
/// and nothing is found in an expression performed as asked.
#[test]
fn the_mistake_check_finds_the_strays_that_move_the_face_elsewhere() {
    let c = case(Profile::Hard, true);
    let mut rig = c.rig.clone();
    let rep = calibrate(&mut rig, &c.set, &c.captures, &CalibrateOptions::default()).unwrap();
    let names = c.rig.control_names();
    for r in &rep.expressions {
        let m = c.mistakes.iter().find(|m| m.expression == r.name);
        eprintln!("{}: injected {m:?}, found {:?}", r.name, r.spurious);
    }
    for r in &rep.expressions {
        let m = c
            .mistakes
            .iter()
            .find(|m| m.expression == r.name && m.adds_control());
        for (n, _) in &r.spurious {
            assert!(
                m.is_some_and(|m| m.control == *n),
                "{}: found {n}, injected {m:?}",
                r.name
            );
        }
    }
    let _ = names;
    let mut checked = 0;
    for m in &c.mistakes {
        if !matches!(m.kind, MistakeKind::OtherSide | MistakeKind::OtherRegion) || m.value < 0.2 {
            continue;
        }
        let spurious = found(&rep, &m.expression);
        assert!(
            spurious.iter().any(|(n, _)| *n == m.control),
            "{m:?} not found: {spurious:?}"
        );
        checked += 1;
    }
    eprintln!("{checked} mistakes checked");
}

/// A performer who makes no mistake: the check finds none, although the performer's shapes
/// differ from the template's (scale, other shapes mixed in on their own points).
#[test]
fn the_mistake_check_finds_nothing_in_captures_performed_as_asked() {
    let c = case(Profile::Hard, false);
    let mut rig = c.rig.clone();
    let rep = calibrate(&mut rig, &c.set, &c.captures, &CalibrateOptions::default()).unwrap();
    for r in &rep.expressions {
        assert!(r.spurious.is_empty(), "{}: {:?}", r.name, r.spurious);
    }
}

#[test]
fn mask_mistakes_drops_the_mistaken_regions() {
    let c = case(Profile::Classic, true);
    let mut rig = c.rig.clone();
    let rep = calibrate(
        &mut rig,
        &c.set,
        &c.captures,
        &CalibrateOptions {
            mask_mistakes: true,
            ..Default::default()
        },
    )
    .unwrap();
    for m in &c.mistakes {
        let r = rep
            .expressions
            .iter()
            .find(|r| r.name == m.expression)
            .unwrap();
        assert!(
            r.spurious.iter().any(|(n, _)| *n == m.control),
            "{m:?} not reported: {:?}",
            r.spurious
        );
        let e = c
            .set
            .expressions
            .iter()
            .find(|e| e.name == m.expression)
            .unwrap();
        let full = e.mask.as_ref().map_or(c.rig.n_points(), |v| v.len());
        assert!(r.mask_points <= full, "{}: mask grew", r.name);
    }
    // The masked error still drops for every expression.
    for (e, r) in c.set.expressions.iter().zip(&rep.expressions) {
        if e.controls.iter().any(|v| *v != 0.0) {
            assert!(
                r.masked_after <= r.masked_before,
                "{}: {} → {}",
                r.name,
                r.masked_before,
                r.masked_after
            );
        }
    }
}

#[test]
fn the_neutral_pooled_from_every_capture_is_closer_to_the_performers() {
    // Mistakes included: the agreement test keeps the points they move out of the pool.
    let c = case(Profile::Hard, true);
    let n = c.rig.n_controls();
    let fixed = facecal::calibrate::static_points(&c.set, c.rig.n_points());
    let error_of_rest = |pool: bool| {
        let mut rig = c.rig.clone();
        let opts = CalibrateOptions {
            pool_neutral: pool,
            ..Default::default()
        };
        let rep = calibrate(&mut rig, &c.set, &c.captures, &opts).unwrap();
        let rest = rig.rest(rig.params());
        let truth = facecal::calibrate::align_capture(
            &c.performer.geometry(&c.rig, &vec![0.0; n]),
            &rest,
            fixed.clone(),
        )
        .0;
        let rms = (facecal::linalg::norm2(&facecal::linalg::sub(&rest, &truth))
            / rest.len() as f64)
            .sqrt();
        (rms, rep)
    };
    let (alone, rep_alone) = error_of_rest(false);
    let (pooled, rep) = error_of_rest(true);
    let p = rep.neutral_pool.as_ref().expect("pooled");
    eprintln!(
        "neutral error per coordinate: capture alone {alone:.5}, pooled {pooled:.5} ({:.1} captures per point, σ {:.5} → {:.5}, {} samples kept out)",
        p.mean_captures, c.opts.noise, p.sigma, p.rejected
    );
    assert!(rep_alone.neutral_pool.is_none());
    assert!((alone / c.opts.noise - 1.0).abs() < 0.15, "{alone}");
    assert!(pooled < 0.5 * alone, "pooled {pooled} vs {alone}");
    // What the report claims is what the rest shows (within 25 %).
    assert!(
        (pooled / p.sigma - 1.0).abs() < 0.25,
        "{pooled} vs {}",
        p.sigma
    );
    assert!(p.rejected > 0, "the mistakes' points are kept out");
}
