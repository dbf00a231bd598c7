//! `facecal track`: geometry frames → controls with a tracking rig.

use crate::calibrate::static_points;
use crate::expressions::Regions;
use crate::io::{self, controls::ControlTable, RigFile};
use crate::track::{track_sequence, SequenceOptions};
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;

/// Arguments of `facecal track`.
#[derive(Args, Debug)]
pub struct TrackArgs {
    /// The rig (its tracking θ_T is used when the file holds one, e.g. from `facecal finetune`).
    #[arg(long)]
    pub rig: PathBuf,
    /// Frames: a folder of OBJs (natural order) or one .npy (F, V, 3) / (F, 3V).
    #[arg(long)]
    pub frames: PathBuf,
    /// Output control table (.csv, .json or .npy).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Also write the controls as .npy (F, n).
    #[arg(long)]
    pub npy: Option<PathBuf>,
    /// Tracker: bounded (default), lbfgs, external:CMD, external-oneshot:CMD.
    #[arg(long, default_value = "bounded")]
    pub tracker: String,
    /// Align each frame rigidly to the rig's rest (on the points no control moves) first.
    #[arg(long)]
    pub align: bool,
    /// Frames per warm-started chunk (chunks run in parallel; results do not depend on the
    /// number of threads).
    #[arg(long, default_value_t = 32)]
    pub chunk: usize,
    /// Report folder: control curves, geometry-error heat map and index.html.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `facecal track`.
pub fn run(a: TrackArgs) -> anyhow::Result<()> {
    io::refuse_overwrite_input(&a.output, &[&a.rig, &a.frames])?;
    let file = RigFile::load(&a.rig)?;
    let rig = file.rig.as_rig();
    let theta = file
        .theta_tracking
        .clone()
        .unwrap_or_else(|| rig.params().to_vec());
    super::warn_rig_issues(&a.rig, rig, &theta);
    let frames = io::sequence::read_geometry_sequence(&a.frames, rig.n_points())
        .with_context(|| format!("reading frames for a rig with {} vertices", rig.n_points()))?;
    let tracker = crate::tracker::tracker_from_spec(&a.tracker)?;
    let align_points = if a.align {
        let set = crate::expressions::ResolvedSet {
            name: String::new(),
            expressions: Vec::new(),
            regions: Regions::derive(rig),
        };
        static_points(&set, rig.n_points())
    } else {
        None
    };
    let o = SequenceOptions {
        chunk: a.chunk,
        align: a.align,
        align_points,
    };
    let (controls, summary) = track_sequence(rig, &theta, tracker.as_ref(), &frames, &o)?;
    let table = ControlTable::new(rig.control_names().to_vec(), controls.clone());
    io::controls::write_controls(&a.output, &table)?;
    if let Some(p) = &a.npy {
        let flat: Vec<f64> = controls.iter().flatten().copied().collect();
        io::npy::write_npy_f64(p, &[controls.len(), rig.n_controls()], &flat)?;
    }
    super::add_report(a.report.as_deref(), |r| {
        let mut s = crate::report::sections::track(rig.control_names(), &controls, &summary);
        if !a.align {
            // R(T(v; θ_T); θ_R) against the frames, per vertex.
            let g = crate::metrics::geometry_error(rig, &controls, &frames)?;
            let fig = crate::report::sections::heatmap_figure(
                r,
                "track_geometry_error.png",
                "Geometry error of the tracked frames",
                rig,
                rig.params(),
                &[("R(T(v))", g.per_point)],
            )?;
            s.figures.extend(fig);
        }
        Ok(s)
    })?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "tracked {} frames at {:.0} fps with `{}` ({}); mean residual {:.3e}, max {:.3e}",
            summary.frames,
            summary.fps,
            a.tracker,
            if file.theta_tracking.is_some() {
                "tracking rig θ_T"
            } else {
                "the rig's θ"
            },
            summary.mean_residual,
            summary.max_residual
        );
        if !summary.restarted.is_empty() {
            println!("restarted from zero: {:?}", summary.restarted);
        }
        for (i, e) in &summary.failed {
            println!("frame {i} failed ({e}); replaced by the average of its neighbours");
        }
        println!("wrote {}", a.output.display());
    }
    Ok(())
}
