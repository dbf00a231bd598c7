//! `facecal track`: geometry frames → controls with a tracking rig.

use crate::calibrate::static_points;
use crate::expressions::Regions;
use crate::io::{self, controls::ControlTable, RigFile};
use crate::rig::{Rig, RigExt};
use crate::track::{track_sequence_observed, SequenceOptions, SequenceSummary};
use anyhow::Context;
use clap::Args;
use std::path::PathBuf;

/// Arguments of `facecal track`.
#[derive(Args, Debug)]
pub struct TrackArgs {
    /// The rig (its tracking θ_T is used when the file holds one, e.g. from `facecal finetune`).
    #[arg(long)]
    pub rig: PathBuf,
    /// Frames: a folder of OBJs (natural order) or one .npy (F, V, 3) / (F, 3V); with
    /// landmarks, landmark frames: .npy (F, K, 2) pixels or (F, K, 3) points, or CSV
    /// `frame,x0,y0,…`.
    #[arg(long)]
    pub frames: PathBuf,
    /// Track from landmarks: a landmark set JSON (`{"vertices": [i, …]}` or
    /// `{"barycentric": [[triangle, u, v], …]}`) or `default` (the set the rig file records;
    /// ICT-FaceKit: its 68). Default: the view the rig's θ_T was fine-tuned for, if any.
    #[arg(long)]
    pub landmarks: Option<String>,
    /// The camera of 2D landmark frames: JSON `{"K": 3×3, "R": 3×3, "t": [3], "dist": [k1,
    /// k2, p1, p2, k3]}` (OpenCV: x_cam = R·x + t). Default: the camera θ_T was fine-tuned for.
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// Output control table (.csv, .json or .npy).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Also write the controls as .npy (F, n).
    #[arg(long)]
    pub npy: Option<PathBuf>,
    /// Also write the animation as glTF (.glb / .gltf): the tracking rig's mesh and morph
    /// targets (under θ_T) with the tracked controls as a morph-weight animation.
    #[arg(long)]
    pub glb: Option<PathBuf>,
    /// Frames per second of the --glb animation.
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Temporal smoothness weight W: adds W·‖c_t − c_{t−1}‖² to each frame's tracking
    /// objective (bounded and lbfgs trackers; 0 = off).
    #[arg(long, default_value_t = 0.0)]
    pub smooth: f64,
    /// With --smooth: frames tracked before each chunk to build its first prior, then
    /// discarded (chunks stay independent, results stay thread-count independent).
    #[arg(long, default_value_t = 16)]
    pub lead_in: usize,
    /// Tracker: bounded (`bounded?l1=W&debias=1`: L1 weight W instead of 1e-4, debiased), lbfgs, external:CMD, external-oneshot:CMD. Default: the tracker the rig file records (`calibrate` chooses one on the captures; `finetune`), else bounded.
    #[arg(long)]
    pub tracker: Option<String>,
    /// Align each frame rigidly to the rig's rest (on the points no control moves; 3D
    /// landmarks: on the set's rigid landmarks) first; 2D landmarks: solve each frame's head
    /// pose with its controls.
    #[arg(long)]
    pub align: bool,
    /// With 2D landmarks and --align: write each frame's head pose as .npy (F, 3, 4), [R | t]
    /// in the rig's frame (x ↦ R·x + t before the camera).
    #[arg(long)]
    pub poses: Option<PathBuf>,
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
    /// The rig's length unit (`m`, `cm` or `mm`), overriding the unit its file records:
    /// every length-dependent default scales with it (docs/formats.md, "Units").
    #[arg(long)]
    pub units: Option<String>,
}

impl TrackArgs {
    /// The tracker spec (`--tracker`, resolved against the rig file in `run`).
    fn tracker(&self) -> &str {
        self.tracker.as_deref().unwrap_or("bounded")
    }
}

