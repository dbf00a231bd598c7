//! `facecal finetune`: semantic fine-tuning of the tracking rig (Eq. 35, four stages).

use crate::calibrate::{align_all, static_points};
use crate::finetune::{finetune_with, Checkpoint, CheckpointInfo, FinetuneOptions, RunControl};
use crate::io::{self, RigFile};
use crate::rig::RigExt;
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;

/// Arguments of `facecal finetune`.
#[derive(Args, Debug)]
pub struct FinetuneArgs {
    /// The (calibrated) animation rig θ_R; fine-tuning starts from θ_T = θ_R.
    #[arg(long)]
    pub rig: PathBuf,
    /// Simon-Says captures (folder of `<expression>.obj`/`.npy`, or an `.npz`).
    #[arg(long)]
    pub captures: PathBuf,
    /// Expression set (built-in name or TOML file). Default: the rig's own, or the next set
    /// the rig can make whose captures are all in --captures (as `calibrate`).
    #[arg(long)]
    pub expressions: Option<String>,
    /// Output tracking rig (the same rig with θ_T stored as its tracking parameters).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Fine-tune for a landmark tracker: the tracker sees the captures as these landmarks (a
    /// landmark set JSON, or `default`: the set the rig file records), through `--camera` for
    /// 2D. The set and camera are stored with θ_T, and `track` uses them by default.
    #[arg(long)]
    pub landmarks: Option<String>,
    /// The camera of a 2D landmark tracker (JSON `{"K", "R", "t", "dist"}`, OpenCV's
    /// convention, in the rig's frame).
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// Tracker: bounded (exact ∂v̂/∂θ; `bounded?l1=W&debias=1`: L1 weight W, debiased), lbfgs (exact-inverse assumption), external:CMD. Default: the tracker the rig file records (`calibrate` chooses one on the captures), else bounded. The output records it, and `track` uses it.
    #[arg(long)]
    pub tracker: Option<String>,
    /// Stages to run, comma separated, in increasing order (default: `stages` of --config,
    /// else 1,2,3,4).
    #[arg(long, value_delimiter = ',')]
    pub stages: Option<Vec<u8>>,
    /// Overrides every stage's iteration count.
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Source of ∂v̂/∂θ: exact, exact-inverse or broyden (default: exact for the bounded
    /// tracker, Broyden for black boxes, the exact-inverse assumption for lbfgs);
    /// broyden-random-K updates along K random directions instead of the steepest descent.
    #[arg(long)]
    pub dvhat: Option<String>,
    /// TOML file of fine-tuning options (any field of `FinetuneOptions`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Report folder: per-stage charts and index.html (shared with other commands).
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
    /// The rig's length unit (`m`, `cm` or `mm`), overriding the unit its file records:
    /// every length-dependent default scales with it (docs/formats.md, "Units").
    #[arg(long)]
    pub units: Option<String>,
    /// Continue an interrupted run from `<output>.checkpoint`: its completed stages are
    /// skipped, the current stage starts from its θ_T.
    #[arg(long)]
    pub resume: bool,
}

impl FinetuneArgs {
    /// The tracker spec (`--tracker`, resolved against the rig file in `run`).
    fn tracker(&self) -> &str {
        self.tracker.as_deref().unwrap_or("bounded")
    }
}

/// Least time between two checkpoints inside a stage (stage ends and Ctrl-C always write).
const CHECKPOINT_EVERY: std::time::Duration = std::time::Duration::from_secs(30);

/// `<output>.checkpoint`: where `finetune` keeps the best θ_T so far (after every stage and on
/// Ctrl-C), as a tracking rig file with the progress in `extra.checkpoint`.
pub fn checkpoint_path(output: &std::path::Path) -> PathBuf {
    let mut s = output.as_os_str().to_owned();
    s.push(".checkpoint");
    PathBuf::from(s)
}

/// Runs `facecal finetune`.
pub fn run(mut a: FinetuneArgs) -> anyhow::Result<()> {
    let ck_path = checkpoint_path(&a.output);
    let plan = io::OutputPlan::new()
        .input("--rig", &a.rig)
        .input("--captures", &a.captures);
    super::calibrate::set_inputs(plan, a.expressions.as_deref())
        .input_opt("--config", a.config.as_ref())
        .input_opt("--camera", a.camera.as_ref())
        .input_opt(
            "--landmarks",
            a.landmarks.as_ref().filter(|l| *l != "default"),
        )
        .output_as("-o", &a.output, &["rig"])
        .output("the checkpoint", &ck_path)
        .report(a.report.as_ref(), &[])
        .check()?;
    // Two runs onto one output would share one checkpoint: the second waits for nothing and
    // is refused.
    let _lock = io::OutputLock::acquire(&a.output)?;
    if ck_path.exists() && !a.resume {
        eprintln!(
            "note: {} holds the checkpoint of an earlier, unfinished run; this run starts afresh and replaces it (use --resume to continue that run instead)",
            ck_path.display()
        );
    }
    let mut file = RigFile::load(&a.rig)?;
    if let Some(u) = &a.units {
        file.set_units("--units", u)?;
    }
    let rig = file.rig.as_rig();
    super::warn_rig_issues(&a.rig, rig, rig.params());
    let opts = options(&a, rig.framework())?;
    let (set_file, set_name) =
        super::calibrate::expression_set(a.expressions.as_deref(), rig, &a.captures)?;
    let set = set_file.resolve(rig)?;
    let theta_r = rig.params().to_vec();
    if file.theta_tracking.is_some() {
        eprintln!(
            "note: {} already holds a fine-tuned tracking rig θ_T; this run starts again from its animation rig θ_R and writes a new θ_T to {} (the old one is not used)",
            a.rig.display(),
            a.output.display()
        );
    }
    let rest = rig.rest(&theta_r);
    let caps = super::calibrate::read_captures(&a.captures, &set, &rest, rig.control_names())?;
    let fixed = static_points(&set, rig.n_points());
    let aligned = align_all(&caps, &rest, fixed.as_deref());
    let (spec, tracker) = super::rig_tracker(a.tracker.as_deref(), &a.rig, &file.meta)?;
    a.tracker = Some(spec);
    let view =
        match super::landmark_view(a.landmarks.as_deref(), a.camera.as_deref(), &a.rig, &file)? {
            Some((set, cam)) => Some(
                crate::rig::LandmarkRig::new(rig, &theta_r, set, cam)
                    .with_context(|| super::view_context(&a.rig, a.camera.as_deref()))?,
            ),
            None => None,
        };
    let mut extra = serde_json::json!({
        "animation_rig": a.rig,
        "tracker": a.tracker(),
        "expressions": set_name,
        "settings": serde_json::to_value(&opts)?,
        "fingerprint": {
            "captures": fingerprint(caps.iter().flatten().flat_map(|x| x.to_le_bytes())),
            "expressions": fingerprint(set_file.text().bytes()),
        },
    });
    if view.is_some() && a.tracker().starts_with("external") {
        anyhow::bail!(
            "--tracker {}: external trackers receive meshes only; fine-tune a landmark tracker with the built-in `bounded` or `lbfgs` tracker",
            a.tracker()
        );
    }
    if let Some(v) = &view {
        extra[io::landmarks::VIEW_KEY] = io::landmarks::view_record(v.set(), v.camera());
    }
    let resume = if a.resume {
        Some(load_checkpoint(
            &ck_path,
            &file,
            a.tracker(),
            &extra["fingerprint"],
            &extra["settings"],
        )?)
    } else {
        None
    };
    let cancel = cancel_flag()?;
    let writer = CheckpointWriter {
        file: &file,
        extra: &extra,
        path: &ck_path,
        last_write: std::cell::Cell::new(None),
        written: std::cell::Cell::new(false),
    };
    let write_checkpoint = |c: &Checkpoint| writer.write(c);
    let bar = super::progress::steps("fine-tuning", a.json);
    // Steps out of the stages' budgets, and the time left at the pace so far (an upper
    // bound: a stage may stop early).
    let budget = |stage: u8| match stage {
        1 => opts.stage1.iters,
        4 => opts.stage4.iters,
        _ => opts.stage23.iters,
    };
    let total: usize = opts.stages.iter().map(|&s| budget(s)).sum();
    let (started, done) = (std::time::Instant::now(), std::cell::Cell::new(0usize));
    let on_step = |p: &crate::finetune::Progress| {
        if p.iteration > 0 {
            done.set(done.get() + 1);
        }
        let k = opts
            .stages
            .iter()
            .position(|&s| s == p.stage)
            .map_or(0, |i| i + 1);
        let left = total.saturating_sub(done.get());
        let eta = if done.get() > 0 && left > 0 {
            let secs = started.elapsed().as_secs_f64() / done.get() as f64 * left as f64;
            format!(" · at most {} left", progress_time(secs))
        } else {
            String::new()
        };
        bar.set_message(format!(
            "fine-tuning: stage {} ({k} of {}) · step {}/{} · loss {:.4e}{eta}",
            p.stage,
            opts.stages.len(),
            p.iteration,
            budget(p.stage),
            p.loss
        ));
    };
    // What the stages can gain, said before they spend their time.
    let on_headroom = |h: &crate::finetune::Headroom| {
        if !a.json {
            bar.suspend(|| eprintln!("fine-tuning: {}", h.describe()));
        }
    };
    let ctl = RunControl {
        cancel: Some(&cancel),
        checkpoint: Some(&write_checkpoint),
        progress: Some(&on_step),
        headroom: Some(&on_headroom),
        resume,
        view: view.as_ref(),
    };
    let t0 = std::time::Instant::now();
    let (theta_t, report) =
        match finetune_with(rig, &theta_r, tracker.as_ref(), &set, &aligned, &opts, &ctl) {
            Ok(x) => x,
            Err(e) => {
                bar.finish_and_clear();
                if writer.written.get() {
                    eprintln!(
                        "the best θ_T so far is in {}; rerun with --resume to continue",
                        ck_path.display()
                    );
                }
                return Err(e.into());
            }
        };
    let secs = t0.elapsed().as_secs_f64();
    bar.finish_and_clear();
    if let Some(info) = &report.interrupted {
        eprintln!(
            "interrupted in stage {} after {} steps: the best θ_T so far is in {}; rerun with --resume to continue",
            info.stage.unwrap_or(0),
            info.iteration,
            ck_path.display()
        );
        return Err(super::Interrupted.into());
    }
    file.theta_tracking = Some(theta_t);
    super::merge_extra(&mut file.meta.extra, &extra);
    file.save(&a.output)?;
    // The finished rig supersedes the checkpoint.
    if ck_path.exists() {
        std::fs::remove_file(&ck_path)
            .with_context(|| format!("{}: cannot remove the checkpoint", ck_path.display()))?;
    }
    super::add_report(a.report.as_deref(), |_| {
        Ok(crate::report::sections::finetune(&report, secs))
    })?;
    print_report(&a, &report, secs)
}

/// Writes the checkpoints of a run: the rig with the checkpoint's θ_T as its tracking
/// parameters and the run's settings and progress in its metadata.
struct CheckpointWriter<'f> {
    file: &'f RigFile,
    extra: &'f serde_json::Value,
    path: &'f std::path::Path,
    last_write: std::cell::Cell<Option<std::time::Instant>>,
    /// True once a checkpoint was written.
    written: std::cell::Cell<bool>,
}

