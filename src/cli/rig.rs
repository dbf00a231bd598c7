//! `facecal rig …`: import a rig (OBJ blendshape folder, glTF), describe it, evaluate it on
//! a control table, export it (glTF, OBJ folder), write the embedded demo rig.
//! File formats: `docs/formats.md`.

use crate::io::{self, AnyRig, ImportOptions, RigFile, RigMeta};
use crate::rig::{BlendshapeRig, Rig};
use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// `facecal rig` subcommands.
#[derive(Subcommand, Debug)]
pub enum RigCommand {
    /// Import a rig: an OBJ blendshape folder (neutral + one OBJ per control) or a glTF file
    /// with morph targets; writes a `.rig` file.
    Import(ImportArgs),
    /// Describe a rig file.
    Info(InfoArgs),
    /// Evaluate a rig on each row of a control table.
    Eval(EvalArgs),
    /// Export a rig as glTF (morph targets) or as an OBJ blendshape folder.
    Export(ExportArgs),
    /// Write the embedded procedural demo rig.
    Demo(DemoArgs),
    /// Fit a rig to a person's neutral (same topology): swap the neutral, optionally warp the
    /// deltas with a smooth RBF warp.
    Fit(FitArgs),
}

/// Arguments of `facecal rig fit`.
#[derive(Args, Debug)]
pub struct FitArgs {
    /// Rig file.
    #[arg(long)]
    pub rig: PathBuf,
    /// The person's neutral OBJ (the rig's vertex order).
    #[arg(long)]
    pub neutral: PathBuf,
    /// Output rig file.
    #[arg(short, long)]
    pub output: PathBuf,
    /// `rbf`: also warp the deltas by the Jacobian of a smooth RBF warp template → person.
    #[arg(long)]
    pub warp: Option<String>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `facecal rig import`.
#[derive(Args, Debug)]
pub struct ImportArgs {
    /// Source: an OBJ blendshape folder, or a .gltf/.glb file.
    pub src: PathBuf,
    /// Output rig file (.rig).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Neutral OBJ of the folder (default: generic_neutral_mesh.obj or neutral.obj).
    #[arg(long)]
    pub neutral: Option<PathBuf>,
    /// Control names, comma separated, one <name>.obj each (default: the folder's list).
    #[arg(long, value_delimiter = ',')]
    pub controls: Option<Vec<String>>,
    /// Controls to leave out, comma separated.
    #[arg(long, value_delimiter = ',')]
    pub exclude: Vec<String>,
    /// A person's neutral OBJ (same topology) replacing the rig's neutral.
    #[arg(long)]
    pub identity: Option<PathBuf>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `facecal rig info`.
#[derive(Args, Debug)]
pub struct InfoArgs {
    /// Rig file.
    pub rig: PathBuf,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `facecal rig eval`.
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Rig file.
    pub rig: PathBuf,
    /// Control table (.csv, .json, .npy).
    #[arg(long)]
    pub controls: PathBuf,
    /// Output: a .npy file (frames × vertices × 3) or a folder (one OBJ per frame).
    #[arg(short, long)]
    pub output: PathBuf,
}

/// Arguments of `facecal rig export`.
#[derive(Args, Debug)]
pub struct ExportArgs {
    /// Rig file.
    pub rig: PathBuf,
    /// Output: OUT.glb, OUT.gltf, or a folder (neutral.obj + one OBJ per control).
    #[arg(short, long)]
    pub output: PathBuf,
    /// glTF only: animate the morph weights with this control table, one keyframe per row.
    #[arg(long)]
    pub animation: Option<PathBuf>,
    /// Frames per second of the animation (default: the table's, else 30).
    #[arg(long)]
    pub fps: Option<f64>,
    /// Hold each keyframe (STEP) instead of interpolating linearly.
    #[arg(long)]
    pub step: bool,
}

/// Arguments of `facecal rig demo`.
#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Output rig file.
    #[arg(short, long, default_value = "demo.rig")]
    pub output: PathBuf,
}

/// Runs a `rig` subcommand.
pub fn run(cmd: RigCommand) -> anyhow::Result<()> {
    match cmd {
        RigCommand::Import(a) => import(a),
        RigCommand::Info(a) => info(a),
        RigCommand::Eval(a) => eval(a),
        RigCommand::Export(a) => export(a),
        RigCommand::Demo(a) => demo(a),
        RigCommand::Fit(a) => fit(a),
    }
}

fn command_line() -> String {
    std::env::args().collect::<Vec<_>>().join(" ")
}

fn import(a: ImportArgs) -> anyhow::Result<()> {
    let mut inputs: Vec<&Path> = vec![&a.src];
    if let Some(n) = &a.neutral {
        inputs.push(n);
    }
    if let Some(i) = &a.identity {
        inputs.push(i);
    }
    io::refuse_overwrite_input(&a.output, &inputs)?;
    if a.src.is_dir() {
        let parent = a
            .output
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let out = std::fs::canonicalize(parent)
            .ok()
            .map(|p| p.join(a.output.file_name().unwrap_or_default()));
        let src = std::fs::canonicalize(&a.src).ok();
        if let (Some(out), Some(src)) = (out, src) {
            if out.starts_with(&src) && (out.exists() || io::extension(&out) == "obj") {
                bail!(
                    "refusing to write `{}`: it would overwrite or add a file read by the import of `{}`; choose another -o",
                    a.output.display(),
                    a.src.display()
                );
            }
        }
    }
    let opts = ImportOptions {
        neutral: a.neutral.clone(),
        controls: a.controls.clone(),
        exclude: a.exclude.clone(),
        identity: a.identity.clone(),
        progress: true,
    };
    let t0 = std::time::Instant::now();
    let (rig, report) = io::import_rig(&a.src, &opts)?;
    let meta = RigMeta {
        units: report.units.clone(),
        provenance: io::rigfile::Provenance {
            source: Some(a.src.display().to_string()),
            command: Some(command_line()),
            facecal_version: String::new(),
        },
        ..Default::default()
    };
    let file = RigFile::new(rig, meta);
    file.save(&a.output)?;
    let secs = t0.elapsed().as_secs_f64();
    let rig = file.rig.as_rig();
    let n_faces = rig.topology().map_or(0, |t| t.n_faces());
    if a.json {
        let v = serde_json::json!({
            "output": a.output,
            "vertices": rig.n_points(),
            "faces": n_faces,
            "controls": rig.control_names(),
            "report": report,
            "seconds": secs,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "imported {} controls, {} vertices, {} faces from {} ({}) in {:.2} s",
            rig.n_controls(),
            rig.n_points(),
            n_faces,
            a.src.display(),
            report.source_format,
            secs
        );
        println!("controls from: {}", report.controls_from);
        if !report.extra_controls.is_empty() {
            println!(
                "extra shape files included as controls: {}",
                report.extra_controls.join(", ")
            );
        }
        if !report.excluded.is_empty() {
            println!("excluded: {}", report.excluded.join(", "));
        }
        if !report.skipped_identities.is_empty() {
            println!(
                "skipped identity meshes: {}",
                report.skipped_identities.join(", ")
            );
        }
        if let Some(n) = &report.neutral {
            println!("neutral: {}", n.display());
        }
        println!("wrote {}", a.output.display());
    }
    Ok(())
}

/// The JSON description printed by `rig info --json`.
pub fn describe(file: &RigFile) -> serde_json::Value {
    let rig = file.rig.as_rig();
    let topo = rig.topology();
    let bounds: Vec<[Option<f64>; 2]> = rig
        .bounds()
        .iter()
        .map(|&(l, h)| [l.is_finite().then_some(l), h.is_finite().then_some(h)])
        .collect();
    let mut v = serde_json::json!({
        "framework": rig.framework(),
        "vertices": rig.n_points(),
        "outputs": rig.n_outputs(),
        "faces": topo.map_or(0, |t| t.n_faces()),
        "uvs": topo.map_or(0, |t| if t.face_uvs.is_empty() { 0 } else { t.uvs.len() }),
        "controls": rig.control_names(),
        "parameters": rig.n_params(),
        "bounds": bounds,
        "units": file.meta.units,
        "provenance": file.meta.provenance,
        "theta_tracking": file.theta_tracking.is_some(),
        "extra": file.meta.extra,
        "extra_arrays": file.extra_arrays.keys().collect::<Vec<_>>(),
        "issues": crate::rig::diagnose::diagnose(rig, rig.params()),
    });
    if let AnyRig::Blendshape(b) = &file.rig {
        let names = b.control_names();
        let combos: Vec<Vec<&str>> = (0..b.n_combinations())
            .map(|k| {
                b.combination_controls(k)
                    .iter()
                    .map(|&i| names[i].as_str())
                    .collect()
            })
            .collect();
        let dense = 3 * b.n_vertices() * b.n_columns();
        v["combinations"] = serde_json::json!(combos);
        v["sparsity"] = serde_json::json!({
            "stored_deltas": b.n_params(),
            "dense_deltas": dense,
            "fraction_stored": if dense == 0 { 0.0 } else { b.n_params() as f64 / dense as f64 },
            "support_vertices": (0..b.n_columns()).map(|k| b.column_support(k).map_or(b.n_vertices(), |s| s.len())).collect::<Vec<_>>(),
        });
    }
    v
}

fn info(a: InfoArgs) -> anyhow::Result<()> {
    let file = RigFile::load(&a.rig)?;
    let d = describe(&file);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&d)?);
        return Ok(());
    }
    let rig = file.rig.as_rig();
    println!("{}: {} rig", a.rig.display(), rig.framework());
    println!("  vertices   {}", d["vertices"]);
    println!("  faces      {} ({} UVs)", d["faces"], d["uvs"]);
    println!(
        "  controls   {}: {}",
        rig.n_controls(),
        rig.control_names().join(", ")
    );
    println!("  parameters {}", rig.n_params());
    if let Some(c) = d.get("combinations").and_then(|c| c.as_array()) {
        println!("  combinations {}", c.len());
    }
    if let Some(f) = d
        .pointer("/sparsity/fraction_stored")
        .and_then(|f| f.as_f64())
    {
        println!("  stored deltas {:.1}% of dense", 100.0 * f);
    }
    println!("  units      {}", file.meta.units);
    if let Some(s) = &file.meta.provenance.source {
        println!("  source     {s}");
    }
    if file.theta_tracking.is_some() {
        println!("  has a tracking θ (theta_tracking)");
    }
    for issue in d["issues"].as_array().into_iter().flatten() {
        println!(
            "  warning: {}",
            issue["message"].as_str().unwrap_or_default()
        );
    }
    Ok(())
}

