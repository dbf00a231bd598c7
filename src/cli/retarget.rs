//! `facecal retarget`: drive a target rig with tracked controls (library:
//! [`crate::retarget`]); write a glTF animation, an OBJ folder or the retargeted controls.

use crate::io::{self, controls::read_controls_raw, ControlTable, RigFile};
use crate::retarget::{retarget, ControlMap};
use crate::rig::RigExt;
use anyhow::bail;
use clap::Args;
use rayon::prelude::*;
use std::path::PathBuf;

/// Arguments of `facecal retarget`.
#[derive(Args, Debug)]
pub struct RetargetArgs {
    /// Tracked controls (.csv / .json; .npy needs --source-rig).
    #[arg(long)]
    pub controls: PathBuf,
    /// The target rig.
    #[arg(long)]
    pub rig: PathBuf,
    /// Output: anim.glb / anim.gltf (mesh + morph targets + animation), a folder (one OBJ per
    /// frame), or a control table (.csv / .json / .npy).
    #[arg(short, long)]
    pub output: PathBuf,
    /// TOML map `[map] source = "target"` (default: same names).
    #[arg(long)]
    pub map: Option<PathBuf>,
    /// The rig the controls were tracked with: checks the names and the framework.
    #[arg(long)]
    pub source_rig: Option<PathBuf>,
    /// Frames per second of a glTF animation (default: the table's, else 30).
    #[arg(long)]
    pub fps: Option<f64>,
    /// Print the summary as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `facecal retarget`.
pub fn run(a: RetargetArgs) -> anyhow::Result<()> {
    let plan = io::OutputPlan::new()
        .input("--controls", &a.controls)
        .input("--rig", &a.rig)
        .input_opt("--map", a.map.as_ref())
        .input_opt("--source-rig", a.source_rig.as_ref());
    if io::extension(&a.output).is_empty() {
        plan.folder("-o", &a.output)
    } else {
        plan.output("-o", &a.output)
    }
    .check()?;
    let ext = io::extension(&a.output);
    if !matches!(ext.as_str(), "" | "glb" | "gltf" | "csv" | "json" | "npy") {
        bail!(
            "{}: unknown output format `.{ext}`; expected .glb, .gltf, .csv, .json, .npy or a folder",
            a.output.display()
        );
    }
    if let Some(m) = a.fps.and_then(io::fps_problem) {
        bail!("--fps {m}");
    }
    let source = match &a.source_rig {
        Some(p) => Some(RigFile::load(p)?),
        None => None,
    };
    let source_rig = source.as_ref().map(|s| s.rig.as_rig());
    let table: ControlTable = match source_rig {
        // With the source rig, names are checked against it (unknown column = error).
        Some(r) => {
            let raw = read_controls_raw(&a.controls, Some(r.control_names()))?;
            io::read_controls(&a.controls, r.control_names())?;
            raw
        }
        None => read_controls_raw(&a.controls, None)?,
    };
    if table.n_frames() == 0 {
        bail!(
            "{}: holds no frame; expected one row of controls per frame",
            a.controls.display()
        );
    }
    let map = match &a.map {
        Some(p) => Some(ControlMap::load(p)?),
        None => None,
    };
    let target = RigFile::load(&a.rig)?;
    if matches!(ext.as_str(), "glb" | "gltf") {
        if let Some(asset) = io::gltf::original::OriginalAsset::from_meta(&target.meta) {
            io::gltf::original::check_output(&asset, &a.output)?;
        }
    }
    let rig = target.rig.as_rig();
    let (frames, report) = retarget(
        &table.names,
        &table.frames,
        rig,
        map.as_ref(),
        source_rig.map(|r| r.framework()),
    )
    .map_err(|e| {
        anyhow::anyhow!(
            "{e} (controls {}, target rig {})",
            a.controls.display(),
            a.rig.display()
        )
    })?;
    let fps = a.fps.or(table.fps).unwrap_or(30.0);
    write_output(&a, &target, &frames, &table, fps)?;
    if !report.aliased.is_empty() {
        tracing::info!(
            "ARKit names mapped automatically: {}",
            alias_map(&report.aliased)
        );
    }
    if a.json {
        let v = serde_json::json!({
            "output": a.output,
            "frames": frames.len(),
            "fps": fps,
            "report": report,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "retargeted {} frames of {} controls onto {} ({} target controls, {} undriven{}) → {}",
            frames.len(),
            table.names.len(),
            a.rig.display(),
            rig.n_controls(),
            report.undriven.len(),
            if report.clamped > 0 {
                format!(", {} values clamped to the bounds", report.clamped)
            } else {
                String::new()
            },
            a.output.display()
        );
        if !report.aliased.is_empty() {
            println!(
                "ARKit names mapped automatically ({} routes): {}",
                report.aliased.len(),
                alias_map(&report.aliased)
            );
        }
    }
    Ok(())
}

/// Writes the retargeted `frames` to `-o`: a glTF animation (into the original asset when
/// there is one), a control table, or one OBJ per frame.
fn write_output(
    a: &RetargetArgs,
    target: &RigFile,
    frames: &[Vec<f64>],
    table: &ControlTable,
    fps: f64,
) -> anyhow::Result<()> {
    let rig = target.rig.as_rig();
    match io::extension(&a.output).as_str() {
        "glb" | "gltf" => {
            let anim = io::gltf::GltfAnimation {
                frames,
                fps,
                interpolation: io::gltf::Interpolation::Linear,
            };
            if let Some(o) = io::gltf::write_gltf_animation(&a.output, target, rig.params(), &anim)?
            {
                println!(
                    "the animation drives node {} of the original asset {} (every mesh, material and node kept)",
                    o.node_index,
                    o.path.display()
                );
            }
        }
        "csv" | "json" | "npy" => {
            let mut t = ControlTable::new(rig.control_names().to_vec(), frames.to_vec());
            t.frame_ids = table.frame_ids.clone();
            t.fps = a.fps.or(table.fps);
            io::write_controls(&a.output, &t)?;
        }
        _ => {
            if rig.output_kind() != crate::rig::OutputKind::Vertices {
                bail!(
                    "the target is a {} rig without vertices: write the controls (.csv) instead",
                    rig.framework()
                );
            }
            let theta = rig.params();
            let geo: Vec<Vec<f64>> = frames.par_iter().map(|c| rig.eval(c, theta)).collect();
            io::write_geometry_sequence(&a.output, &geo, rig.topology())?;
        }
    }
    Ok(())
}

/// The automatic ARKit map as printed: `source → target`, with the weight when it is not 1.
fn alias_map(aliased: &[(String, String, f64)]) -> String {
    aliased
        .iter()
        .map(|(s, t, w)| {
            if *w == 1.0 {
                format!("{s} → {t}")
            } else {
                format!("{s} → {t} (×{w})")
            }
        })
        .collect::<Vec<_>>()
        .join(", ")
}