impl CheckpointWriter<'_> {
    /// Within stage 4 a checkpoint comes after every spurious control's sub-stage; writing a
    /// full rig file each time would cost seconds over a run, so those are written at most
    /// every CHECKPOINT_EVERY. Stage ends and interruptions are always written.
    fn write(&self, c: &Checkpoint) -> crate::Result<()> {
        let routine = c.info.stage.is_some() && !c.info.interrupted;
        if routine && (self.last_write.get()).is_some_and(|t| t.elapsed() < CHECKPOINT_EVERY) {
            return Ok(());
        }
        self.last_write.set(Some(std::time::Instant::now()));
        let mut ck = self.file.clone();
        ck.theta_tracking = Some(c.theta_t.clone());
        let mut x = self.extra.clone();
        x["checkpoint"] = serde_json::to_value(&c.info).unwrap_or_default();
        super::merge_extra(&mut ck.meta.extra, &x);
        ck.save(self.path)?;
        self.written.set(true);
        super::progress::eprint_line(&format!(
            "checkpoint written: {} (stages done {:?}{})",
            self.path.display(),
            c.info.completed_stages,
            c.info
                .stage
                .map(|s| format!(", stage {s} at step {}", c.info.iteration))
                .unwrap_or_default()
        ));
        Ok(())
    }
}