fn eval(a: EvalArgs) -> anyhow::Result<()> {
    io::refuse_overwrite_input(&a.output, &[&a.rig, &a.controls])?;
    let file = RigFile::load(&a.rig)?;
    let rig = file.rig.as_rig();
    let table = io::read_controls(&a.controls, rig.control_names())?;
    if table.n_frames() == 0 {
        bail!(
            "{}: holds no frame; expected one row of controls per frame",
            a.controls.display()
        );
    }
    let theta = rig.params();
    let frames: Vec<Vec<f64>> = table
        .frames
        .par_iter()
        .map(|c| rig.eval(c, theta))
        .collect();
    if io::extension(&a.output) != "npy" && rig.output_kind() != crate::rig::OutputKind::Vertices {
        bail!(
            "a {} rig has no vertices: write its outputs to a .npy file",
            rig.framework()
        );
    }
    io::write_geometry_sequence(&a.output, &frames, rig.topology())?;
    println!(
        "wrote {} frames of {} vertices to {}",
        frames.len(),
        rig.n_points(),
        a.output.display()
    );
    Ok(())
}

fn blendshape(file: &RigFile, path: &Path) -> anyhow::Result<BlendshapeRig> {
    match &file.rig {
        AnyRig::Blendshape(b) => Ok(b.clone()),
        other => bail!(
            "{}: export needs a blendshape rig, this is a {} rig",
            path.display(),
            other.framework()
        ),
    }
}

