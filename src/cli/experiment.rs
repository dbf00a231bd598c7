//! `facecal experiment`: the quality sweep over rigs × noise levels × seeds
//! (library: [`crate::experiment`]).

use crate::experiment::{self, lookup, SummaryRow, SweepOptions, RIGS};
use crate::tracker::bounded::BoundedOptions;
use anyhow::{bail, Context};
use clap::Args;
use std::path::PathBuf;

/// Arguments of `facecal experiment`.
#[derive(Args, Debug)]
pub struct ExperimentArgs {
    /// Rigs, comma separated: `demo`, `ict` (the ICT-FaceKit folder of --ict-dir; performers
    /// on its identity meshes), `joint` (small synthetic joint rig), `pca` (synthetic semantic
    /// FLAME-structured rig), or `.rig` files.
    #[arg(long, value_delimiter = ',', default_value = "demo,ict,joint,pca")]
    pub rigs: Vec<String>,
    /// Seeds: a list (`1,2,3`) or a range (`1-5`).
    #[arg(long, default_value = "1-5")]
    pub seeds: String,
    /// Capture noise levels, comma separated, as standard deviations relative to a 15 cm
    /// face (scaled by each rig's face size).
    #[arg(long, value_delimiter = ',', default_value = "0,0.005,0.02")]
    pub noise: Vec<f64>,
    /// The synthetic performers: `hard` (mistakes of every kind in a quarter of the
    /// captures, shapes mixed with other shapes, responses c^γ with γ in [0.7, 1.5], 60
    /// correctives; docs/pipeline.md, "facecal synth performer") or `classic` (three mistakes of
    /// another region, mixing within a region, milder responses, 6 correctives).
    #[arg(long, default_value = "hard", value_parser = parse_profile)]
    pub profile: crate::synth::Profile,
    /// Performers make no mistakes.
    #[arg(long)]
    pub no_mistakes: bool,
    /// Fine-tuning iterations per stage (default: the framework's, 50 / 50 / 50 / 20).
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Skip fine-tuning.
    #[arg(long)]
    pub no_finetune: bool,
    /// The tracker's L1 weight W for fine-tuning and scoring (as `--tracker bounded?l1=W`;
    /// default 1e-4, at length scale 1).
    #[arg(long, value_name = "W")]
    pub l1: Option<f64>,
    /// Track with the debiased L1 (as `--tracker bounded?debias=1`): the L1 solve picks the
    /// active controls, a second solve without it gives their values.
    #[arg(long)]
    pub debias: bool,
    /// Track the calibrated and fine-tuned rigs with --l1/--debias like the other rigs, not
    /// with the tracker chosen on each performer's captures (as `calibrate
    /// --no-select-tracker`).
    #[arg(long)]
    pub no_select_tracker: bool,
    /// Calibrate without the Eq. 32 augmentation (as `calibrate --no-augment`): the
    /// captures' mistakes are learnt into the asked-for shapes.
    #[arg(long)]
    pub no_augment: bool,
    /// Calibrate with the spurious controls' regions masked out (as `calibrate --mask-mistakes`).
    #[arg(long)]
    pub mask_mistakes: bool,
    /// Calibrate with the captured neutral smoothed by the prior (as `calibrate --smooth-neutral`).
    #[arg(long)]
    pub smooth_neutral: bool,
    /// Calibrate with the neutral capture alone as the neutral (as `calibrate --no-pool-neutral`).
    #[arg(long)]
    pub no_pool_neutral: bool,
    /// Calibrate without weighing down the captures that disagree with the others about the
    /// shapes they share (as `calibrate --config` with `prior.robust = false`).
    #[arg(long)]
    pub no_robust_weights: bool,
    /// Track every rig from 2D landmarks: the takes seen through a webcam-like camera (0.5 px
    /// noise; the rig's own landmark set, ICT-FaceKit's 68, else 68 spread over its moving
    /// points), a head pose solved per frame, fine-tuning through that landmark tracker; the
    /// controls the landmarks cannot see are left out of the scores (and listed).
    #[arg(long)]
    pub landmarks: bool,
    /// The Simon-Says expression set of every rig: a built-in name or a TOML file (default:
    /// each rig's own: `arkit` on the demo rig, `arkit-full` on ICT, whose rig has every ARKit
    /// shape). The range-of-motion take ramps the
    /// set's expressions, so it follows the set; the speech take does not.
    #[arg(long)]
    pub expressions: Option<String>,
    /// The ICT-FaceKit folder (default: $FACECAL_ICT_DIR, else ../shared/data/ict-facekit).
    #[arg(long)]
    pub ict_dir: Option<PathBuf>,
    /// Write every cell's results (JSON) here.
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// Add the sweep's section (tables, charts) to this report folder.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Parses a performer profile (`hard`, `classic`).
pub fn parse_profile(s: &str) -> Result<crate::synth::Profile, String> {
    crate::synth::Profile::parse(s).map_err(|e| e.to_string())
}

/// Parses `1,2,3` or `1-5`.
pub fn parse_seeds(s: &str) -> anyhow::Result<Vec<u64>> {
    let bad = || format!("--seeds {s}: expected a list like 1,2,3 or a range like 1-5");
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b): (u64, u64) = (
                    a.trim().parse().with_context(bad)?,
                    b.trim().parse().with_context(bad)?,
                );
                if b < a || b - a > 10_000 {
                    bail!(bad());
                }
                out.extend(a..=b);
            }
            None => out.push(part.parse().with_context(bad)?),
        }
    }
    if out.is_empty() {
        bail!(bad());
    }
    Ok(out)
}