/// A duration for a progress message: `42 s`, `3 min 05 s`, `1 h 02 min`.
fn progress_time(secs: f64) -> String {
    let s = secs.max(0.0).round() as u64;
    match s {
        0..=59 => format!("{s} s"),
        60..=3599 => format!("{} min {:02} s", s / 60, s % 60),
        _ => format!("{} h {:02} min", s / 3600, (s % 3600) / 60),
    }
}

/// The fine-tuning options of a run: the framework's defaults, then `--config`, `--stages`,
/// `--dvhat` and `--iterations`.
fn options(a: &FinetuneArgs, framework: crate::rig::Framework) -> anyhow::Result<FinetuneOptions> {
    let mut opts = FinetuneOptions::for_framework(framework);
    if let Some(cfg) = &a.config {
        opts = super::config_over(&opts, cfg)?;
    }
    if let Some(st) = &a.stages {
        opts.stages = st.clone();
    }
    if let Some(d) = &a.dvhat {
        match d.parse::<crate::implicit::Dvhat>() {
            Ok(v) => opts.dvhat = Some(v),
            Err(_) => {
                anyhow::bail!("--dvhat: `{d}` is not one of exact, exact-inverse, broyden")
            }
        }
    }
    if let Some(n) = a.iterations {
        opts = opts.with_iterations(n);
    }
    opts.validate()?;
    Ok(opts)
}