fn export(a: ExportArgs) -> anyhow::Result<()> {
    let mut inputs: Vec<&Path> = vec![&a.rig];
    if let Some(p) = &a.animation {
        inputs.push(p);
    }
    io::refuse_overwrite_input(&a.output, &inputs)?;
    let file = RigFile::load(&a.rig)?;
    let rig = blendshape(&file, &a.rig)?;
    let ext = io::extension(&a.output);
    if ext == "glb" || ext == "gltf" {
        let table = match &a.animation {
            Some(p) => Some(io::read_controls(p, rig.control_names())?),
            None => None,
        };
        let anim = table.as_ref().map(|t| io::gltf::GltfAnimation {
            frames: &t.frames,
            fps: a.fps.or(t.fps).unwrap_or(30.0),
            interpolation: if a.step {
                io::gltf::Interpolation::Step
            } else {
                io::gltf::Interpolation::Linear
            },
        });
        io::gltf::write_gltf_with(&a.output, &rig, anim.as_ref())?;
        println!(
            "wrote {} ({} morph targets{})",
            a.output.display(),
            rig.n_controls(),
            table
                .map(|t| format!(", {} animation frames", t.n_frames()))
                .unwrap_or_default()
        );
        return Ok(());
    }
    if a.animation.is_some() {
        bail!("--animation needs a glTF output (.glb or .gltf); for OBJ frames use `facecal rig eval`");
    }
    if !ext.is_empty() {
        bail!(
            "{}: unknown export format `.{ext}`; expected .glb, .gltf or a folder",
            a.output.display()
        );
    }
    export_obj_folder(&rig, &file.meta, &a.output)?;
    println!(
        "wrote {} (neutral.obj + {} control OBJs)",
        a.output.display(),
        rig.n_controls()
    );
    Ok(())
}

