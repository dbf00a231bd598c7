//! `facecal eval`: the animation metrics of Section 6.5 for tracked controls against ground
//! truth (library: [`crate::metrics`]).

use crate::io::{self, controls::read_controls_raw, ControlTable, RigFile};
use crate::metrics::{self, Classes, EvalReport};
use crate::rig::{Rig, RigExt};
use anyhow::bail;
use clap::Args;
use std::path::{Path, PathBuf};

/// Arguments of `facecal eval`.
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Tracked controls (.csv / .json; .npy needs --rig).
    #[arg(long)]
    pub controls: PathBuf,
    /// Ground-truth controls (same frames, same control set).
    #[arg(long)]
    pub truth: PathBuf,
    /// A rig for the geometry error (with --frames); its controls must include the table's.
    #[arg(long)]
    pub rig: Option<PathBuf>,
    /// The tracked geometry (.npy (F,V,3) or an OBJ folder), one frame per control row.
    #[arg(long)]
    pub frames: Option<PathBuf>,
    /// TOML `tweakers = ["name", …]` (default: names starting with `tweak`).
    #[arg(long)]
    pub classes: Option<PathBuf>,
    /// Report folder: per-control bars, curves tracked vs truth, geometry heat map, index.html.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

fn read_table(path: &Path, rig_names: Option<&[String]>) -> anyhow::Result<ControlTable> {
    let t = read_controls_raw(path, rig_names)?;
    if t.n_frames() == 0 {
        bail!(
            "{}: holds no frame; expected one row of controls per frame",
            path.display()
        );
    }
    Ok(t)
}

/// Renames each name of `names` that `other` lacks to the one name of `other` (itself absent
/// from `names`) with the same ARKit shape and side; returns the (from, to) pairs.
fn alias_columns(names: &mut [String], other: &[String]) -> Vec<(String, String)> {
    use crate::arkit::key;
    let mut out = Vec::new();
    let snapshot = names.to_vec();
    for n in names.iter_mut() {
        let Some(k) = key(n).filter(|_| !other.contains(n)) else {
            continue;
        };
        let same: Vec<&String> = other
            .iter()
            .filter(|o| !snapshot.contains(o) && key(o) == Some(k))
            .collect();
        if let [m] = same[..] {
            out.push((n.clone(), m.clone()));
            *n = m.clone();
        }
    }
    out
}

/// For each row of `tracked`, the row of `truth` with the same frame number. Fails naming
/// the frames present in only one of the two tables, or a frame number given twice.
fn match_frames(
    tracked_path: &Path,
    tracked: &ControlTable,
    truth_path: &Path,
    truth: &ControlTable,
) -> anyhow::Result<Vec<usize>> {
    let index = |path: &Path, t: &ControlTable| {
        let mut m = std::collections::HashMap::with_capacity(t.frame_ids.len());
        for (i, &id) in t.frame_ids.iter().enumerate() {
            if m.insert(id, i).is_some() {
                bail!(
                    "{}: frame {id} appears twice; expected each frame once",
                    path.display()
                );
            }
        }
        Ok(m)
    };
    let (a, b) = (index(tracked_path, tracked)?, index(truth_path, truth)?);
    let only = |t: &ControlTable, other: &std::collections::HashMap<i64, usize>| {
        let ids: Vec<i64> = t
            .frame_ids
            .iter()
            .copied()
            .filter(|i| !other.contains_key(i))
            .collect();
        let mut s: Vec<String> = ids.iter().take(10).map(|i| i.to_string()).collect();
        if ids.len() > 10 {
            s.push(format!("… ({} in all)", ids.len()));
        }
        s.join(", ")
    };
    let (only_a, only_b) = (only(tracked, &b), only(truth, &a));
    if !only_a.is_empty() || !only_b.is_empty() {
        let mut msg = format!(
            "{} and {} hold different frames (rows are matched by frame number):",
            tracked_path.display(),
            truth_path.display()
        );
        for (p, o) in [(tracked_path, &only_a), (truth_path, &only_b)] {
            if !o.is_empty() {
                msg += &format!(" frames only in {}: {o};", p.display());
            }
        }
        bail!("{}", msg.trim_end_matches(';'));
    }
    Ok(tracked.frame_ids.iter().map(|id| b[id]).collect())
}

