//! `rig import`: a blendshape rig from an OBJ blendshape folder or a glTF 2.0 file with morph
//! targets.
//!
//! OBJ folder: a neutral OBJ plus one OBJ per control, all with the neutral's vertex order.
//! - neutral: `--neutral`, else `generic_neutral_mesh.obj` (ICT-FaceKit), else `neutral.obj`;
//! - controls: `--controls`, else `facecal_controls.json` (written by `rig export`), else
//!   `vertex_indices.json`'s `"expressions"` (ICT) followed by any other shape OBJ of the folder
//!   not listed there, else every other `*.obj` in natural order; files that look like
//!   identities (`identity*.obj`) are never shapes; `--exclude` drops controls;
//! - every shape must have the neutral's vertex count, and its face list (when it has one)
//!   must equal the neutral's;
//! - deltas are stored sparse: vertices whose delta is exactly zero are dropped (lossless).
//!
//! Files are parsed in parallel (rayon); the result does not depend on the thread count.

use crate::error::{Error, Result};
use crate::io::{extension, obj};
use crate::rig::{BlendshapeRig, Rig, RigExt, Shape, Topology};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Instant;

/// Options of [`import_rig`].
#[derive(Clone, Debug, Default)]
pub struct ImportOptions {
    /// Neutral OBJ (absolute, or relative to the current directory or to the folder).
    pub neutral: Option<PathBuf>,
    /// Control names (one `<name>.obj` each), overriding the folder's own list.
    pub controls: Option<Vec<String>>,
    /// Controls to drop.
    pub exclude: Vec<String>,
    /// A person's neutral (same topology) replacing the rig's neutral.
    pub identity: Option<PathBuf>,
    /// Draw a progress bar on stderr (only when stderr is a terminal and import takes > 1 s).
    pub progress: bool,
    /// glTF: the mesh to read (a mesh or node name; default: the mesh whose morph targets
    /// move the most vertices, never an eye).
    pub mesh: Option<String>,
    /// The source's length unit (`m`, `cm` or `mm`), overriding what the format says (glTF:
    /// metres by its spec; an OBJ folder: cm for ICT-FaceKit, else unknown). A source in m or
    /// mm is converted to cm.
    pub units: Option<String>,
}

/// Rig vertices are stored in this unit whenever the source's unit is known: the unit the
/// pipeline's length defaults (tracker L1 weight, noise levels relative to a 15 cm face) are
/// tuned in.
pub const RIG_UNIT: &str = "cm";

/// What an import found, for the command's summary.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct ImportReport {
    /// "obj-folder" or "gltf".
    pub source_format: String,
    /// Neutral file used.
    pub neutral: Option<PathBuf>,
    /// Where the control names came from.
    pub controls_from: String,
    /// Shape files found in the folder beyond the listed names, included as controls.
    pub extra_controls: Vec<String>,
    /// Controls dropped by `exclude`.
    pub excluded: Vec<String>,
    /// Files skipped because they look like identities.
    pub skipped_identities: Vec<String>,
    /// Units of the rig's geometry (after any conversion).
    pub units: String,
    /// The source's unit, when known (glTF: `m`), and how it was known.
    pub source_units: Option<String>,
    /// Factor applied to every length (source unit → `units`); 1 when nothing was converted.
    pub scale: f64,
    /// glTF: the mesh, node, vertex map and extensions read.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gltf: Option<crate::io::gltf::read::GltfSource>,
    /// What was ignored, assumed or converted.
    pub notes: Vec<String>,
    /// The landmark set the source ships (ICT-FaceKit: the 68 of `vertex_indices.json`'s
    /// `idx_to_landmark_verts`, rigid ones from `idx_to_rigid_landmark_idx`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub landmarks: Option<crate::rig::LandmarkSet>,
}