/// Writes `rig` as an OBJ blendshape folder that `rig import` reads back: `neutral.obj`, one
/// `<control>.obj` per control, and `facecal_controls.json` (names in order, bounds, units).
pub fn export_obj_folder(rig: &BlendshapeRig, meta: &RigMeta, dir: &Path) -> anyhow::Result<()> {
    if rig.n_combinations() > 0 {
        tracing::warn!(
            "{} combination shapes cannot be written as OBJ shapes; left out",
            rig.n_combinations()
        );
    }
    for n in rig.control_names() {
        if n.is_empty() || n.contains(['/', '\\', '\0']) || n == "neutral" || n.starts_with('.') {
            bail!(
                "control `{n}` cannot be an OBJ file name in {}",
                dir.display()
            );
        }
    }
    let theta = rig.params();
    let topo = rig.topology();
    io::atomic_write_dir(dir, |tmp| {
        io::write_obj(&tmp.join("neutral.obj"), rig.neutral(), topo)?;
        (0..rig.n_controls())
            .into_par_iter()
            .map(|j| {
                let mut v = rig.neutral().to_vec();
                let d = rig.column_dense(j, theta);
                for (x, dx) in v.iter_mut().zip(&d) {
                    *x += dx;
                }
                io::write_obj(&tmp.join(format!("{}.obj", rig.control_names()[j])), &v, topo)
            })
            .collect::<crate::Result<Vec<()>>>()?;
        let cf = serde_json::json!({
            "controls": rig.control_names(),
            "bounds": rig.bounds().iter().map(|&(l, h)| [l.is_finite().then_some(l), h.is_finite().then_some(h)]).collect::<Vec<_>>(),
            "units": meta.units,
        });
        let p = tmp.join(io::import::CONTROLS_FILE);
        io::atomic_write(&p, |w| std::io::Write::write_all(w, cf.to_string().as_bytes()).map_err(|e| crate::Error::io(&p, e)))
    })
    .with_context(|| format!("exporting to {}", dir.display()))?;
    Ok(())
}

fn demo(a: DemoArgs) -> anyhow::Result<()> {
    let rig = crate::rig::demo::demo_rig();
    let meta = RigMeta {
        units: "cm".into(),
        provenance: io::rigfile::Provenance {
            source: Some("facecal embedded demo rig".into()),
            command: Some(command_line()),
            facecal_version: String::new(),
        },
        ..Default::default()
    };
    let n = rig.n_controls();
    let v = rig.n_vertices();
    RigFile::new(rig, meta).save(&a.output)?;
    println!(
        "wrote {} (demo rig: {v} vertices, {n} controls)",
        a.output.display()
    );
    Ok(())
}

fn fit(a: FitArgs) -> anyhow::Result<()> {
    io::refuse_overwrite_input(&a.output, &[&a.rig, &a.neutral])?;
    let warp = match a.warp.as_deref() {
        None | Some("none") => crate::fit::Warp::None,
        Some("rbf") => crate::fit::Warp::Rbf,
        Some(w) => bail!("--warp {w}: unknown warp; expected `rbf` or `none`"),
    };
    let mut file = RigFile::load(&a.rig)?;
    let mesh = io::read_mesh(&a.neutral)?;
    let report = crate::fit::fit_neutral(&mut file.rig, &mesh.positions, warp)
        .with_context(|| format!("fitting {} to {}", a.rig.display(), a.neutral.display()))?;
    file.meta.provenance.command = Some(command_line());
    file.meta.provenance.source = Some(format!(
        "{} fitted to {}",
        a.rig.display(),
        a.neutral.display()
    ));
    file.save(&a.output)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "fitted {} ({} vertices) to {}: neutral moved {:.4} RMS{}; wrote {}",
            a.rig.display(),
            report.vertices,
            a.neutral.display(),
            report.neutral_change_rms,
            if warp == crate::fit::Warp::Rbf {
                format!(
                    ", RBF warp on {} centres explains it to {:.4} RMS, max |J − I| {:.3}",
                    report.centres, report.warp_residual_rms, report.max_jacobian_deviation
                )
            } else {
                String::new()
            },
            a.output.display()
        );
    }
    Ok(())
}