/// Runs `facecal track`.
pub fn run(mut a: TrackArgs) -> anyhow::Result<()> {
    io::OutputPlan::new()
        .input("--rig", &a.rig)
        .input("--frames", &a.frames)
        .input_opt("--camera", a.camera.as_ref())
        .input_opt(
            "--landmarks",
            a.landmarks.as_ref().filter(|l| *l != "default"),
        )
        .output_as("-o", &a.output, &["csv", "json", "npy"])
        .output_opt("--npy", a.npy.as_ref())
        .output_opt("--glb", a.glb.as_ref())
        .output_opt("--poses", a.poses.as_ref())
        .report(a.report.as_ref(), &[])
        .check()?;
    if let Some(g) = &a.glb {
        if !matches!(io::extension(g).as_str(), "glb" | "gltf") {
            anyhow::bail!("--glb {}: expected a .glb or .gltf file", g.display());
        }
    }
    if let Some(m) = io::fps_problem(a.fps) {
        anyhow::bail!("--fps {m}");
    }
    if a.chunk == 0 {
        anyhow::bail!("--chunk 0: expected at least 1 frame per chunk");
    }
    let mut file = RigFile::load(&a.rig)?;
    if let Some(u) = &a.units {
        file.set_units("--units", u)?;
    }
    if let (Some(g), Some(asset)) = (
        &a.glb,
        io::gltf::original::OriginalAsset::from_meta(&file.meta),
    ) {
        io::gltf::original::check_output(&asset, g)?;
    }
    let rig = file.rig.as_rig();
    let theta = file
        .theta_tracking
        .clone()
        .unwrap_or_else(|| rig.params().to_vec());
    super::warn_rig_issues(&a.rig, rig, &theta);
    let view = super::landmark_view(a.landmarks.as_deref(), a.camera.as_deref(), &a.rig, &file)?;
    if let Some((set, camera)) = view {
        return run_landmarks(a, &file, &theta, set, camera);
    }
    // NaN/Inf frames are kept: the tracker reports and skips them.
    let (frames, rest0) = read_frames(&a, rig, &theta)?;
    let (spec, tracker) = super::rig_tracker(a.tracker.as_deref(), &a.rig, &file.meta)?;
    a.tracker = Some(spec);
    let o = sequence_options(&a, rig);
    let bar = super::progress::Cleared(super::progress::bar(
        frames.len() as u64,
        "{bar:30} {pos}/{len} frames  {per_sec}  eta {eta}",
        a.json,
    ));
    let (controls, summary) =
        track_sequence_observed(rig, &theta, tracker.as_ref(), &frames, &o, &|| bar.inc(1))?;
    drop(bar);
    warn_residual(&a, &rest0, &summary);
    warn_all_zero(&a, &rest0, &controls, &summary);
    write_outputs(&a, &file, &theta, &controls)?;
    super::add_report(a.report.as_deref(), |r| {
        track_section(r, &a, rig, &controls, &frames, &summary)
    })?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        print_summary(&a, &file, &summary);
    }
    Ok(())
}

/// `facecal track` from landmark frames: the tracker inverts the rig seen as the landmarks
/// (through the camera for 2D frames).
fn run_landmarks(
    mut a: TrackArgs,
    file: &RigFile,
    theta: &[f64],
    set: crate::rig::LandmarkSet,
    camera: Option<crate::rig::Camera>,
) -> anyhow::Result<()> {
    let rig = file.rig.as_rig();
    let lf = io::landmarks::read_landmark_frames(&a.frames, set.len())?;
    let camera = match (lf.dim, camera) {
        (2, None) => anyhow::bail!(
            "{}: 2D landmark frames (pixels) need a camera: give --camera FILE",
            a.frames.display()
        ),
        (2, c) => c,
        (_, Some(_)) if a.camera.is_some() => anyhow::bail!(
            "{}: 3D landmark frames are points in the rig's frame; --camera is for 2D pixel frames",
            a.frames.display()
        ),
        _ => None,
    };
    if a.poses.is_some() && !(a.align && camera.is_some()) {
        anyhow::bail!("--poses: head poses are solved for 2D landmark frames with --align");
    }
    if a.tracker
        .as_deref()
        .is_some_and(|t| t.starts_with("external"))
    {
        anyhow::bail!(
            "--tracker {}: external trackers receive meshes only; track landmark frames with the built-in `bounded` or `lbfgs` tracker",
            a.tracker.as_deref().unwrap_or_default()
        );
    }
    let lr = crate::rig::LandmarkRig::new(rig, theta, set, camera)
        .with_context(|| super::view_context(&a.rig, a.camera.as_deref()))?;
    let frames: Vec<Vec<f64>> = lf.frames.iter().map(|f| lr.target_from_pixels(f)).collect();
    let (spec, tracker) = super::rig_tracker(a.tracker.as_deref(), &a.rig, &file.meta)?;
    a.tracker = Some(spec);
    let mut o = sequence_options(&a, rig);
    if a.align {
        let rigid = &lr.set().rigid;
        o.align_points = if rigid.len() >= 3 {
            Some(rigid.clone())
        } else {
            None
        };
    }
    let bar = super::progress::Cleared(super::progress::bar(
        frames.len() as u64,
        "{bar:30} {pos}/{len} frames  {per_sec}  eta {eta}",
        a.json,
    ));
    let (controls, summary) = if a.align && lr.camera().is_some() {
        let (c, poses, s) = crate::track::track_landmark_sequence(
            &lr,
            theta,
            tracker.as_ref(),
            &frames,
            &o,
            &|| bar.inc(1),
        )?;
        if let Some(p) = &a.poses {
            let flat: Vec<f64> = poses
                .iter()
                .flat_map(|q| (0..3).flat_map(move |i| [q.r[i][0], q.r[i][1], q.r[i][2], q.t[i]]))
                .collect();
            io::npy::write_npy_f64(p, &[poses.len(), 3, 4], &flat)?;
        }
        (c, s)
    } else {
        track_sequence_observed(&lr, theta, tracker.as_ref(), &frames, &o, &|| bar.inc(1))?
    };
    drop(bar);
    write_outputs(&a, file, theta, &controls)?;
    super::add_report(a.report.as_deref(), |_| {
        Ok(crate::report::sections::track(
            rig.control_names(),
            &controls,
            &summary,
        ))
    })?;
    let what = serde_json::json!({
        "set": lr.set().name,
        "landmarks": lr.set().len(),
        "dim": lr.dim(),
        "unit_per_pixel": (lr.dim() == 2).then_some(lr.unit()),
    });
    if a.json {
        let mut v = serde_json::to_value(&summary)?;
        v["landmarks"] = what;
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "from {} {}D landmarks of `{}`{}",
            lr.set().len(),
            lr.dim(),
            lr.set().name,
            if lr.dim() == 2 {
                format!(
                    " through the camera (residuals in rig units at the face: 1 px = {:.4})",
                    lr.unit()
                )
            } else {
                String::new()
            }
        );
        print_summary(&a, file, &summary);
    }
    Ok(())
}