/// Runs `facecal experiment`.
pub fn run(a: ExperimentArgs) -> anyhow::Result<()> {
    let seeds = parse_seeds(&a.seeds)?;
    if let Some(x) = a
        .noise
        .iter()
        .find(|x| !(x.is_finite() && **x >= 0.0 && **x <= 1.0))
    {
        bail!("--noise {x}: expected levels in [0, 1] (a standard deviation relative to a 15 cm face)");
    }
    if a.noise.is_empty() {
        bail!("--noise: expected at least one level");
    }
    if a.iterations == Some(0) {
        bail!("--iterations 0: expected at least one iteration (or --no-finetune)");
    }
    let mut plan = crate::io::OutputPlan::new()
        .input_opt("--ict-dir", a.ict_dir.as_ref())
        .output_opt("-o", a.output.as_ref())
        .report(a.report.as_ref(), &[]);
    for r in &a.rigs {
        plan = plan.input_if_file("--rigs", r);
    }
    if let Some(e) = &a.expressions {
        plan = plan.input_if_file("--expressions", e);
    }
    plan.check()?;
    let ict_dir = a
        .ict_dir
        .clone()
        .unwrap_or_else(experiment::default_ict_dir);
    let mut rigs = Vec::new();
    for name in &a.rigs {
        let r = experiment::builtin_rig(name, &ict_dir).with_context(|| {
            if name == "ict" {
                format!(
                    "rig `ict`: reading the ICT-FaceKit folder {} (set --ict-dir or FACECAL_ICT_DIR)",
                    ict_dir.display()
                )
            } else {
                format!("rig `{name}`")
            }
        })?;
        rigs.push(r);
    }
    if let Some(e) = &a.expressions {
        let set = crate::expressions::ExpressionSet::load(e)
            .with_context(|| format!("--expressions {e}"))?;
        for r in &mut rigs {
            set.resolve(r.rig.as_rig())
                .with_context(|| format!("--expressions {e} on rig `{}`", r.name))?;
            r.set = set.clone();
        }
    }
    if let Some(w) = a.l1.filter(|w| !(w.is_finite() && *w >= 0.0)) {
        bail!("--l1 {w}: expected a tracker L1 weight ≥ 0");
    }
    let o = SweepOptions {
        seeds,
        noise_levels: a.noise.clone(),
        profile: a.profile,
        mistakes: !a.no_mistakes,
        iterations: a.iterations,
        skip_finetune: a.no_finetune,
        augment: !a.no_augment,
        mask_mistakes: a.mask_mistakes,
        smooth_neutral: a.smooth_neutral,
        no_pool_neutral: a.no_pool_neutral,
        no_robust_weights: a.no_robust_weights,
        landmarks: a.landmarks,
        tracker: BoundedOptions {
            l1: a.l1.unwrap_or(BoundedOptions::default().l1),
            debias: a.debias,
            ..Default::default()
        },
        select_tracker: !a.no_select_tracker,
    };
    let bar = crate::cli::progress_bar(
        (rigs.len() * o.noise_levels.len() * o.seeds.len()) as u64,
        "{bar:30} {pos}/{len} trials  {msg}  ({elapsed}, eta {eta})",
        a.json,
    );
    let t0 = std::time::Instant::now();
    let cells = experiment::sweep(&rigs, &o, &|done, _, label| {
        bar.set_position(done as u64);
        bar.set_message(label.to_string());
    })?;
    bar.finish_and_clear();
    let rows = experiment::summarise(&cells);
    if let Some(path) = &a.output {
        let text = serde_json::to_string_pretty(&serde_json::json!({
            "summary": rows,
            "cells": cells,
        }))?;
        crate::io::atomic_write(path, |w| {
            std::io::Write::write_all(w, text.as_bytes()).map_err(|e| crate::Error::io(path, e))
        })?;
    }
    crate::cli::add_report(a.report.as_deref(), |r| {
        crate::report::sections::experiment(r, &rows, &cells)
    })?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(());
    }
    print_summary(&rows);
    println!(
        "\n{} trials in {:.1} s{}",
        cells.len(),
        t0.elapsed().as_secs_f64(),
        a.output.as_ref().map_or(String::new(), |p| format!(
            "; every cell in {}",
            p.display()
        ))
    );
    Ok(())
}