/// Ctrl-C / SIGTERM only raise the flag; the optimiser's observer stops at the next step.
/// A second one, while the flag is already up, ends the process at once (status 130).
fn cancel_flag() -> anyhow::Result<std::sync::Arc<std::sync::atomic::AtomicBool>> {
    let cancel = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register_conditional_shutdown(sig, 130, cancel.clone())
            .and_then(|_| signal_hook::flag::register(sig, cancel.clone()))
            .with_context(|| format!("cannot install the handler of signal {sig}"))?;
    }
    Ok(cancel)
}

/// Prints the report of a finished run (`--json` or the text summary).
fn print_report(
    a: &FinetuneArgs,
    report: &crate::finetune::FinetuneReport,
    secs: f64,
) -> anyhow::Result<()> {
    if a.json {
        let mut j = serde_json::to_value(report)?;
        j["seconds"] = serde_json::json!(secs);
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        println!(
            "fine-tuned the tracking rig in {secs:.1} s with `{}`",
            a.tracker()
        );
        if !report.held_out.is_empty() {
            println!(
                "the stages are judged on frames of {} captures kept out of their training: {}",
                report.held_out.len(),
                report.held_out.join(", ")
            );
        }
        if let Some(h) = &report.headroom {
            println!("before the stages: {}", h.describe());
        }
        for s in &report.stages {
            println!("stage {}: Simon-Says control error {}", s.stage, s.change());
            if !s.left_out.is_empty() {
                println!(
                    "  left out of some steps (the tracker failed on them twice): {}",
                    s.left_out.join(", ")
                );
            }
        }
        println!(
            "wrote {} (θ_T stored as its tracking parameters)",
            a.output.display()
        );
    }
    Ok(())
}

/// A 64-bit FNV-1a hash of `bytes` (hex), stable across runs and platforms: the fingerprint
/// of the captures and the expression set a checkpoint was written for.
fn fingerprint(bytes: impl IntoIterator<Item = u8>) -> String {
    let h = bytes.into_iter().fold(0xcbf29ce484222325u64, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x100000001b3)
    });
    format!("{h:016x}")
}

/// The leaves of a JSON value by dotted path (`stage23.gamma1`), in key order.
fn leaves(v: &serde_json::Value, prefix: &str, out: &mut Vec<(String, serde_json::Value)>) {
    match v {
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                leaves(x, &key, out);
            }
        }
        other => out.push((prefix.to_string(), other.clone())),
    }
}

/// The fine-tuning options that differ between a checkpoint's `settings` and this run's,
/// as "field (checkpoint X, this run Y)". Step budgets (`*.iters`, `--iterations`) may differ:
/// they say how long the rest of the run goes on, not what it optimises.
fn settings_differences(stored: &serde_json::Value, now: &serde_json::Value) -> Vec<String> {
    let (mut a, mut b) = (Vec::new(), Vec::new());
    leaves(stored, "", &mut a);
    leaves(now, "", &mut b);
    let a: std::collections::BTreeMap<_, _> = a.into_iter().collect();
    let b: std::collections::BTreeMap<_, _> = b.into_iter().collect();
    let null = serde_json::Value::Null;
    a.keys()
        .chain(b.keys())
        .collect::<std::collections::BTreeSet<_>>()
        .into_iter()
        .filter(|k| !k.ends_with(".iters"))
        .filter_map(|k| {
            let (x, y) = (a.get(k).unwrap_or(&null), b.get(k).unwrap_or(&null));
            (x != y).then(|| format!("{k} (checkpoint {x}, this run {y})"))
        })
        .collect()
}