/// The frames to track (NaN/Inf frames kept: the tracker reports and skips them), each of
/// a sensible magnitude against the rest pose; and that rest pose.
fn read_frames(
    a: &TrackArgs,
    rig: &dyn Rig,
    theta: &[f64],
) -> anyhow::Result<(Vec<Vec<f64>>, Vec<f64>)> {
    let frames = io::sequence::read_geometry_sequence_with(&a.frames, rig.n_points(), true)
        .with_context(|| {
            format!(
                "reading frames for the rig {} ({} vertices): frames of another rig or topology?",
                a.rig.display(),
                rig.n_points()
            )
        })?;
    let rest0 = rig.rest(theta);
    for (i, f) in frames.iter().enumerate() {
        io::check_magnitude(&a.frames, &format!("frame {i}"), f, &rest0)?;
    }
    if frames.is_empty() {
        anyhow::bail!(
            "{}: holds 0 frames; expected at least one frame to track",
            a.frames.display()
        );
    }
    Ok((frames, rest0))
}

/// The sequence options of the flags (`--align`: on the rig's derived static points).
fn sequence_options(a: &TrackArgs, rig: &dyn Rig) -> SequenceOptions {
    let align_points = if a.align {
        let set = crate::expressions::ResolvedSet {
            name: String::new(),
            expressions: Vec::new(),
            skipped: Vec::new(),
            regions: Regions::derive(rig),
        };
        static_points(&set, rig.n_points())
    } else {
        None
    };
    SequenceOptions {
        chunk: a.chunk,
        align: a.align,
        align_points,
        smooth: a.smooth,
        lead_in: a.lead_in,
    }
}

/// Every control 0 in every frame of a take whose frames the rig does not match (a residual
/// RMS above 0.1% of the rig's size): the tracker explained nothing (an L1 weight far too large does this), which must not pass silently.
fn warn_all_zero(a: &TrackArgs, rest: &[f64], controls: &[Vec<f64>], summary: &SequenceSummary) {
    let all_zero = !controls.is_empty() && controls.iter().flatten().all(|&c| c == 0.0);
    // A neutral take also tracks to zeros, with a residual at the noise: 0.1% of the face.
    let size = io::robust_box(rest).map_or(0.0, |b| b.1);
    if all_zero && summary.mean_residual.sqrt() > 1e-3 * size {
        eprintln!(
            "warning: {}: every control is 0 in every one of the {} frames (mean residual {:.3e}): the tracker `{}` explained none of the motion; an L1 weight far too large (bounded?l1=W) does this",
            a.frames.display(),
            controls.len(),
            summary.mean_residual,
            a.tracker()
        );
    }
}

