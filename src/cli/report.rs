//! `facecal report DIR`: re-renders every chart of a report folder from its section files and
//! rewrites its index.html (library: [`crate::report`]).

use clap::Args;
use std::path::PathBuf;

/// Arguments of `facecal report`.
#[derive(Args, Debug)]
pub struct ReportArgs {
    /// The report folder (written by `--report DIR` of calibrate, finetune, track, eval, demo).
    pub dir: PathBuf,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `facecal report`.
pub fn run(a: ReportArgs) -> anyhow::Result<()> {
    if !a.dir.is_dir() {
        anyhow::bail!(
            "{}: not a folder; expected a report folder written by `--report DIR`",
            a.dir.display()
        );
    }
    let r = crate::report::Report::create(&a.dir)?;
    // Nothing is written into a folder that holds no section.
    if r.sections()?.is_empty() {
        anyhow::bail!(
            "{}: holds no report section (*.section.json); run a command with `--report {}` first",
            a.dir.display(),
            a.dir.display()
        );
    }
    let (sections, charts) = r.rebuild()?;
    let index = a.dir.join("index.html");
    if a.json {
        println!(
            "{}",
            serde_json::json!({"sections": sections, "charts": charts, "index": index})
        );
    } else {
        println!(
            "{sections} sections, {charts} charts rendered; open {}",
            index.display()
        );
    }
    Ok(())
}