/// Loads `<output>.checkpoint` for `--resume`, checking it belongs to this animation rig,
/// tracker, captures, expression set (their `fingerprint`s in `extra`) and fine-tuning
/// options (`extra.settings`, but for step budgets: [`settings_differences`]).
fn load_checkpoint(
    path: &std::path::Path,
    file: &RigFile,
    tracker: &str,
    fingerprint: &serde_json::Value,
    settings: &serde_json::Value,
) -> anyhow::Result<Checkpoint> {
    if !path.is_file() {
        anyhow::bail!(
            "--resume: no checkpoint {} (it is written after each stage and on Ctrl-C)",
            path.display()
        );
    }
    let ck = RigFile::load(path)?;
    let rig = file.rig.as_rig();
    if ck.rig.framework() != file.rig.framework()
        || ck.rig.as_rig().n_params() != rig.n_params()
        || ck.rig.as_rig().params() != rig.params()
    {
        anyhow::bail!(
            "{}: the checkpoint was written for another animation rig (θ_R differs from --rig)",
            path.display()
        );
    }
    let extra = &ck.meta.extra;
    if let Some(t) = extra.get("tracker").and_then(|t| t.as_str()) {
        if t != tracker {
            anyhow::bail!(
                "{}: the checkpoint was written with --tracker {t}, this run uses {tracker}",
                path.display()
            );
        }
    }
    for (key, what) in [
        ("captures", "other captures (--captures)"),
        ("expressions", "another expression set (--expressions)"),
    ] {
        let stored = &extra["fingerprint"][key];
        if !stored.is_null() && *stored != fingerprint[key] {
            anyhow::bail!(
                "{}: the checkpoint was written for {what}; resume with the run's own inputs or start afresh without --resume",
                path.display()
            );
        }
    }
    if let Some(stored) = extra.get("settings").filter(|s| !s.is_null()) {
        let diff = settings_differences(stored, settings);
        if !diff.is_empty() {
            anyhow::bail!(
                "{}: the checkpoint was written with other fine-tuning options (--config, --stages, --dvhat): {}; resume with the run's own options or start afresh without --resume",
                path.display(),
                diff.join(", ")
            );
        }
    }
    let info: CheckpointInfo =
        serde_json::from_value(extra.get("checkpoint").cloned().ok_or_else(|| {
            anyhow::anyhow!("{}: field `extra.checkpoint` missing", path.display())
        })?)
        .map_err(|e| anyhow::anyhow!("{}: field `extra.checkpoint`: {e}", path.display()))?;
    let theta_t = ck.theta_tracking.ok_or_else(|| {
        anyhow::anyhow!(
            "{}: the checkpoint holds no θ_T (theta_tracking)",
            path.display()
        )
    })?;
    Ok(Checkpoint { theta_t, info })
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    fn args(extra: &[&str]) -> FinetuneArgs {
        let mut argv = vec![
            "facecal",
            "finetune",
            "--rig",
            "r.rig",
            "--captures",
            "c",
            "-o",
            "o.rig",
        ];
        argv.extend(extra);
        match crate::cli::Cli::try_parse_from(argv).unwrap().command {
            crate::cli::Command::Finetune(a) => a,
            _ => unreachable!("parsed as finetune"),
        }
    }

    /// `stages` of --config is kept unless --stages is given (it was overwritten by the flag's
    /// default); bad stage lists are refused.
    #[test]
    fn config_stages_hold_unless_the_flag_is_given() {
        let d = tempfile::tempdir().unwrap();
        let cfg = d.path().join("ft.toml");
        std::fs::write(&cfg, "stages = [2]\n").unwrap();
        let c = cfg.to_str().unwrap();
        let fw = crate::rig::Framework::Blendshape;
        assert_eq!(options(&args(&["--config", c]), fw).unwrap().stages, [2]);
        let both = args(&["--config", c, "--stages", "3,4"]);
        assert_eq!(options(&both, fw).unwrap().stages, [3, 4]);
        assert_eq!(options(&args(&[]), fw).unwrap().stages, [1, 2, 3, 4]);
        for (bad, says) in [
            ("4,1", "comes after"),
            ("1,1", "repeats"),
            ("5", "1, 2, 3, 4"),
        ] {
            let e = options(&args(&["--stages", bad]), fw)
                .unwrap_err()
                .to_string();
            assert!(e.contains(says), "{bad}: {e}");
        }
        assert!(crate::cli::Cli::try_parse_from(["facecal", "--log", "loud", "demo"]).is_err());
        assert_eq!(progress_time(41.6), "42 s");
        assert_eq!(progress_time(185.0), "3 min 05 s");
        assert_eq!(progress_time(3720.0), "1 h 02 min");
    }
}
