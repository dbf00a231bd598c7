//! `facecal rig …`: import a rig (OBJ blendshape folder, glTF, FLAME-structured NPZ +
//! semantic map), describe it, evaluate it on a control table, export it (glTF, OBJ folder),
//! write the embedded demo rig, a synthetic joint rig or a synthetic FLAME-structured model.
//! File formats: `docs/formats.md`.

use crate::io::{self, AnyRig, ImportOptions, RigFile, RigMeta};
use crate::rig::{BlendshapeRig, RigExt};
use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// `facecal rig` subcommands.
#[derive(Subcommand, Debug)]
pub enum RigCommand {
    /// Import a rig: an OBJ blendshape folder (neutral + one OBJ per control), a glTF file
    /// with morph targets, or a FLAME-structured .npz with a semantic map (a semantic PCA rig);
    /// writes a `.rig` file.
    Import(Box<ImportArgs>),
    /// Describe a rig file.
    Info(InfoArgs),
    /// Evaluate a rig on each row of a control table.
    Eval(EvalArgs),
    /// Export a rig as glTF (morph targets) or as an OBJ blendshape folder.
    Export(ExportArgs),
    /// Write the embedded procedural demo rig.
    Demo(DemoArgs),
    /// Write a synthetic MetaHuman-style joint rig (Section 5.1).
    SynthJoint(SynthJointArgs),
    /// Write a synthetic FLAME-structured model (.npz) with a matching semantic map and
    /// control names, ready for `rig import MODEL.npz --semantic-map … --control-names …`.
    SynthFlame(SynthFlameArgs),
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

/// Arguments of `facecal rig synth-joint`.
#[derive(Args, Debug)]
pub struct SynthJointArgs {
    /// The paper's sizes: 174 controls (97 primary + 77 tweakers), 814 PSD controls, 870
    /// joints × 9 DOFs, ≈745k nonzeros, a skinned face of ICT size (26,719 vertices).
    /// Default: a small test rig (21 controls, 40 joints, 150 vertices).
    #[arg(long)]
    pub metahuman_scale: bool,
    /// Seed of the generator.
    #[arg(long, default_value_t = 2026)]
    pub seed: u64,
    /// What the rig outputs: `vertices` (the skinned mesh; needed by `synth performer`,
    /// `calibrate`, `finetune` and `track` on mesh captures; at MetaHuman scale `track --align`
    /// of the seed-1 performer's range of motion tracks at ≈ 199-237 frames/s on 2 cores
    /// (`cargo bench --bench metahuman -- track`: 199-205 frames/s on 64 frames), the small rig at
    /// ≈ 6,000 frames/s; `finetune` of a calibrated MetaHuman-scale rig: four default stages
    /// in ≈ 70 s, ≈ 0.3-0.4 s a stage-1 step) or `dofs`
    /// (the 9·joints DOFs, as the paper's implementation: tracking ≈ 320 frames/s, one
    /// stage-1 fine-tuning step ≈ 254 ms at MetaHuman scale; it cannot make mesh captures).
    /// Measured as docs/frameworks.md says.
    #[arg(long = "output", default_value = "vertices")]
    pub output_kind: String,
    /// Length unit scale: the generator's face is 1.5 units wide; the default 10 makes it a
    /// 15 cm face (units "cm"). Other scales record units "unknown": the length defaults then
    /// follow the size (docs/pipeline.md, "Units").
    #[arg(long, default_value_t = 10.0)]
    pub unit_scale: f64,
    /// Output rig file.
    #[arg(short = 'o', long = "out")]
    pub out: PathBuf,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `facecal rig synth-flame`.
#[derive(Args, Debug)]
pub struct SynthFlameArgs {
    /// Seed of the generator.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Number of vertices (FLAME: 5,023).
    #[arg(long, default_value_t = 5023)]
    pub vertices: usize,
    /// Number of identity directions S (FLAME: 300).
    #[arg(long, default_value_t = 300)]
    pub shape_dims: usize,
    /// Number of expression directions (FLAME: 100).
    #[arg(long, default_value_t = 100)]
    pub expr_dims: usize,
    /// Semantic controls: the first N primary MetaHuman-style names (at most 97), then
    /// `extra<k>` (default 97).
    #[arg(long, default_value_t = 97)]
    pub controls: usize,
    /// Output model (.npz).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Where to write the semantic map B ((K+3) × n, .npy; default `<model stem>_map.npy`
    /// next to the model).
    #[arg(long)]
    pub semantic_map_out: Option<PathBuf>,
    /// Where to write the control names (one a line; default `<model stem>_controls.txt`).
    #[arg(long)]
    pub names_out: Option<PathBuf>,
}

/// Arguments of `facecal rig import`.
#[derive(Args, Debug)]
pub struct ImportArgs {
    /// Source: an OBJ blendshape folder, a .gltf/.glb file, or a FLAME-structured .npz
    /// (with --semantic-map and --control-names).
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
    /// A person's neutral OBJ (same topology) replacing the rig's neutral; for an .npz
    /// model, the identity coefficients β (.npy, at most the model's shape directions).
    #[arg(long)]
    pub identity: Option<PathBuf>,
    /// .npz model: the semantic map B (.npy, shape (K+3, n): K expression coefficients, then
    /// 3 jaw axis-angle rows; one column per control name).
    #[arg(long)]
    pub semantic_map: Option<PathBuf>,
    /// .npz model: the offset g (.npy, K+3 entries; default zero).
    #[arg(long)]
    pub offset: Option<PathBuf>,
    /// .npz model: the semantic control names, one a line (n lines).
    #[arg(long)]
    pub control_names: Option<PathBuf>,
    /// .npz model: which arrays are θ — `expr` (S_expr, default), `map` (B) or `both`.
    #[arg(long, default_value = "expr")]
    pub theta: String,
    /// .npz model: its length unit, `m` (FLAME's, default), `cm` or `mm`; the rig is written in
    /// cm (the length defaults scale with any unit: docs/pipeline.md, "Units").
    #[arg(long, default_value = "m")]
    pub model_units: String,
    /// .npz model: number of identity directions at the start of `shapedirs` (default 300
    /// when it has at least 300 directions, as FLAME, else 0).
    #[arg(long)]
    pub shape_dims: Option<usize>,
    /// glTF: the mesh to import, by mesh or node name (default: the mesh whose morph targets
    /// move the most vertices, never an eye).
    #[arg(long)]
    pub mesh: Option<String>,
    /// The source's length unit, `m`, `cm` or `mm`, overriding the format's (glTF: m by its
    /// spec); geometry in m or mm is converted to cm (the rig records `cm`).
    #[arg(long)]
    pub units: Option<String>,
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
        RigCommand::Import(a) => import(*a),
        RigCommand::Info(a) => info(a),
        RigCommand::Eval(a) => eval(a),
        RigCommand::Export(a) => export(a),
        RigCommand::Demo(a) => demo(a),
        RigCommand::SynthJoint(a) => synth_joint(a),
        RigCommand::SynthFlame(a) => synth_flame(a),
        RigCommand::Fit(a) => fit(a),
    }
}

fn command_line() -> String {
    std::env::args().collect::<Vec<_>>().join(" ")
}

fn import(a: ImportArgs) -> anyhow::Result<()> {
    io::OutputPlan::new()
        .input("SRC", &a.src)
        .input_opt("--neutral", a.neutral.as_ref())
        .input_opt("--identity", a.identity.as_ref())
        .input_opt("--semantic-map", a.semantic_map.as_ref())
        .input_opt("--offset", a.offset.as_ref())
        .input_opt("--control-names", a.control_names.as_ref())
        .output("-o", &a.output)
        .check()?;
    if io::extension(&a.src) == "npz" {
        return import_flame(a);
    }
    for (flag, set) in [
        ("--semantic-map", a.semantic_map.is_some()),
        ("--offset", a.offset.is_some()),
        ("--control-names", a.control_names.is_some()),
        ("--shape-dims", a.shape_dims.is_some()),
    ] {
        if set {
            bail!(
                "{flag} applies to a FLAME-structured .npz model; `{}` is not one",
                a.src.display()
            );
        }
    }
    let opts = ImportOptions {
        neutral: a.neutral.clone(),
        controls: a.controls.clone(),
        exclude: a.exclude.clone(),
        identity: a.identity.clone(),
        progress: true,
        mesh: a.mesh.clone(),
        units: a.units.clone(),
    };
    let t0 = std::time::Instant::now();
    let (rig, report) = io::import_rig(&a.src, &opts)?;
    let mut meta = RigMeta {
        units: report.units.clone(),
        provenance: io::rigfile::Provenance {
            source: Some(a.src.display().to_string()),
            command: Some(command_line()),
            facecal_version: String::new(),
        },
        ..Default::default()
    };
    meta.extra["import"] = import_record(&report);
    if let Some(l) = &report.landmarks {
        meta.extra[io::landmarks::DEFAULT_KEY] = io::landmarks::landmark_set_to_json(l);
    }
    if report.gltf.is_some() {
        // The original asset, for exports that write into it (io::gltf::original).
        if let Ok(abs) = std::fs::canonicalize(&a.src) {
            meta.extra["import"]["gltf"]["asset"] = abs.display().to_string().into();
        }
    }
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
        if let Some(g) = &report.gltf {
            println!(
                "mesh: {} ({} primitive{}{})",
                g.mesh,
                g.primitives.len(),
                if g.primitives.len() == 1 { "" } else { "s" },
                g.node
                    .as_ref()
                    .map(|n| format!(", world transform of node {n}"))
                    .unwrap_or_default()
            );
        }
        if let Some(u) = &report.source_units {
            println!("source units: {u}; rig units: {}", report.units);
        }
        for n in &report.notes {
            println!("note: {n}");
        }
        println!("wrote {}", a.output.display());
    }
    Ok(())
}