/// Runs `facecal eval`.
pub fn run(a: EvalArgs) -> anyhow::Result<()> {
    crate::io::OutputPlan::new()
        .input("--controls", &a.controls)
        .input("--truth", &a.truth)
        .input_opt("--rig", a.rig.as_ref())
        .input_opt("--frames", a.frames.as_ref())
        .input_opt("--classes", a.classes.as_ref())
        .report(a.report.as_ref(), &[])
        .check()?;
    if a.rig.is_some() != a.frames.is_some() {
        bail!("--rig and --frames go together (the geometry error needs both)");
    }
    let file = match &a.rig {
        Some(p) => Some(RigFile::load(p)?),
        None => None,
    };
    let rig = file.as_ref().map(|f| f.rig.as_rig());
    let rig_names = rig.map(|r| r.control_names());
    let tracked = read_table(&a.controls, rig_names)?;
    let mut truth = read_table(&a.truth, rig_names)?;
    // A truth table in another ARKit spelling (Apple's `browDownLeft` against `browDown_L`):
    // its columns take the tracked table's names, one to one (crate::arkit).
    let renamed = alias_columns(&mut truth.names, &tracked.names);
    if !renamed.is_empty() {
        tracing::info!(
            "{}: ARKit columns matched by spelling: {}",
            a.truth.display(),
            renamed
                .iter()
                .map(|(f, t)| format!("{f} → {t}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    check_same_controls(&a, &tracked, &truth)?;
    if let Some(r) = rig {
        let unknown: Vec<&str> = tracked
            .names
            .iter()
            .filter(|n| r.control_index(n).is_none())
            .map(|s| s.as_str())
            .collect();
        if !unknown.is_empty() {
            bail!(
                "{}: unknown controls for the rig {}: {}",
                a.controls.display(),
                a.rig.as_ref().unwrap().display(),
                unknown.join(", ")
            );
        }
    }
    // The truth in the tracked table's column order.
    let perm: Vec<usize> = tracked
        .names
        .iter()
        .map(|n| truth.names.iter().position(|m| m == n).unwrap_or(0))
        .collect();
    let truth_rows = match_frames(&a.controls, &tracked, &a.truth, &truth)?;
    let truth_frames: Vec<Vec<f64>> = truth_rows
        .iter()
        .map(|&i| perm.iter().map(|&k| truth.frames[i][k]).collect())
        .collect();
    let classes = match &a.classes {
        Some(p) => Classes::load(p, &tracked.names)?,
        None => Classes::by_prefix(&tracked.names),
    };
    let mut report = metrics::evaluate(&tracked.names, &tracked.frames, &truth_frames, &classes)?;
    if let (Some(r), Some(fp)) = (rig, &a.frames) {
        report.geometry = Some(geometry(&a, r, fp, &tracked)?);
    }
    super::add_report(a.report.as_deref(), |rep| {
        let mut s = crate::report::sections::eval(
            "eval",
            "Metrics against the ground truth (Section 6.5)",
            &report,
            &tracked.names,
            &tracked.frames,
            &truth_frames,
        );
        if let (Some(r), Some(g)) = (rig, &report.geometry) {
            let fig = crate::report::sections::heatmap_figure(
                rep,
                "eval_geometry_error.png",
                "Geometry error",
                r,
                r.params(),
                &[("R(c)", g.per_point.clone())],
            )?;
            s.figures.extend(fig);
        }
        Ok(s)
    })?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_table(&report);
    }
    Ok(())
}

/// The tracked and the truth tables hold the same controls (errors name those in one only).
fn check_same_controls(
    a: &EvalArgs,
    tracked: &ControlTable,
    truth: &ControlTable,
) -> anyhow::Result<()> {
    let missing: Vec<&str> = truth
        .names
        .iter()
        .filter(|n| !tracked.names.contains(n))
        .map(|s| s.as_str())
        .collect();
    let extra: Vec<&str> = tracked
        .names
        .iter()
        .filter(|n| !truth.names.contains(n))
        .map(|s| s.as_str())
        .collect();
    if !missing.is_empty() || !extra.is_empty() {
        let mut msg = String::from("the control sets differ:");
        if !missing.is_empty() {
            msg += &format!(
                " in {} but not in {}: {};",
                a.truth.display(),
                a.controls.display(),
                missing.join(", ")
            );
        }
        if !extra.is_empty() {
            msg += &format!(
                " in {} but not in {}: {};",
                a.controls.display(),
                a.truth.display(),
                extra.join(", ")
            );
        }
        bail!("{}", msg.trim_end_matches(';'));
    }
    Ok(())
}

/// The geometry error of the tracked controls on `r` (by name; the others 0) against the
/// frames `fp`.
fn geometry(
    a: &EvalArgs,
    r: &dyn Rig,
    fp: &Path,
    tracked: &ControlTable,
) -> anyhow::Result<metrics::GeometryError> {
    let geo = io::read_geometry_sequence(fp, r.n_points())?;
    if geo.len() != tracked.n_frames() {
        bail!(
            "{} has {} geometry frames but {} has {} control frames",
            fp.display(),
            geo.len(),
            a.controls.display(),
            tracked.n_frames()
        );
    }
    let full: Vec<Vec<f64>> = tracked
        .frames
        .iter()
        .map(|row| {
            let mut c = vec![0.0; r.n_controls()];
            for (name, v) in tracked.names.iter().zip(row) {
                if let Some(j) = r.control_index(name) {
                    c[j] = *v;
                }
            }
            c
        })
        .collect();
    Ok(metrics::geometry_error(r, &full, &geo)?)
}

fn print_table(r: &EvalReport) {
    println!("{} frames, {} controls", r.frames, r.controls);
    println!("                      MAE        L2");
    println!("  all (per frame)   {:9.5} {:9.5}", r.mae, r.l2);
    println!(
        "  primary entries   {:9.5} {:9.5}  ({} entries, truth ≠ 0)",
        r.primary.mae, r.primary.rms, r.primary.entries
    );
    println!(
        "  spurious entries  {:9.5} {:9.5}  ({} entries, truth = 0; {} tracked > 0)",
        r.spurious.mae, r.spurious.rms, r.spurious.entries, r.spurious_active
    );
    println!(
        "  primary controls  {:9.5} {:9.5}",
        r.primary_controls.mae, r.primary_controls.rms
    );
    println!(
        "  tweaker controls  {:9.5} {:9.5}  ({} tweakers: {})",
        r.tweaker_controls.mae, r.tweaker_controls.rms, r.n_tweakers, r.classes
    );
    println!(
        "  sparsity (controls > {} per frame): tracked {:.2}, truth {:.2}",
        metrics::SPARSITY_THRESHOLD,
        r.sparsity_tracked,
        r.sparsity_truth
    );
    println!(
        "  false activations (tracked > {} where truth < {}): {}",
        metrics::SPARSITY_THRESHOLD,
        metrics::FALSE_ACTIVATION_TRUTH,
        r.false_activations
    );
    if let Some(g) = &r.geometry {
        println!(
            "  geometry RMS per vertex: mean {:.5}, max {:.5} (frame {})",
            g.rms_mean, g.rms_max, g.worst_frame
        );
    }
    let mut worst: Vec<&metrics::ControlMetrics> = r.per_control.iter().collect();
    worst.sort_by(|a, b| b.mae.total_cmp(&a.mae).then_with(|| a.name.cmp(&b.name)));
    println!("  worst controls (MAE, L2, class):");
    for c in worst.iter().take(10) {
        println!("    {:24} {:9.5} {:9.5}  {}", c.name, c.mae, c.l2, c.class);
    }
}