/// Frames of another rig (or in other units / another frame) with the same vertex count
/// cannot be told from the header: flags a residual that is a sizeable part of the face.
fn warn_residual(a: &TrackArgs, rest: &[f64], summary: &SequenceSummary) {
    let size = (0..3)
        .map(|d| {
            let it = rest.iter().skip(d).step_by(3);
            it.clone().cloned().fold(f64::NEG_INFINITY, f64::max)
                - it.cloned().fold(f64::INFINITY, f64::min)
        })
        .fold(0.0, f64::max);
    let rms = summary.mean_residual.sqrt();
    if size > 0.0 && rms > 0.05 * size {
        eprintln!(
            "warning: {}: the mean residual RMS {rms:.3} is {:.0}% of the rig's size {size:.3}: are these frames of the rig {} (same units, aligned; --align)?",
            a.frames.display(),
            100.0 * rms / size,
            a.rig.display()
        );
    }
}

/// The control table, and the `--npy` and `--glb` outputs.
fn write_outputs(
    a: &TrackArgs,
    file: &RigFile,
    theta: &[f64],
    controls: &[Vec<f64>],
) -> anyhow::Result<()> {
    let rig = file.rig.as_rig();
    let table = ControlTable::new(rig.control_names().to_vec(), controls.to_vec());
    io::controls::write_controls(&a.output, &table)?;
    if let Some(p) = &a.npy {
        let flat: Vec<f64> = controls.iter().flatten().copied().collect();
        io::npy::write_npy_f64(p, &[controls.len(), rig.n_controls()], &flat)?;
    }
    if let Some(p) = &a.glb {
        let anim = io::gltf::GltfAnimation {
            frames: controls,
            fps: a.fps,
            interpolation: io::gltf::Interpolation::Linear,
        };
        io::gltf::write_gltf_animation(p, file, theta, &anim)?;
    }
    Ok(())
}

/// The report section: the tracked controls and (unaligned frames) the geometry error.
fn track_section(
    r: &crate::report::Report,
    a: &TrackArgs,
    rig: &dyn Rig,
    controls: &[Vec<f64>],
    frames: &[Vec<f64>],
    summary: &SequenceSummary,
) -> crate::Result<crate::report::Section> {
    let mut s = crate::report::sections::track(rig.control_names(), controls, summary);
    if !a.align {
        // R(T(v; θ_T); θ_R) against the frames, per vertex.
        // Frames that are not finite (reported and skipped by the tracker) are left out.
        let (c, f): (Vec<Vec<f64>>, Vec<Vec<f64>>) = controls
            .iter()
            .zip(frames)
            .filter(|(_, f)| f.iter().all(|x| x.is_finite()))
            .map(|(c, f)| (c.clone(), f.clone()))
            .unzip();
        let g = crate::metrics::geometry_error(rig, &c, &f)?;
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
}

/// The summary on stdout.
fn print_summary(a: &TrackArgs, file: &RigFile, summary: &SequenceSummary) {
    println!(
        "tracked {} frames at {} fps with `{}` ({}); mean residual {:.3e}, max {:.3e}",
        summary.frames,
        // About three significant digits: a slow rig's 0.356 fps is not "0 fps".
        {
            let decimals = match summary.fps {
                f if f >= 100.0 => 0,
                f if f >= 10.0 => 1,
                f if f >= 1.0 => 2,
                _ => 3,
            };
            format!("{:.*}", decimals, summary.fps)
        },
        a.tracker(),
        if file.theta_tracking.is_some() {
            "tracking rig θ_T"
        } else {
            "the rig's θ"
        },
        summary.mean_residual,
        summary.max_residual
    );
    if let Some(c) = summary.rigid_check.as_ref().filter(|c| c.misaligned) {
        println!(
            "warning: the frames are not in the rig's rigid frame (RMS {:.3e} to the tracked rig, {:.3e} after a rigid alignment, on {} frames): track with --align",
            c.rms, c.rms_aligned, c.sampled
        );
    }
    if !summary.restarted.is_empty() {
        println!("restarted from zero: {:?}", summary.restarted);
    }
    for (i, e) in &summary.failed {
        println!("frame {i} failed ({e}); replaced by the average of its neighbours");
    }
    for p in std::iter::once(&a.output).chain(&a.npy).chain(&a.glb) {
        println!("wrote {}", p.display());
    }
}