/// What `rig import` keeps in the rig file's `extra.import`: the source's unit and the
/// conversion, the notes, and for glTF the mesh, node, world matrix and vertex map of the
/// merged primitives.
fn import_record(report: &io::ImportReport) -> serde_json::Value {
    let mut v = serde_json::json!({
        "source_format": report.source_format,
        "source_units": report.source_units,
        "scale": report.scale,
        "notes": report.notes,
    });
    if let Some(g) = &report.gltf {
        v["gltf"] = serde_json::json!({
            "mesh": g.mesh,
            "mesh_index": g.mesh_index,
            "node": g.node,
            "node_index": g.node_index,
            "world_matrix": g.world_matrix,
            "primitives": g.primitives,
            "ignored_extensions": g.ignored_extensions,
        });
    }
    v
}

/// The extent of a vertex rig's rest geometry along x, y and z (its bounding box, in the rig's
/// units); `None` for a rig without vertices.
fn rig_size(rig: &dyn crate::rig::Rig) -> Option<[f64; 3]> {
    if rig.output_kind() != crate::rig::OutputKind::Vertices || rig.n_outputs() % 3 != 0 {
        return None;
    }
    let rest = rig.rest(rig.params());
    (!rest.is_empty()).then(|| crate::linalg::extent3(&rest))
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
        "size": rig_size(rig),
        "provenance": file.meta.provenance,
        "theta_tracking": file.theta_tracking.is_some(),
        "extra": file.meta.extra,
        "extra_arrays": file.extra_arrays.keys().collect::<Vec<_>>(),
        "issues": crate::rig::diagnose::diagnose(rig, rig.params()),
    });
    if let AnyRig::Joint(j) = &file.rig {
        v["joint"] = serde_json::json!({
            "primary": j.n_primary(),
            "tweakers": j.n_tweakers(),
            "psd_controls": j.n_psd(),
            "combinations": j.n_psd() - j.n_controls(),
            "joints": j.n_joints(),
            "dofs": j.rest_dofs().len(),
            "nonzeros": j.nnz(),
            "skinned_vertices": j.n_vertices(),
            "output": j.output(),
        });
    }
    if let AnyRig::Pca(p) = &file.rig {
        v["pca"] = serde_json::json!({
            "expression_coefficients": p.n_expr(),
            "theta": p.param_kind(),
        });
    }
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
    if let Some(j) = d.get("joint") {
        println!(
            "  joint      {} primary + {} tweakers, {} PSD controls, {} joints ({} DOFs), {} nonzeros, {} skinned vertices, output {}",
            j["primary"], j["tweakers"], j["psd_controls"], j["joints"], j["dofs"], j["nonzeros"], j["skinned_vertices"], j["output"]
        );
    }
    if let Some(p) = d.get("pca") {
        println!(
            "  pca        K = {} expression coefficients, θ = {}",
            p["expression_coefficients"], p["theta"]
        );
    }
    if let Some(f) = d
        .pointer("/sparsity/fraction_stored")
        .and_then(|f| f.as_f64())
    {
        println!("  stored deltas {:.1}% of dense", 100.0 * f);
    }
    println!("  units      {}", file.meta.units);
    if let Some([x, y, z]) = rig_size(rig) {
        println!("  size       {x:.4} × {y:.4} × {z:.4} (bounding box, x × y × z)");
    }
    if let Some(s) = &file.meta.provenance.source {
        println!("  source     {s}");
    }
    if let Some(im) = file.meta.extra.get("import") {
        if let Some(u) = im["source_units"].as_str() {
            println!("  source units {u} (lengths ×{})", im["scale"]);
        }
        if let Some(g) = im.get("gltf") {
            println!(
                "  glTF mesh  {} ({} primitives)",
                g["mesh"].as_str().unwrap_or("?"),
                g["primitives"].as_array().map_or(0, Vec::len)
            );
        }
        for n in im["notes"].as_array().into_iter().flatten() {
            println!("  note       {}", n.as_str().unwrap_or_default());
        }
    }
    if let Some(l) = io::landmarks::default_set(&file.meta, &a.rig)? {
        println!(
            "  landmarks  `{}`: {} landmarks ({} rigid), the default of --landmarks",
            l.name,
            l.len(),
            l.rigid.len()
        );
    }
    if file.theta_tracking.is_some() {
        println!("  has a tracking θ (theta_tracking)");
    }
    if let Some((l, cam)) = io::landmarks::tracking_view(&file.meta, &a.rig)? {
        println!(
            "  tracking view: θ_T is fine-tuned for the {} landmarks of `{}` {}; `track` uses them",
            l.len(),
            l.name,
            if cam.is_some() {
                "through its camera (2D)"
            } else {
                "in 3D"
            }
        );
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
    let plan = io::OutputPlan::new()
        .input("RIG", &a.rig)
        .input("--controls", &a.controls);
    if io::extension(&a.output) == "npy" {
        plan.output("-o", &a.output)
    } else {
        plan.folder("-o", &a.output)
    }
    .check()?;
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
    if io::extension(&a.output) != "npy" && rig.output_kind() != crate::rig::OutputKind::Vertices {
        bail!(
            "a {} rig has no vertices: write its outputs to a .npy file",
            rig.framework()
        );
    }
    // Streamed: a long table never holds all its frames' geometry at once.
    io::sequence::write_geometry_stream(
        &a.output,
        table.n_frames(),
        rig.n_outputs(),
        rig.topology(),
        &|k| rig.eval(&table.frames[k], theta),
    )?;
    println!(
        "wrote {} frames of {} vertices to {}",
        table.n_frames(),
        rig.n_points(),
        a.output.display()
    );
    Ok(())
}

