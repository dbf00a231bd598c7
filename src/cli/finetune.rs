//! `facecal finetune`: semantic fine-tuning of the tracking rig (Eq. 35, four stages).

use crate::calibrate::{align_capture, static_points};
use crate::expressions::ExpressionSet;
use crate::finetune::{finetune, FinetuneOptions};
use crate::io::{self, RigFile};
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
    /// Expression set (built-in name or TOML file).
    #[arg(long, default_value = "arkit")]
    pub expressions: String,
    /// Output tracking rig (the same rig with θ_T stored as its tracking parameters).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Tracker: bounded (default, exact ∂v̂/∂θ), lbfgs (exact-inverse assumption), external:CMD.
    #[arg(long, default_value = "bounded")]
    pub tracker: String,
    /// Stages to run, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2,3,4")]
    pub stages: Vec<u8>,
    /// Overrides every stage's iteration count.
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Source of ∂v̂/∂θ: exact, exact-inverse or broyden (default: exact for the bounded
    /// tracker, Broyden for black boxes, the exact-inverse assumption for lbfgs).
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
}

/// Runs `facecal finetune`.
pub fn run(a: FinetuneArgs) -> anyhow::Result<()> {
    io::refuse_overwrite_input(&a.output, &[&a.rig, &a.captures])?;
    let mut file = RigFile::load(&a.rig)?;
    let rig = file.rig.as_rig();
    super::warn_rig_issues(&a.rig, rig, rig.params());
    let mut opts = FinetuneOptions::for_framework(rig.framework());
    if let Some(cfg) = &a.config {
        let text = std::fs::read_to_string(cfg)
            .with_context(|| format!("{}: cannot read", cfg.display()))?;
        opts = toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}: {}", cfg.display(), e.message()))?;
    }
    opts.stages = a.stages.clone();
    if let Some(d) = &a.dvhat {
        opts.dvhat = Some(match d.as_str() {
            "exact" => crate::finetune::DvhatMode::Exact,
            "exact-inverse" => crate::finetune::DvhatMode::ExactInverse,
            "broyden" => crate::finetune::DvhatMode::Broyden,
            other => {
                anyhow::bail!("--dvhat: `{other}` is not one of exact, exact-inverse, broyden")
            }
        });
    }
    if let Some(n) = a.iterations {
        opts = opts.with_iterations(n);
    }
    let set = ExpressionSet::load(&a.expressions)?.resolve(rig)?;
    let caps = super::calibrate::read_captures(&a.captures, &set, rig.n_points())?;
    let theta_r = rig.params().to_vec();
    let rest = rig.rest(&theta_r);
    let fixed = static_points(&set, rig.n_points());
    let aligned: Vec<Vec<f64>> = caps
        .iter()
        .map(|c| align_capture(c, &rest, fixed.clone()).0)
        .collect();
    let tracker = crate::tracker::tracker_from_spec(&a.tracker)?;
    let t0 = std::time::Instant::now();
    let (theta_t, report) = finetune(rig, &theta_r, tracker.as_ref(), &set, &aligned, &opts)?;
    let secs = t0.elapsed().as_secs_f64();
    file.theta_tracking = Some(theta_t);
    file.meta.extra = serde_json::json!({
        "animation_rig": a.rig,
        "tracker": a.tracker,
        "expressions": a.expressions,
        "settings": serde_json::to_value(&opts)?,
    });
    file.save(&a.output)?;
    super::add_report(a.report.as_deref(), |_| {
        Ok(crate::report::sections::finetune(&report, secs))
    })?;
    if a.json {
        let mut j = serde_json::to_value(&report)?;
        j["seconds"] = serde_json::json!(secs);
        println!("{}", serde_json::to_string_pretty(&j)?);
    } else {
        println!(
            "fine-tuned the tracking rig in {secs:.1} s with `{}`",
            a.tracker
        );
        for s in &report.stages {
            println!(
                "stage {}: Simon-Says control error {:.4} → {:.4}{}",
                s.stage,
                s.before.total(),
                s.after.total(),
                if s.reverted {
                    " (no gain: kept the previous θ_T)"
                } else {
                    ""
                }
            );
        }
        println!(
            "wrote {} (θ_T stored as its tracking parameters)",
            a.output.display()
        );
    }
    Ok(())
}
