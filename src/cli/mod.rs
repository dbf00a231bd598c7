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
    /// Log level (RUST_LOG, when set, refines it per module).
    #[arg(long, global = true, default_value = "warn",
          value_parser = clap::builder::PossibleValuesParser::new(["off", "error", "warn", "info", "debug", "trace"]))]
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

/// The tracker of a command that tracks with the rig file `path`: `--tracker` when given, else
/// the one the file records (`extra.tracker`: `calibrate`, `finetune`), else
/// `bounded`; its spec and the tracker. A bad recorded spec is an error naming the file.
pub fn rig_tracker(
    given: Option<&str>,
    path: &std::path::Path,
    meta: &crate::io::RigMeta,
) -> anyhow::Result<(String, Box<dyn crate::tracker::Tracker>)> {
    use anyhow::Context;
    if let Some(g) = given {
        return Ok((g.to_string(), crate::tracker::tracker_from_spec(g)?));
    }
    let Some(recorded) = meta.extra.get("tracker") else {
        return Ok((
            "bounded".into(),
            crate::tracker::tracker_from_spec("bounded")?,
        ));
    };
    let spec = recorded.as_str().with_context(|| {
        format!(
            "{}: metadata field extra.tracker is {recorded}; expected a tracker spec string",
            path.display()
        )
    })?;
    let tracker = crate::tracker::tracker_from_spec(spec).with_context(|| {
        format!(
            "{}: the tracker the rig file records (extra.tracker); give --tracker to override it",
            path.display()
        )
    })?;
    Ok((spec.to_string(), tracker))
}