/// The rig to export as a [`BlendshapeRig`]: a blendshape rig as it is; another rig with
/// vertex outputs (a skinned joint rig, a PCA rig) as its per-control poses — neutral R(0; θ)
/// and one shape R(e_j; θ) − R(0; θ) per control — which reproduce it exactly only at the
/// neutral and at each single control at 1 (combinations and joint rotations are nonlinear).
fn exportable(file: &RigFile, path: &Path) -> anyhow::Result<(BlendshapeRig, bool)> {
    let rig = match &file.rig {
        AnyRig::Blendshape(b) => return Ok((b.clone(), false)),
        other => other.as_rig(),
    };
    if rig.output_kind() != crate::rig::OutputKind::Vertices {
        bail!(
            "{}: export is not supported for a {} rig whose outputs are not vertices (a joint rig with DOF output: make one with `rig synth-joint --output vertices`, or write its outputs with `rig eval -o OUT.npy`)",
            path.display(),
            rig.framework()
        );
    }
    if rig.is_affine_in_c() {
        return Ok((io::gltf::affine_as_blendshape(rig)?, false));
    }
    Ok((io::gltf::poses_as_blendshape(rig)?, true))
}

fn export(a: ExportArgs) -> anyhow::Result<()> {
    if let Some(m) = a.fps.and_then(io::fps_problem) {
        bail!("--fps {m}");
    }
    let plan = io::OutputPlan::new()
        .input("RIG", &a.rig)
        .input_opt("--animation", a.animation.as_ref());
    if io::extension(&a.output).is_empty() {
        plan.folder("-o", &a.output)
    } else {
        plan.output("-o", &a.output)
    }
    .check()?;
    let file = RigFile::load(&a.rig)?;
    let (rig, posed) = exportable(&file, &a.rig)?;
    if posed {
        eprintln!(
            "note: a {} rig is exported as its per-control poses (neutral + R(e_j) − R(0) per control): exact at each single control, not for combinations",
            file.rig.framework()
        );
    }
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
    io::OutputPlan::new()
        .input("RIG", &a.rig)
        .input("--neutral", &a.neutral)
        .output("-o", &a.output)
        .check()?;
    let warp = match a.warp.as_deref() {
        None | Some("none") => crate::fit::Warp::None,
        Some("rbf") => crate::fit::Warp::Rbf,
        Some(w) => bail!("--warp {w}: unknown warp; expected `rbf` or `none`"),
    };
    let mut file = RigFile::load(&a.rig)?;
    let mesh = io::read_mesh(&a.neutral)?;
    {
        let r = file.rig.as_rig();
        let size = io::robust_box(&r.rest(r.params())).map_or(0.0, |b| b.1);
        io::check_not_collapsed(&a.neutral, "the neutral", &mesh.positions, size)?;
        io::check_magnitude(
            &a.neutral,
            "the neutral",
            &mesh.positions,
            &r.rest(r.params()),
        )?;
    }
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

fn meta_for(source: String) -> RigMeta {
    RigMeta {
        units: "unknown".into(),
        provenance: io::rigfile::Provenance {
            source: Some(source),
            command: Some(command_line()),
            facecal_version: String::new(),
        },
        ..Default::default()
    }
}

fn synth_joint(a: SynthJointArgs) -> anyhow::Result<()> {
    use crate::rig::JointOutput;
    use crate::synth::joint::{synth_joint_rig, SynthJointOptions};
    let output = match a.output_kind.as_str() {
        "dofs" => JointOutput::Dofs,
        "vertices" => JointOutput::Vertices,
        other => bail!("--output {other}: expected `dofs` or `vertices`"),
    };
    let mut opts = if a.metahuman_scale {
        let mut o = SynthJointOptions::metahuman_scale();
        o.with_mesh = output == JointOutput::Vertices;
        o
    } else {
        SynthJointOptions::small(a.seed)
    };
    opts.seed = a.seed;
    let t0 = std::time::Instant::now();
    let mut rig = synth_joint_rig(opts)?;
    rig.set_output(output)?;
    rig.scale_units(a.unit_scale)?;
    let secs = t0.elapsed().as_secs_f64();
    let summary = serde_json::json!({
        "output": a.out,
        "controls": rig.n_controls(),
        "primary": rig.n_primary(),
        "tweakers": rig.n_tweakers(),
        "psd_controls": rig.n_psd(),
        "joints": rig.n_joints(),
        "dofs": rig.rest_dofs().len(),
        "nonzeros": rig.nnz(),
        "vertices": rig.n_vertices(),
        "rig_outputs": rig.n_outputs(),
        "output_kind": a.output_kind,
        "seconds": secs,
    });
    let mut meta = meta_for(format!(
        "facecal synthetic joint rig ({}, seed {})",
        if a.metahuman_scale {
            "MetaHuman scale"
        } else {
            "small"
        },
        a.seed
    ));
    if a.unit_scale == 10.0 {
        meta.units = "cm".into();
    }
    let file = RigFile::new(rig, meta);
    file.save(&a.out)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    } else {
        println!(
            "wrote {}: joint rig, {} controls ({} primary + {} tweakers), {} PSD controls, {} joints × 9 = {} DOFs, {} nonzeros, {} skinned vertices; outputs {} ({}) in {:.2} s",
            a.out.display(),
            summary["controls"],
            summary["primary"],
            summary["tweakers"],
            summary["psd_controls"],
            summary["joints"],
            summary["dofs"],
            summary["nonzeros"],
            summary["vertices"],
            summary["rig_outputs"],
            a.output_kind,
            secs
        );
    }
    Ok(())
}