fn print_summary(rows: &[SummaryRow]) {
    println!(
        "control MAE (mean over seeds and the {} takes), per-seed ratios to the fitted rig, and the share of the \
         calibrated → oracle gap fine-tuning closes:",
        experiment::TAKES.join(" + ")
    );
    print!("{:<8} {:>6} {:>5}", "rig", "noise", "seeds");
    for r in RIGS {
        print!(" {r:>10}");
    }
    println!(
        " {:>8} {:>8} {:>8} {:>9} {:>6} {:>8} {:>7} {:>7} {:>6}",
        "cal/fit", "ft/fit", "orc/fit", "shape c/f", "cal<f", "worst c/f", "gap", "ft≤cal", "σ̂/σ"
    );
    for row in rows {
        print!("{:<8} {:>6} {:>5}", row.rig, row.noise_level, row.seeds);
        for r in RIGS {
            match lookup(&row.control_mae, r) {
                Some(v) => print!(" {v:>10.4}"),
                None => print!(" {:>10}", "–"),
            }
        }
        let f = |v: Option<f64>| v.map_or("–".to_string(), |x| format!("{x:.3}"));
        let every = row
            .beats_fitted_every_take
            .iter()
            .find(|(r, _)| r == "calibrated")
            .map_or(0, |x| x.1);
        let (no_worse, pairs) = row.finetune_no_worse;
        println!(
            " {:>8} {:>8} {:>8} {:>9} {:>6} {:>9} {:>7} {:>7} {:>6}",
            f(lookup(&row.mae_ratio_to_fitted, "calibrated")),
            f(lookup(&row.mae_ratio_to_fitted, "fine-tuned")),
            f(lookup(&row.mae_ratio_to_fitted, "oracle")),
            f(lookup(&row.shape_ratio_to_fitted, "calibrated")),
            format!("{every}/{}", row.seeds),
            f(row
                .worst_take_ratio
                .is_finite()
                .then_some(row.worst_take_ratio)),
            if row.gap_closed.is_finite() {
                format!("{:.0}%", 100.0 * row.gap_closed)
            } else {
                "–".into()
            },
            if pairs > 0 {
                format!("{no_worse}/{pairs}")
            } else {
                "–".into()
            },
            if row.noise_estimate_ratio.is_finite() {
                format!("{:.2}", row.noise_estimate_ratio)
            } else {
                "–".into()
            }
        );
    }
    println!(
        "cal<f: seeds on which the calibrated rig beats the fitted rig on every take; worst c/f: the largest \
         calibrated/fitted ratio of any seed and take; gap: the share of the calibrated → oracle gap of the \
         mean MAE that fine-tuning closes; ft≤cal: seeds × takes on which fine-tuning did not make the error worse"
    );
}
