//! The whole pipeline on one rig (the embedded demo rig by default): one
//! [`crate::experiment`] trial — a synthetic performer, Simon-Says calibration, tracker
//! fine-tuning, and the held-out range of motion and speech tracked with the template, fitted,
//! calibrated, fine-tuned and true rigs — with the tracked controls kept for the report and
//! for retargeting.

use crate::error::Result;
use crate::experiment::{run_trial, TrialOptions, TrialResult};
use crate::finetune::FinetuneOptions;
use crate::io::AnyRig;
use crate::rig::RigExt;
use crate::synth::{self, SynthOptions};

/// Demo settings.
#[derive(Clone, Debug)]
pub struct DemoOptions {
    /// Seed of the synthetic performer.
    pub seed: u64,
    /// Fine-tuning iterations per stage (default 15).
    pub iterations: usize,
    /// Spurious controls of stages 3-4 (default 8).
    pub n_spurious: usize,
    /// Capture noise, standard deviation in rig units (default 0.005, the noise of a rig in cm;
    /// `SynthOptions::for_rig` gives it for a rig of any unit).
    pub noise: f64,
    /// Track the calibrated and fine-tuned rigs with the tracker chosen on the captures
    /// ([`crate::calibrate::choose_tracker`], as `calibrate` does by default; default true).
    pub select_tracker: bool,
    /// Also run the trial from 2D landmarks ([`TrialOptions::landmarks`]: the same performer
    /// seen through a webcam-like camera, fine-tuned for that landmark tracker; default true).
    pub landmarks: bool,
    /// The rig's own landmark set for that trial (None: 68 spread over its moving points).
    pub landmark_set: Option<crate::rig::LandmarkSet>,
}

impl Default for DemoOptions {
    fn default() -> Self {
        DemoOptions {
            seed: 7,
            iterations: 15,
            n_spurious: 8,
            noise: SynthOptions::default().noise,
            select_tracker: true,
            landmarks: true,
            landmark_set: None,
        }
    }
}

/// Everything the demo computes: the trial, with every run's tracked controls.
#[derive(Clone, Debug)]
pub struct DemoResult {
    /// The trial (scores, shape errors, calibration and fine-tuning reports, runs, truth).
    pub trial: TrialResult,
    /// Control names (columns of the controls).
    pub names: Vec<String>,
    /// The same performer tracked from 2D landmarks ([`DemoOptions::landmarks`]).
    pub landmarks: Option<TrialResult>,
}

impl DemoResult {
    /// The tracked controls of `rig` on `take`.
    pub fn controls(&self, rig: &str, take: &str) -> Option<&[Vec<f64>]> {
        self.trial
            .runs
            .iter()
            .find(|r| r.rig == rig && r.take == take)
            .map(|r| r.controls.as_slice())
    }
    /// The ground truth of `take`.
    pub fn truth(&self, take: &str) -> Option<&[Vec<f64>]> {
        self.trial
            .truth
            .iter()
            .find(|(t, _)| t == take)
            .map(|(_, c)| c.as_slice())
    }
}

/// Runs the pipeline on `template` (a rig with vertex outputs).
pub fn run(template: &AnyRig, o: &DemoOptions, progress: &dyn Fn(&str)) -> Result<DemoResult> {
    let rig = template.as_rig();
    let set = synth::default_expression_set(rig)?;
    let finetune = FinetuneOptions {
        n_spurious: o.n_spurious,
        ..FinetuneOptions::for_framework(rig.framework())
    }
    .with_iterations(o.iterations);
    let to = TrialOptions {
        seed: o.seed,
        noise: o.noise,
        finetune: Some(finetune),
        keep_runs: true,
        select_tracker: o.select_tracker,
        ..Default::default()
    };
    let trial = run_trial(template, &set, &to, progress)?;
    let landmarks = if o.landmarks {
        let lo = TrialOptions {
            landmarks: Some(crate::experiment::LandmarkOptions {
                set: o.landmark_set.clone(),
            }),
            ..to
        };
        Some(run_trial(template, &set, &lo, &|step| {
            progress(&format!("{step} (2D landmarks)"))
        })?)
    } else {
        None
    };
    Ok(DemoResult {
        trial,
        names: rig.control_names().to_vec(),
        landmarks,
    })
}