/// `<dir>/<stem><suffix>` next to `model`.
fn sibling(model: &Path, suffix: &str) -> PathBuf {
    let stem = model.file_stem().unwrap_or_default().to_string_lossy();
    model.with_file_name(format!("{stem}{suffix}"))
}

fn synth_flame(a: SynthFlameArgs) -> anyhow::Result<()> {
    use crate::io::flame::write_flame_npz;
    use crate::synth::flame::{synth_flame, synth_semantic_map};
    use crate::synth::joint::{METAHUMAN_CONTROLS, METAHUMAN_N_PRIMARY};
    if io::extension(&a.output) != "npz" {
        bail!("{}: expected a .npz output path", a.output.display());
    }
    if a.vertices < 100 {
        bail!("--vertices {}: expected at least 100", a.vertices);
    }
    if a.controls == 0 {
        bail!("--controls 0: expected at least one semantic control");
    }
    let map_path = a
        .semantic_map_out
        .clone()
        .unwrap_or_else(|| sibling(&a.output, "_map.npy"));
    let names_path = a
        .names_out
        .clone()
        .unwrap_or_else(|| sibling(&a.output, "_controls.txt"));
    if io::extension(&map_path) != "npy" {
        bail!(
            "{}: the semantic map is written as .npy",
            map_path.display()
        );
    }
    io::OutputPlan::new()
        .output("-o", &a.output)
        .output("--semantic-map-out", &map_path)
        .output("--names-out", &names_path)
        .check()?;
    let names: Vec<String> = (0..a.controls)
        .map(|k| {
            if k < METAHUMAN_N_PRIMARY {
                METAHUMAN_CONTROLS[k].to_string()
            } else {
                format!("extra{}", k - METAHUMAN_N_PRIMARY)
            }
        })
        .collect();
    let model = synth_flame(a.seed, a.vertices, a.shape_dims, a.expr_dims);
    let b = synth_semantic_map(&names, a.expr_dims, a.seed.wrapping_add(1));
    write_flame_npz(&a.output, &model)?;
    let (rows, cols) = (b.nrows(), b.ncols());
    let flat: Vec<f64> = (0..rows)
        .flat_map(|r| (0..cols).map(move |c| (r, c)))
        .map(|(r, c)| b[(r, c)])
        .collect();
    io::npy::write_npy_f64(&map_path, &[rows, cols], &flat)?;
    let text = names.join("\n") + "\n";
    io::atomic_write(&names_path, |w| {
        std::io::Write::write_all(w, text.as_bytes()).map_err(|e| crate::Error::io(&names_path, e))
    })?;
    println!(
        "wrote {} (synthetic FLAME-structured model: {} vertices, {} faces, {} shape + {} expression directions, {} joints), {} (semantic map {rows} × {cols}), {} ({} control names)",
        a.output.display(),
        model.n_vertices(),
        model.faces.len(),
        a.shape_dims,
        a.expr_dims,
        model.n_joints(),
        map_path.display(),
        names_path.display(),
        names.len()
    );
    println!(
        "import it: facecal rig import {} --semantic-map {} --control-names {}{} -o RIG",
        a.output.display(),
        map_path.display(),
        names_path.display(),
        if (a.shape_dims + a.expr_dims >= 300 && a.shape_dims == 300)
            || (a.shape_dims + a.expr_dims < 300 && a.shape_dims == 0)
        {
            String::new()
        } else {
            format!(" --shape-dims {}", a.shape_dims)
        }
    );
    Ok(())
}