/// Sets every key of the JSON object `add` in the object `extra` (a rig file's free-form
/// metadata), keeping the others (e.g. an import record that exports need).
pub fn merge_extra(extra: &mut serde_json::Value, add: &serde_json::Value) {
    if !extra.is_object() {
        *extra = serde_json::Value::Object(Default::default());
    }
    if let (Some(e), Some(a)) = (extra.as_object_mut(), add.as_object()) {
        for (k, v) in a {
            e.insert(k.clone(), v.clone());
        }
    }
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

/// Options from a TOML config file (`--config FILE`) laid over the rig framework's preset:
/// every key of the file replaces the preset's value (tables merge key by key), every key it
/// leaves out keeps the preset's value — a partial config for a joint rig keeps the joint
/// rig's learning rate. Unknown keys and wrong types are errors naming the file and line.
pub(crate) fn config_over<T>(preset: &T, path: &std::path::Path) -> anyhow::Result<T>
where
    T: serde::Serialize + serde::de::DeserializeOwned,
{
    let text = crate::files::read_to_string(path)?;
    let line_of = |offset: usize| text[..offset.min(text.len())].matches('\n').count() + 1;
    let user: toml::Table = text.parse().map_err(|e: toml::de::Error| {
        let at = e
            .span()
            .map_or(String::new(), |s| format!(":{}", line_of(s.start)));
        anyhow::anyhow!("{}{at}: {}", path.display(), e.message().trim())
    })?;
    let mut base = toml::Table::try_from(preset)
        .map_err(|e| anyhow::anyhow!("the preset options are not TOML: {e}"))?;
    fn merge(base: &mut toml::Table, over: toml::Table) {
        for (k, v) in over {
            match (base.get_mut(&k), v) {
                (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
                (_, v) => {
                    base.insert(k, v);
                }
            }
        }
    }
    merge(&mut base, user);
    // Parsed from text so that an error has a position: the merged line names the key,
    // which is then found in the file.
    let merged = toml::to_string(&base)
        .map_err(|e| anyhow::anyhow!("the merged options are not TOML: {e}"))?;
    toml::from_str(&merged).map_err(|e: toml::de::Error| {
        let msg = e.message().trim().to_string();
        let key = e
            .span()
            .and_then(|s| merged[..s.start.min(merged.len())].lines().last())
            .and_then(|l| l.split('=').next())
            .map(|k| k.trim().to_string())
            .filter(|k| !k.is_empty() && !k.starts_with('['))
            .or_else(|| msg.split('`').nth(1).map(str::to_string))
            .unwrap_or_default();
        let mut offset = 0;
        let mut at = String::new();
        for l in text.split_inclusive('\n') {
            let t = l.trim_start();
            if !key.is_empty()
                && t.starts_with(&key)
                && t[key.len()..].trim_start().starts_with('=')
            {
                at = format!(":{}", line_of(offset));
                break;
            }
            offset += l.len();
        }
        anyhow::anyhow!("{}{at}: {msg}", path.display())
    })
}

/// The optional expressions of the set that the rig cannot make (`optional = true`).
pub fn print_left_out(set: &crate::expressions::ResolvedSet) {
    if !set.skipped.is_empty() {
        println!(
            "left out of `{}` ({} optional expressions; the rig lacks a control of each): {}",
            set.name,
            set.skipped.len(),
            set.skipped.join(", ")
        );
    }
}

/// What an error of a landmark view names: the rig and the camera file (or the camera the
/// rig file records).
pub(crate) fn view_context(rig: &std::path::Path, camera: Option<&std::path::Path>) -> String {
    match camera {
        Some(c) => format!(
            "the landmarks of {} seen through {}",
            rig.display(),
            c.display()
        ),
        None => format!(
            "the landmarks of {} (the view its file records, if any)",
            rig.display()
        ),
    }
}

/// The landmarks and camera a tracking command uses: `--landmarks FILE` (a set for this rig)
/// or `--landmarks default` (the set the rig file records, e.g. ICT-FaceKit's 68), with
/// `--camera FILE`; without `--landmarks`, the view the rig's θ_T was fine-tuned for (if any,
/// its camera unless `--camera` replaces it). None: the frames are meshes.
pub(crate) fn landmark_view(
    landmarks: Option<&str>,
    camera: Option<&std::path::Path>,
    rig_path: &std::path::Path,
    file: &crate::io::RigFile,
) -> anyhow::Result<Option<(crate::rig::LandmarkSet, Option<crate::rig::Camera>)>> {
    use crate::io::landmarks as lm;
    use crate::rig::RigExt;
    let rig = file.rig.as_rig();
    let cam = camera.map(lm::read_camera).transpose()?;
    let set = match landmarks {
        Some("default") => Some(lm::default_set(&file.meta, rig_path)?.ok_or_else(|| {
            anyhow::anyhow!(
                "--landmarks default: the rig {} records no landmark set (`rig import` of an ICT-FaceKit folder records its 68); give --landmarks FILE",
                rig_path.display()
            )
        })?),
        Some(p) => {
            let tris = rig.topology().map(|t| t.triangles());
            Some(lm::read_landmark_set(
                std::path::Path::new(p),
                rig.n_points(),
                tris.as_deref(),
            )?)
        }
        None => None,
    };
    if let Some(s) = set {
        return Ok(Some((s, cam)));
    }
    match lm::tracking_view(&file.meta, rig_path)? {
        Some((s, c)) => Ok(Some((s, cam.or(c)))),
        None if cam.is_some() => anyhow::bail!(
            "--camera needs landmarks: give --landmarks FILE (or `default`) with 2D landmark frames"
        ),
        None => Ok(None),
    }
}

#[cfg(test)]
mod tests {
    use super::config_over;
    use crate::calibrate::CalibrateOptions;
    use crate::finetune::FinetuneOptions;
    use crate::rig::Framework;

    fn write(text: &str) -> tempfile::NamedTempFile {
        let f = tempfile::NamedTempFile::new().unwrap();
        std::fs::write(f.path(), text).unwrap();
        f
    }

    #[test]
    fn a_partial_config_keeps_the_framework_preset() {
        let f = write("[stage1]\ngamma1 = 5000.0\n\n[stage4]\niters = 3\n");
        let o = config_over(&FinetuneOptions::for_framework(Framework::Joint), f.path()).unwrap();
        let joint = FinetuneOptions::for_framework(Framework::Joint);
        assert_eq!(o.lr, joint.lr);
        assert_eq!(o.stage1.gamma1, 5000.0);
        assert_eq!(o.stage1.gamma_eps, joint.stage1.gamma_eps);
        assert_eq!(o.stage1.iters, joint.stage1.iters);
        assert_eq!(o.stage4.iters, 3);
        assert_eq!(o.stage4.gamma_eps, joint.stage4.gamma_eps);
        assert_ne!(o.lr, FinetuneOptions::default().lr);
    }

    #[test]
    fn a_partial_calibration_config_keeps_the_pca_preset() {
        let f = write("[prior]\nmagnitude_weight = 1e-4\n");
        let o = config_over(&CalibrateOptions::for_framework(Framework::Pca), f.path()).unwrap();
        let pca = CalibrateOptions::for_framework(Framework::Pca);
        assert_eq!(o.prior.magnitude_weight, 1e-4);
        assert_eq!(
            (o.reg_weight, o.data_weight),
            (pca.reg_weight, pca.data_weight)
        );
        assert_eq!(o.prior.magnitude_floor, pca.prior.magnitude_floor);
        assert_ne!(o.data_weight, CalibrateOptions::default().data_weight);
        let f = write("lr = 0.5\n");
        let o = config_over(&FinetuneOptions::for_framework(Framework::Pca), f.path()).unwrap();
        let pca = FinetuneOptions::for_framework(Framework::Pca);
        assert_eq!(o.lr, 0.5);
        assert_eq!(o.stage1.gamma_eps, pca.stage1.gamma_eps);
        assert_eq!(o.stage4.iters, pca.stage4.iters);
    }

    #[test]
    fn config_errors_name_the_file_and_line() {
        let f = write("lr = 0.5\n\n[stage1]\ngama1 = 3.0\n");
        let e = config_over(&FinetuneOptions::for_framework(Framework::Joint), f.path())
            .unwrap_err()
            .to_string();
        assert!(e.contains(&format!("{}:4", f.path().display())), "{e}");
        assert!(e.contains("gama1"), "{e}");
        let f = write("lr = -0.1\n");
        let o = config_over(&FinetuneOptions::default(), f.path()).unwrap();
        let e = o.validate().unwrap_err().to_string();
        assert!(e.contains("`lr`") && e.contains("-0.1"), "{e}");
        let f = write("lr = \"fast\"\n");
        let e = config_over(&FinetuneOptions::default(), f.path())
            .unwrap_err()
            .to_string();
        assert!(e.contains(":1"), "{e}");
    }
}