/// Imports a rig from `src` (an OBJ folder, or a `.gltf`/`.glb` file).
pub fn import_rig(src: &Path, opts: &ImportOptions) -> Result<(BlendshapeRig, ImportReport)> {
    if !src.exists() {
        return Err(Error::io(
            src,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or directory"),
        ));
    }
    let (mut rig, mut report) = if src.is_dir() {
        import_obj_folder(src, opts)?
    } else {
        match extension(src).as_str() {
            "gltf" | "glb" => {
                if opts.neutral.is_some() || opts.controls.is_some() {
                    return Err(Error::invalid(
                        "--neutral and --controls apply to OBJ folders; a glTF file names its own targets",
                    ));
                }
                let bytes = crate::files::read(src)?;
                let (mut r, g) = crate::io::gltf::read::parse_gltf(
                    src,
                    &bytes,
                    src.parent(),
                    &crate::io::gltf::read::GltfReadOptions {
                        mesh: opts.mesh.clone(),
                    },
                )?;
                let excluded = apply_exclude_gltf(&mut r, &opts.exclude, src)?;
                // glTF lengths are metres (glTF 2.0, 3.4); a facecal export of a rig of
                // unknown unit carries that rig's own lengths.
                let (units, source_units) = if g.units_unknown() {
                    ("unknown".to_string(), None)
                } else {
                    (
                        "m".to_string(),
                        Some("m (glTF 2.0 lengths are metres)".to_string()),
                    )
                };
                let mut notes = g.notes.clone();
                if !g.ignored_extensions.is_empty() {
                    notes.push(format!(
                        "extensions ignored (facecal reads geometry and morph targets only): {}",
                        g.ignored_extensions.join(", ")
                    ));
                }
                (
                    r,
                    ImportReport {
                        source_format: "gltf".into(),
                        controls_from: "glTF morph targets".into(),
                        excluded,
                        units,
                        source_units,
                        notes,
                        gltf: Some(g),
                        ..Default::default()
                    },
                )
            }
            other => {
                return Err(Error::parse(
                    src,
                    None,
                    format!("cannot import `.{other}`: expected a folder of OBJ blendshapes, a .gltf or a .glb file"),
                ))
            }
        }
    };
    if let Some(m) = crate::rig::control_name_problem(rig.control_names()) {
        return Err(Error::parse(src, None, m));
    }
    if let Some(id) = &opts.identity {
        let m = obj::read_obj(id)?;
        check_same_mesh(id, &m, rig.n_vertices(), rig.topology())?;
        rig.set_neutral(m.positions)?;
        report.neutral = Some(id.clone());
    }
    if let Some(u) = &opts.units {
        if crate::rig::units::cm_per_unit(u).is_none() {
            return Err(Error::invalid(format!(
                "--units {u}: expected `m`, `cm` or `mm`"
            )));
        }
        report.units = u.clone();
        report.source_units = Some(format!("{u} (--units)"));
    }
    report.scale = 1.0;
    if let Some(f) = crate::rig::units::cm_per_unit(&report.units) {
        if f != 1.0 {
            scale_rig(&mut rig, f)?;
            report.notes.push(format!(
                "lengths converted from {} to {RIG_UNIT} (×{f}), the unit of the pipeline's length defaults",
                report.units
            ));
            tracing::info!(
                "{}: lengths converted from {} to {RIG_UNIT} (×{f})",
                src.display(),
                report.units
            );
        }
        report.scale = f;
        report.units = RIG_UNIT.into();
    }
    // A known unit sets the rig's length scale (crate::rig::units); else the geometry's size.
    rig.inputs_mut()
        .set_length_scale(crate::rig::units::scale_of_unit(&report.units));
    Ok((rig, report))
}