fn import_flame(a: ImportArgs) -> anyhow::Result<()> {
    use crate::io::flame::{read_flame_inputs, FlameInputs, FlameSources};
    use crate::rig::{PcaParams, PcaRig};
    let (Some(map_path), Some(names_path)) = (&a.semantic_map, &a.control_names) else {
        bail!(
            "{}: importing a FLAME-structured model needs --semantic-map B.npy ((K+3) × n) and --control-names NAMES.txt (n lines)",
            a.src.display()
        );
    };
    if a.neutral.is_some() || a.controls.is_some() || !a.exclude.is_empty() {
        bail!("--neutral, --controls and --exclude apply to OBJ folders, not to an .npz model");
    }
    let kind = match a.theta.as_str() {
        "expr" => PcaParams::Expr,
        "map" => PcaParams::Map,
        "both" => PcaParams::Both,
        other => bail!("--theta {other}: expected `expr`, `map` or `both`"),
    };
    let Some(to_cm) = crate::rig::units::cm_per_unit(&a.model_units) else {
        bail!(
            "--model-units {}: expected `m`, `cm` or `mm`",
            a.model_units
        );
    };
    let t0 = std::time::Instant::now();
    let FlameInputs {
        model,
        names,
        map,
        offset,
        beta,
    } = read_flame_inputs(&FlameSources {
        model: &a.src,
        shape_dims: a.shape_dims,
        cm_per_unit: to_cm,
        semantic_map: map_path,
        control_names: names_path,
        offset: a.offset.as_deref(),
        identity: a.identity.as_deref(),
    })?;
    let rows = map.nrows();
    let rig = PcaRig::from_flame(&model, &map, offset.as_deref(), names, &beta, kind)
        .with_context(|| format!("building the semantic PCA rig from {}", a.src.display()))?;
    let mut meta = meta_for(a.src.display().to_string());
    meta.units = "cm".into();
    let file = RigFile::new(rig, meta);
    file.save(&a.output)?;
    let secs = t0.elapsed().as_secs_f64();
    let rig = file.rig.as_rig();
    if a.json {
        let v = serde_json::json!({
            "output": a.output,
            "framework": "pca",
            "vertices": rig.n_points(),
            "faces": rig.topology().map_or(0, |t| t.n_faces()),
            "controls": rig.control_names(),
            "expression_coefficients": rows - 3,
            "parameters": rig.n_params(),
            "theta": a.theta,
            "seconds": secs,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "imported a semantic PCA rig from {}: {} vertices, {} controls, K = {} expression coefficients, θ = {} ({} parameters) in {:.2} s; wrote {}",
            a.src.display(),
            rig.n_points(),
            rig.n_controls(),
            rows - 3,
            a.theta,
            rig.n_params(),
            secs,
            a.output.display()
        );
    }
    Ok(())
}
