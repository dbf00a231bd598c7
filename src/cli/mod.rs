//! The command-line interface: one file per command. Each parses its arguments, calls one
//! pipeline stage of the library, and prints a plain summary or `--json`.

pub mod calibrate;
pub mod demo;
pub mod eval;
pub mod experiment;
pub mod finetune;
pub mod paper;
pub mod progress;
pub mod report;
pub mod retarget;
pub mod rig;
pub mod synth;
pub mod track;

use clap::{Parser, Subcommand};

/// facecal: make facial rigs semantically right for tracking and retargeting.
#[derive(Parser, Debug)]
#[command(name = "facecal", version, about, long_about = None)]
pub struct Cli {
    /// Log level filter (error, warn, info, debug, trace); also RUST_LOG.
    #[arg(long, global = true, default_value = "warn")]
    pub log: String,
    #[command(subcommand)]
    pub command: Command,
}

/// The commands.
#[derive(Subcommand, Debug)]
pub enum Command {
    /// The whole pipeline on the embedded demo rig (the first command a new user runs).
    Demo(demo::DemoArgs),
    /// Reproductions of the paper's experiments.
    #[command(subcommand)]
    Paper(paper::PaperCommand),
    /// Simon-Says calibration of a rig to a performer's captures (Eq. 32/33).
    Calibrate(calibrate::CalibrateArgs),
    /// Track geometry frames with a (tracking) rig.
    Track(track::TrackArgs),
    /// Fine-tune the tracking rig so the tracker returns the right controls (Eq. 35).
    Finetune(finetune::FinetuneArgs),
    /// Rig files: import (OBJ folder, glTF), info, eval, export, the demo rig.
    #[command(subcommand)]
    Rig(rig::RigCommand),
    /// Synthetic data: a hidden performer's captures, ROM and speech with ground truth.
    #[command(subcommand)]
    Synth(synth::SynthCommand),
    /// Metrics of tracked controls against ground truth (Section 6.5).
    Eval(eval::EvalArgs),
    /// The quality sweep: template / fitted / calibrated / fine-tuned / true rigs on synthetic
    /// performers, over rigs × noise levels × seeds.
    Experiment(experiment::ExperimentArgs),
    /// Drive a target rig with tracked controls (glTF animation, OBJ frames, controls).
    Retarget(retarget::RetargetArgs),
    /// Re-render the charts and index.html of a report folder (`--report DIR` of the commands).
    Report(report::ReportArgs),
}

/// Prints a warning on stderr for every control of the rig in `file` (path `path`) that a
/// tracker cannot determine or tell apart ([`crate::rig::diagnose::diagnose`]).
pub fn warn_rig_issues(path: &std::path::Path, rig: &dyn crate::rig::Rig, theta: &[f64]) {
    for issue in crate::rig::diagnose::diagnose(rig, theta) {
        eprintln!("warning: {}: {}", path.display(), issue.message);
    }
}

/// The error of a command stopped by Ctrl-C / SIGTERM after saving its state; the binary
/// exits with status 130 (128 + SIGINT) on it.
#[derive(Debug)]
pub struct Interrupted;

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("interrupted")
    }
}

impl std::error::Error for Interrupted {}

/// Runs the parsed command.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Command::Demo(a) => demo::run(a),
        Command::Paper(c) => paper::run(c),
        Command::Rig(c) => rig::run(c),
        Command::Calibrate(a) => calibrate::run(a),
        Command::Track(a) => track::run(a),
        Command::Finetune(a) => finetune::run(a),
        Command::Synth(c) => synth::run(c),
        Command::Eval(a) => eval::run(a),
        Command::Experiment(a) => experiment::run(a),
        Command::Retarget(a) => retarget::run(a),
        Command::Report(a) => report::run(a),
    }
}

pub use progress::bar as progress_bar;

/// Adds a command's section to the report folder `dir` (if given) and says where it is.
pub(crate) fn add_report(
    dir: Option<&std::path::Path>,
    section: impl FnOnce(&crate::report::Report) -> crate::Result<crate::report::Section>,
) -> anyhow::Result<()> {
    if let Some(dir) = dir {
        let r = crate::report::Report::create(dir)?;
        let s = section(&r)?;
        let index = r.add(&s)?;
        eprintln!("report: {}", index.display());
    }
    Ok(())
}
