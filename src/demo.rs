//! The whole pipeline on one rig (the embedded demo rig by default): synthetic performer →
//! Simon-Says calibration → tracker fine-tuning → tracking of a held-out range of motion and a
//! speech sequence with the generic, calibrated and fine-tuned rigs → retargeting to a second
//! identity → metrics.

use crate::calibrate::{
    align_capture, calibrate, static_points, CalibrateOptions, CalibrationReport,
};
use crate::error::Result;
use crate::finetune::{finetune, FinetuneOptions, FinetuneReport};
use crate::metrics::{self, Classes, EvalReport};
use crate::rig::Rig;
use crate::synth::{self, Performer, SynthOptions};
use crate::track::{track_sequence, SequenceOptions};
use crate::tracker::bounded::BoundedTracker;
use serde::Serialize;

/// Errors of one tracking rig on one performance.
#[derive(Clone, Debug, Serialize)]
pub struct RigScore {
    /// "generic", "calibrated" or "fine-tuned".
    pub rig: String,
    /// Performance ("rom" or "speech").
    pub performance: String,
    /// Mean absolute control error against the ground truth.
    pub control_mae: f64,
    /// Mean absolute error of the controls the truth has at 0 (spurious activations).
    pub spurious_mae: f64,
    /// RMS per-vertex geometry error of R(T(v; θ_T); θ_R) against the frames.
    pub geometry_rms: f64,
}

/// The tracked result of one rig on one performance, with its full metrics.
#[derive(Clone, Debug)]
pub struct DemoRun {
    /// "generic", "calibrated" or "fine-tuned".
    pub rig: String,
    /// "rom" or "speech".
    pub performance: String,
    /// Tracked controls (frames × controls).
    pub controls: Vec<Vec<f64>>,
    /// Metrics against the truth (Section 6.5), with the per-vertex geometry error.
    pub eval: EvalReport,
}

/// Everything the demo computes.
#[derive(Clone, Debug, Serialize)]
pub struct DemoResult {
    /// Scores per rig and performance.
    pub scores: Vec<RigScore>,
    /// Calibration report.
    pub calibration: CalibrationReport,
    /// Fine-tuning report.
    pub finetune: FinetuneReport,
    /// Control names (columns of the controls).
    #[serde(skip)]
    pub names: Vec<String>,
    /// Every tracking run.
    #[serde(skip)]
    pub runs: Vec<DemoRun>,
    /// Ground-truth controls of the range-of-motion performance.
    #[serde(skip)]
    pub rom_truth: Vec<Vec<f64>>,
    /// Tracked controls of the speech performance with the fine-tuned rig (for retargeting).
    #[serde(skip)]
    pub speech_controls: Vec<Vec<f64>>,
    /// Ground-truth controls of the speech performance.
    #[serde(skip)]
    pub speech_truth: Vec<Vec<f64>>,
    /// Seconds per step.
    pub seconds: Vec<(String, f64)>,
}

/// Demo settings.
#[derive(Clone, Debug)]
pub struct DemoOptions {
    /// Seed of the synthetic performer.
    pub seed: u64,
    /// Fine-tuning iterations per stage (default 15).
    pub iterations: usize,
    /// Spurious controls of stages 3-4 (default 8).
    pub n_spurious: usize,
}

impl Default for DemoOptions {
    fn default() -> Self {
        DemoOptions {
            seed: 7,
            iterations: 15,
            n_spurious: 8,
        }
    }
}

/// One tracking configuration: name, rig, θ_T, θ_R, sequence options.
type Run<'a> = (
    &'a str,
    &'a dyn Rig,
    &'a [f64],
    &'a [f64],
    &'a SequenceOptions,
);