/// Multiplies every length of a blendshape rig (neutral and deltas) by `f` (a change of
/// length unit: a length scale set from the old unit follows it).
pub fn scale_rig(rig: &mut BlendshapeRig, f: f64) -> Result<()> {
    rig.inputs_mut().change_unit("blendshape rig", f)?;
    let neutral: Vec<f64> = rig.neutral().iter().map(|x| x * f).collect();
    rig.set_neutral(neutral)?;
    let theta: Vec<f64> = rig.params().iter().map(|x| x * f).collect();
    rig.set_params(&theta);
    Ok(())
}

fn apply_exclude_gltf(
    rig: &mut BlendshapeRig,
    exclude: &[String],
    src: &Path,
) -> Result<Vec<String>> {
    if exclude.is_empty() {
        return Ok(Vec::new());
    }
    let names = rig.control_names().to_vec();
    check_known(exclude, &names, "--exclude", src)?;
    let keep: Vec<usize> = (0..names.len())
        .filter(|&j| !exclude.contains(&names[j]))
        .collect();
    let shapes = keep
        .iter()
        .map(|&j| Shape {
            name: names[j].clone(),
            support: rig.column_support(j).map(<[u32]>::to_vec),
            deltas: rig.params()[rig.column_range(j)].to_vec(),
        })
        .collect();
    let mut r = BlendshapeRig::new(rig.neutral().to_vec(), shapes)?;
    r.set_topology(rig.topology().cloned());
    *rig = r;
    Ok(exclude.to_vec())
}

fn check_known(asked: &[String], known: &[String], option: &str, src: &Path) -> Result<()> {
    for a in asked {
        if !known.contains(a) {
            return Err(Error::invalid(format!(
                "{option}: `{a}` is not a control of {}; known controls: {}",
                src.display(),
                known.join(", ")
            )));
        }
    }
    Ok(())
}