/// Runs the pipeline on `template` (a rig with vertex outputs).
pub fn run(
    template: &dyn Rig,
    template_clone: Box<dyn Rig>,
    o: &DemoOptions,
) -> Result<DemoResult> {
    let mut seconds = Vec::new();
    let mut t = std::time::Instant::now();
    let mut lap = |name: &str, seconds: &mut Vec<(String, f64)>| {
        seconds.push((name.to_string(), t.elapsed().as_secs_f64()));
        t = std::time::Instant::now();
    };
    let set0 = synth::default_expression_set(template)?;
    let set = set0.resolve(template)?;
    let so = SynthOptions {
        seed: o.seed,
        ..Default::default()
    };
    let perf = Performer::new(template, None, &so)?;
    let (caps, _mistakes) = synth::captures(template, &perf, &set, &so);
    let rom_truth = synth::range_of_motion(&set, o.seed, 7);
    let speech_truth = synth::speech(template, o.seed, 240);
    let rom: Vec<Vec<f64>> = rom_truth
        .iter()
        .map(|c| perf.geometry(template, c))
        .collect();
    let speech: Vec<Vec<f64>> = speech_truth
        .iter()
        .map(|c| perf.geometry(template, c))
        .collect();
    lap("synthetic performer", &mut seconds);

    let mut rig = template_clone;
    let calibration = calibrate(
        rig.as_mut(),
        &set,
        &caps,
        &CalibrateOptions::for_framework(template.framework()),
    )?;
    lap("calibration", &mut seconds);
    let set_cal = set0.resolve(rig.as_ref())?;
    let theta_r = rig.params().to_vec();
    let rest_r = rig.rest(&theta_r);
    let fixed = static_points(&set_cal, rig.n_points());
    let aligned: Vec<Vec<f64>> = caps
        .iter()
        .map(|c| align_capture(c, &rest_r, fixed.clone()).0)
        .collect();
    let tracker = BoundedTracker::default();
    let fo = FinetuneOptions {
        n_spurious: o.n_spurious,
        ..FinetuneOptions::for_framework(rig.framework())
    }
    .with_iterations(o.iterations);
    let (theta_t, ft) = finetune(rig.as_ref(), &theta_r, &tracker, &set_cal, &aligned, &fo)?;
    lap("fine-tuning", &mut seconds);

    let mut scores = Vec::new();
    let mut runs_out = Vec::new();
    let mut speech_controls = Vec::new();
    let seq = SequenceOptions {
        align: true,
        align_points: fixed.clone(),
        ..Default::default()
    };
    let seq_template = SequenceOptions {
        align: true,
        align_points: static_points(&set, template.n_points()),
        ..Default::default()
    };
    for (perf_name, frames, truth) in [
        ("rom", &rom, &rom_truth),
        ("speech", &speech, &speech_truth),
    ] {
        let runs: [Run; 3] = [
            (
                "generic",
                template,
                template.params(),
                template.params(),
                &seq_template,
            ),
            ("calibrated", rig.as_ref(), &theta_r, &theta_r, &seq),
            ("fine-tuned", rig.as_ref(), &theta_t, &theta_r, &seq),
        ];
        for (name, r, th_t, th_r, so) in runs {
            let (ctrl, _) = track_sequence(r, th_t, &tracker, frames, so)?;
            let rest = r.rest(th_r);
            let aligned: Vec<Vec<f64>> = frames
                .iter()
                .map(|f| align_capture(f, &rest, so.align_points.clone()).0)
                .collect();
            let names = r.control_names();
            let mut eval = metrics::evaluate(names, &ctrl, truth, &Classes::by_prefix(names))?;
            let geo = metrics::geometry_error(r, &ctrl, &aligned)?;
            scores.push(RigScore {
                rig: name.into(),
                performance: perf_name.into(),
                control_mae: eval.mae,
                spurious_mae: eval.spurious.mae,
                geometry_rms: (geo.rms_mean),
            });
            eval.geometry = Some(geo);
            if perf_name == "speech" && name == "fine-tuned" {
                speech_controls = ctrl.clone();
            }
            runs_out.push(DemoRun {
                rig: name.into(),
                performance: perf_name.into(),
                controls: ctrl,
                eval,
            });
        }
    }
    lap("tracking", &mut seconds);
    Ok(DemoResult {
        scores,
        calibration,
        finetune: ft,
        names: template.control_names().to_vec(),
        runs: runs_out,
        rom_truth,
        speech_controls,
        speech_truth,
        seconds,
    })
}