fn file_stem(p: &Path) -> String {
    p.file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn looks_like_identity(stem: &str) -> bool {
    stem.to_ascii_lowercase().starts_with("identity")
}

/// Names of the control list files an exported folder / ICT folder carries.
pub const CONTROLS_FILE: &str = "facecal_controls.json";

#[derive(serde::Serialize, serde::Deserialize)]
pub(crate) struct ControlsFile {
    pub controls: Vec<String>,
    #[serde(default)]
    pub bounds: Option<Vec<[Option<f64>; 2]>>,
    #[serde(default)]
    pub units: Option<String>,
}

fn import_obj_folder(dir: &Path, opts: &ImportOptions) -> Result<(BlendshapeRig, ImportReport)> {
    let mut report = ImportReport {
        source_format: "obj-folder".into(),
        ..Default::default()
    };
    let objs = crate::io::sequence::obj_files(dir)?;
    if objs.is_empty() {
        return Err(Error::parse(
            dir,
            None,
            "holds no .obj file; expected a neutral OBJ and one OBJ per control",
        ));
    }
    let neutral_path = neutral_of(dir, opts)?;
    let candidates = shape_candidates(&objs, &neutral_path, &mut report)?;
    let find = |name: &str, listed_in: &str| -> Result<PathBuf> {
        candidates
            .iter()
            .find(|(s, _)| s == name)
            .map(|(_, p)| p.clone())
            .ok_or_else(|| {
                Error::parse(
                    dir,
                    None,
                    format!(
                        "control `{name}` ({listed_in}) has no file `{name}.obj` in the folder"
                    ),
                )
            })
    };
    let (mut names, mut bounds) = folder_controls(dir, opts, &candidates, &mut report)?;
    {
        let mut seen = std::collections::HashSet::new();
        for n in &names {
            if !seen.insert(n.as_str()) {
                return Err(Error::invalid(format!(
                    "control `{n}` is listed twice ({}); control names must be unique",
                    report.controls_from
                )));
            }
        }
    }
    check_known(&opts.exclude, &names, "--exclude", dir)?;
    let keep: Vec<bool> = names.iter().map(|n| !opts.exclude.contains(n)).collect();
    if let Some(b) = &mut bounds {
        if b.len() != names.len() {
            return Err(Error::parse(
                dir.join(CONTROLS_FILE),
                None,
                format!(
                    "field `bounds` has {} entries; expected {}",
                    b.len(),
                    names.len()
                ),
            ));
        }
        let mut k = 0;
        b.retain(|_| {
            k += 1;
            keep[k - 1]
        });
    }
    report.excluded = opts.exclude.clone();
    report.extra_controls.retain(|n| !opts.exclude.contains(n));
    names.retain(|n| !opts.exclude.contains(n));
    if names.is_empty() {
        return Err(Error::parse(
            dir,
            None,
            "has no control shape (only a neutral); expected one OBJ per control",
        ));
    }
    let mut paths = Vec::with_capacity(names.len() + 1);
    paths.push(neutral_path.clone());
    for n in &names {
        paths.push(find(n, &report.controls_from)?);
    }
    let mut rig = read_shapes(&names, &paths, opts.progress)?;
    if let Some(b) = bounds {
        rig.set_bounds(
            b.iter()
                .map(|[l, h]| (l.unwrap_or(f64::NEG_INFINITY), h.unwrap_or(f64::INFINITY)))
                .collect(),
        )?;
    }
    if report.units.is_empty() {
        report.units = if dir.join("vertex_indices.json").is_file() {
            "cm".into()
        } else {
            "unknown".into()
        };
    }
    if dir.join("vertex_indices.json").is_file() {
        report.landmarks = vertex_indices_landmarks(&dir.join("vertex_indices.json"))?;
        if let Some(l) = &report.landmarks {
            l.check(
                rig.n_points(),
                &dir.join("vertex_indices.json").display().to_string(),
            )?;
        }
    }
    report.neutral = Some(neutral_path);
    Ok((rig, report))
}

/// The folder's neutral OBJ: `--neutral` (a path, or a file in the folder), else
/// `generic_neutral_mesh.obj` or `neutral.obj`.
fn neutral_of(dir: &Path, opts: &ImportOptions) -> Result<PathBuf> {
    Ok(match &opts.neutral {
        Some(p) if p.exists() => p.clone(),
        Some(p) if dir.join(p).exists() => dir.join(p),
        Some(p) => {
            return Err(Error::io(
                p,
                std::io::Error::new(std::io::ErrorKind::NotFound, "--neutral: no such file"),
            ))
        }
        None => ["generic_neutral_mesh.obj", "neutral.obj"]
            .iter()
            .map(|n| dir.join(n))
            .find(|p| p.is_file())
            .ok_or_else(|| {
                Error::parse(
                    dir,
                    None,
                    "has no `generic_neutral_mesh.obj` or `neutral.obj`; name the neutral with --neutral FILE",
                )
            })?,
    })
}

/// Candidate shape files (stem, path): every OBJ but the neutral that is not an identity
/// (those go into `report.skipped_identities`).
fn shape_candidates(
    objs: &[PathBuf],
    neutral_path: &Path,
    report: &mut ImportReport,
) -> Result<Vec<(String, PathBuf)>> {
    let neutral_canon =
        std::fs::canonicalize(neutral_path).map_err(|e| Error::io(neutral_path, e))?;
    let mut candidates: Vec<(String, PathBuf)> = Vec::new();
    for p in objs {
        if std::fs::canonicalize(p).ok().as_ref() == Some(&neutral_canon) {
            continue;
        }
        let stem = file_stem(p);
        if looks_like_identity(&stem) {
            report.skipped_identities.push(stem);
            continue;
        }
        candidates.push((stem, p.clone()));
    }
    Ok(candidates)
}

/// Bounds of the controls from the controls file, [lower, upper] (none: unbounded).
type FileBounds = Option<Vec<[Option<f64>; 2]>>;

/// The control names (and bounds) of a folder: `--controls`, else the controls file, else
/// ICT-FaceKit's `vertex_indices.json` plus the other shape files, else the file names.
/// Where they came from goes into `report`.
fn folder_controls(
    dir: &Path,
    opts: &ImportOptions,
    candidates: &[(String, PathBuf)],
    report: &mut ImportReport,
) -> Result<(Vec<String>, FileBounds)> {
    let mut bounds = None;
    let names: Vec<String> = if let Some(c) = &opts.controls {
        report.controls_from = "--controls".into();
        c.clone()
    } else if dir.join(CONTROLS_FILE).is_file() {
        let p = dir.join(CONTROLS_FILE);
        let text = crate::files::read_to_string(&p)?;
        let cf: ControlsFile = crate::files::json(text.as_bytes()).map_err(|e| {
            Error::parse(
                &p,
                Some(e.line()),
                format!("{e}; expected {{\"controls\": [names]}}"),
            )
        })?;
        report.controls_from = CONTROLS_FILE.into();
        if let Some(u) = &cf.units {
            report.units = u.clone();
        }
        bounds = cf.bounds;
        cf.controls
    } else if dir.join("vertex_indices.json").is_file() {
        let mut names = vertex_indices_expressions(&dir.join("vertex_indices.json"))?;
        for (s, _) in candidates {
            if !names.contains(s) {
                report.extra_controls.push(s.clone());
            }
        }
        names.extend(report.extra_controls.iter().cloned());
        report.controls_from = "vertex_indices.json (\"expressions\") + other shape files".into();
        names
    } else {
        report.controls_from = "file names".into();
        candidates.iter().map(|(s, _)| s.clone()).collect()
    };
    Ok((names, bounds))
}

/// The landmark set of ICT-FaceKit's `vertex_indices.json` (`idx_to_landmark_verts`, and
/// `idx_to_rigid_landmark_idx` as its rigid landmarks), or None without that field.
fn vertex_indices_landmarks(p: &Path) -> Result<Option<crate::rig::LandmarkSet>> {
    let text = crate::files::read_to_string(p)?;
    let v: serde_json::Value = crate::files::json(text.as_bytes())
        .map_err(|e| Error::parse(p, Some(e.line()), format!("not valid JSON: {e}")))?;
    let ints = |field: &str| -> Result<Option<Vec<u32>>> {
        let Some(a) = v.get(field) else {
            return Ok(None);
        };
        let list = a.as_array().ok_or_else(|| {
            Error::parse(
                p,
                None,
                format!("field `{field}` is not an array of indices"),
            )
        })?;
        list.iter()
            .enumerate()
            .map(|(k, x)| {
                x.as_u64()
                    .and_then(|x| u32::try_from(x).ok())
                    .ok_or_else(|| {
                        Error::parse(
                            p,
                            None,
                            format!("field `{field}[{k}]` is {x}; expected an index"),
                        )
                    })
            })
            .collect::<Result<Vec<u32>>>()
            .map(Some)
    };
    let Some(verts) = ints("idx_to_landmark_verts")? else {
        return Ok(None);
    };
    let mut set = crate::rig::LandmarkSet::from_vertices("ict68", &verts);
    set.rigid = ints("idx_to_rigid_landmark_idx")?
        .unwrap_or_default()
        .into_iter()
        .map(|i| i as usize)
        .collect();
    Ok(Some(set))
}

/// The `expressions` array of ICT-FaceKit's `vertex_indices.json`.
fn vertex_indices_expressions(p: &Path) -> Result<Vec<String>> {
    let text = crate::files::read_to_string(p)?;
    let v: serde_json::Value = crate::files::json(text.as_bytes())
        .map_err(|e| Error::parse(p, Some(e.line()), format!("not valid JSON: {e}")))?;
    let list = v
        .get("expressions")
        .and_then(|e| e.as_array())
        .ok_or_else(|| {
            Error::parse(
                p,
                None,
                "has no array field `expressions`; expected the control names",
            )
        })?;
    let mut names = Vec::with_capacity(list.len());
    for (k, e) in list.iter().enumerate() {
        names.push(
            e.as_str()
                .ok_or_else(|| {
                    Error::parse(p, None, format!("field `expressions[{k}]` is not a string"))
                })?
                .to_string(),
        );
    }
    Ok(names)
}

/// The rig of the neutral `paths[0]` and one shape per name (`paths[1..]`), with the
/// neutral's topology; every file is parsed in parallel.
fn read_shapes(names: &[String], paths: &[PathBuf], progress: bool) -> Result<BlendshapeRig> {
    // Parse every file in parallel; order of the results is the order of `paths`.
    let meshes = read_all(paths, progress);
    let mut it = meshes.into_iter();
    let neutral = it
        .next()
        .unwrap_or_else(|| Err(Error::invalid("no neutral")))?;
    let nv = neutral.n_vertices();
    let shapes: Vec<Shape> = names
        .iter()
        .zip(paths[1..].iter())
        .zip(it)
        .map(|((name, p), m)| {
            let m = m?;
            check_same_mesh(p, &m, nv, neutral.topology.as_ref())?;
            let d: Vec<f64> = m
                .positions
                .iter()
                .zip(&neutral.positions)
                .map(|(a, b)| a - b)
                .collect();
            Ok(Shape::from_dense(name.clone(), &d, Some(0.0)))
        })
        .collect::<Result<_>>()?;
    let mut rig = BlendshapeRig::new(neutral.positions, shapes)?;
    rig.set_topology(neutral.topology);
    Ok(rig)
}

/// Checks that a mesh matches a rig's vertex count and (when both have faces) face list.
fn check_same_mesh(path: &Path, m: &obj::Mesh, nv: usize, topo: Option<&Topology>) -> Result<()> {
    if m.n_vertices() != nv {
        return Err(Error::parse(
            path,
            None,
            format!(
                "has {} vertices; expected {nv} (the neutral's, same vertex order)",
                m.n_vertices()
            ),
        ));
    }
    if let (Some(a), Some(b)) = (m.topology.as_ref(), topo) {
        if a.faces.len() != b.faces.len() {
            return Err(Error::parse(
                path,
                None,
                format!(
                    "has {} faces; expected {} (the neutral's face list)",
                    a.faces.len(),
                    b.faces.len()
                ),
            ));
        }
        if let Some(k) = a.faces.iter().zip(&b.faces).position(|(x, y)| x != y) {
            return Err(Error::parse(
                path,
                None,
                format!(
                    "face {} is {:?}; expected the neutral's {:?} (same face list)",
                    k + 1,
                    a.faces[k].iter().map(|v| v + 1).collect::<Vec<_>>(),
                    b.faces[k].iter().map(|v| v + 1).collect::<Vec<_>>()
                ),
            ));
        }
    }
    Ok(())
}

/// Reads OBJ files in parallel, in order, with a delayed progress bar.
fn read_all(paths: &[PathBuf], progress: bool) -> Vec<Result<obj::Mesh>> {
    let start = Instant::now();
    let bar = indicatif::ProgressBar::hidden();
    bar.set_length(paths.len() as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "importing {bar:30} {pos}/{len} OBJ files ({elapsed})",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let shown = AtomicBool::new(false);
    let done = AtomicUsize::new(0);
    let out = paths
        .par_iter()
        .map(|p| {
            let r = obj::read_obj(p);
            done.fetch_add(1, Ordering::Relaxed);
            if progress
                && start.elapsed().as_secs_f64() > 1.0
                && !shown.swap(true, Ordering::Relaxed)
            {
                // Hidden automatically when stderr is not a terminal.
                bar.set_draw_target(indicatif::ProgressDrawTarget::stderr());
            }
            bar.set_position(done.load(Ordering::Relaxed) as u64);
            r
        })
        .collect();
    bar.finish_and_clear();
    out
}
