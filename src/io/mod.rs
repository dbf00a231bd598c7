//! File formats: OBJ meshes and blendshape folders, glTF 2.0, `.npy`/`.npz` arrays, control
//! tables (CSV / JSON / `.npy`), mesh sequences, and the versioned `.rig` file.
//!
//! Conventions shared by every reader and writer here:
//! - errors name the file, the line / field / column, and what was expected
//!   ([`crate::Error::Parse`]); no reader panics on bad input;
//! - every output is written atomically ([`atomic_write`]: a temporary file in the same
//!   directory, then a rename), so a failure never leaves a partial output behind;
//! - a command checks all its outputs against all its inputs and each other before it writes
//!   anything ([`OutputPlan`]).
//!
//! User documentation of the formats: `docs/formats.md`.

pub mod controls;
pub mod flame;
pub mod gltf;
pub mod import;
pub mod landmarks;
pub mod npy;
pub mod obj;
pub mod rigfile;
pub mod sequence;

pub use controls::{read_controls, write_controls, ControlTable};

pub use import::{import_rig, ImportOptions, ImportReport};
pub use npy::{read_array, write_npy_f64, Array};
pub use obj::{write_obj, Mesh};
pub use rigfile::{AnyRig, RigFile, RigMeta};
pub use sequence::{read_geometry_sequence, read_mesh, write_geometry_sequence};

use crate::error::{Error, Result};
use std::cmp::Ordering;
use std::fs;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering as AtomicOrdering};

static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// A fresh sibling path of `path` for a temporary file or folder (same directory, so that the
/// final rename stays on one file system and is atomic).
fn temp_sibling(path: &Path) -> PathBuf {
    let dir = parent_dir(path);
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "out".into());
    let k = TMP_COUNTER.fetch_add(1, AtomicOrdering::Relaxed);
    dir.join(format!(".{name}.{}.{k}.tmp", std::process::id()))
}

/// Frame rates an animation may have (frames per second): outside them the key times of a
/// glTF animation (f32 seconds) stop being finite or increasing.
pub const FPS_RANGE: (f64, f64) = (1e-3, 1e4);

/// Why `fps` cannot be an animation's frame rate (None: it can): not a number in
/// [`FPS_RANGE`].
pub fn fps_problem(fps: f64) -> Option<String> {
    let (lo, hi) = FPS_RANGE;
    let shown = crate::error::shown(fps);
    (!(lo..=hi).contains(&fps))
        .then(|| format!("{shown} frames per second; expected a frame rate from {lo} to {hi}"))
}

/// The directory holding `path` (`.` for a bare file name).
fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// Writes a file atomically: `write` fills a buffered temporary file in the same directory,
/// which is renamed onto `path` only when `write` succeeded. On any error the temporary file
/// is removed and `path` is left as it was (absent, or its previous content).
pub fn atomic_write<F>(path: &Path, write: F) -> Result<()>
where
    F: FnOnce(&mut BufWriter<fs::File>) -> Result<()>,
{
    check_writable(path, OutputKind::File)?;
    let tmp = temp_sibling(path);
    let file = fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&tmp)
        .map_err(|e| Error::io(path, e))?;
    let mut w = BufWriter::new(file);
    let result = write(&mut w).and_then(|()| {
        w.flush().map_err(|e| Error::io(path, e))?;
        w.get_ref().sync_all().map_err(|e| Error::io(path, e))
    });
    drop(w);
    match result.and_then(|()| fs::rename(&tmp, path).map_err(|e| Error::io(path, e))) {
        Ok(()) => Ok(()),
        Err(e) => {
            let _ = fs::remove_file(&tmp);
            Err(e)
        }
    }
}

/// The file that marks a folder as a facecal output ([`atomic_write_dir`]): such a folder is
/// replaced whole by the next run that writes there; a non-empty folder without it is never
/// written into ([`OutputPlan::check`]).
pub const OUTPUT_MARKER: &str = ".facecal-output";

/// Writes a folder output atomically: every file is first written into a temporary sibling
/// folder by `write(tmp_dir)`; on success that folder takes `dir`'s place whole (an earlier
/// facecal output there is replaced, so no stale frame of a longer earlier run survives; it is
/// removed only after the new one is in place). On failure `dir` is left as it was. `dir`
/// must be absent, empty, or an earlier facecal output (it holds [`OUTPUT_MARKER`]).
pub fn atomic_write_dir<F>(dir: &Path, write: F) -> Result<()>
where
    F: FnOnce(&Path) -> Result<()>,
{
    check_writable(dir, OutputKind::Folder)?;
    clean_stale_temporaries(dir);
    let tmp = temp_sibling(dir);
    fs::create_dir(&tmp).map_err(|e| Error::io(dir, e))?;
    let result = write(&tmp).and_then(|()| {
        let marker = tmp.join(OUTPUT_MARKER);
        fs::write(
            &marker,
            "written by facecal: the next facecal run that writes this folder replaces it whole\n",
        )
        .map_err(|e| Error::io(&marker, e))?;
        if !dir.exists() {
            return fs::rename(&tmp, dir).map_err(|e| Error::io(dir, e));
        }
        // The old output steps aside, the new one takes its place, then the old one goes.
        let old = temp_sibling(dir);
        fs::rename(dir, &old).map_err(|e| Error::io(dir, e))?;
        if let Err(e) = fs::rename(&tmp, dir) {
            let _ = fs::rename(&old, dir);
            return Err(Error::io(dir, e));
        }
        let _ = fs::remove_dir_all(&old);
        Ok(())
    });
    if result.is_err() {
        let _ = fs::remove_dir_all(&tmp);
    }
    result
}

/// Removes the temporary siblings of `path` ([`temp_sibling`]: `.NAME.PID.K.tmp`) that a
/// process which no longer runs left behind (killed before it could clean up). Linux only
/// (a process is alive while `/proc/PID` exists); elsewhere a no-op.
fn clean_stale_temporaries(path: &Path) {
    if !cfg!(target_os = "linux") {
        return;
    }
    let Some(name) = path.file_name().map(|n| n.to_string_lossy().into_owned()) else {
        return;
    };
    let prefix = format!(".{name}.");
    let Ok(entries) = fs::read_dir(parent_dir(path)) else {
        return;
    };
    for e in entries.flatten() {
        let f = e.file_name().to_string_lossy().into_owned();
        let Some(rest) = f.strip_prefix(&prefix).and_then(|r| r.strip_suffix(".tmp")) else {
            continue;
        };
        let mut parts = rest.split('.');
        let (Some(pid), Some(k), None) = (parts.next(), parts.next(), parts.next()) else {
            continue;
        };
        let (Ok(pid), true) = (pid.parse::<u32>(), k.parse::<u64>().is_ok()) else {
            continue;
        };
        if pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists() {
            let p = e.path();
            let _ = if p.is_dir() {
                fs::remove_dir_all(&p)
            } else {
                fs::remove_file(&p)
            };
        }
    }
}

/// A lock on an output that runs may share (`finetune -o` and its checkpoint): the file
/// `<output>.lock` holding the owner's process id, created exclusively, removed on drop. A lock
/// whose owner no longer runs (Linux: no `/proc/PID`) is taken over.
#[derive(Debug)]
pub struct OutputLock {
    path: PathBuf,
}

impl OutputLock {
    /// Locks `output` for this process, or fails naming the process that holds it.
    pub fn acquire(output: &Path) -> Result<OutputLock> {
        let mut name = output.as_os_str().to_owned();
        name.push(".lock");
        let path = PathBuf::from(name);
        for _ in 0..2 {
            match fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(mut f) => {
                    let _ = writeln!(f, "{}", std::process::id());
                    return Ok(OutputLock { path });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let owner = fs::read_to_string(&path).unwrap_or_default();
                    let pid = owner.trim().parse::<u32>().ok();
                    let alive = match pid {
                        Some(p) if cfg!(target_os = "linux") => {
                            Path::new(&format!("/proc/{p}")).exists()
                        }
                        _ => true,
                    };
                    if alive {
                        return Err(Error::invalid(format!(
                            "{}: another facecal run{} is writing this output (lock file {}); wait for it to finish or choose another output",
                            output.display(),
                            pid.map_or(String::new(), |p| format!(" (process {p})")),
                            path.display()
                        )));
                    }
                    let _ = fs::remove_file(&path);
                }
                Err(e) => return Err(Error::io(&path, e)),
            }
        }
        Err(Error::invalid(format!(
            "{}: could not take the lock file {}",
            output.display(),
            path.display()
        )))
    }
}

impl Drop for OutputLock {
    fn drop(&mut self) {
        let _ = fs::remove_file(&self.path);
    }
}

/// How an output path is written.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum OutputKind {
    /// One file, written by [`atomic_write`].
    File,
    /// A folder assembled by [`atomic_write_dir`]: anything inside it may be written.
    Folder,
    /// A report folder (`--report DIR`): created if needed, shared with other commands; it
    /// receives `index.html`, `*.section.json`, PNG charts and the command's named files.
    Report,
}

/// The one output-safety rule of every command: all the paths a command reads and writes,
/// checked together by [`OutputPlan::check`] *before anything is written*.
///
/// A clash is refused with an error naming both paths:
/// - an output is an input, a file inside an input folder (captures, frames, OBJ folders), or
///   lies inside an input folder (writing there changes what the folder holds);
/// - an input lies inside an output folder;
/// - a report folder would receive a file that is an input (`index.html`, `*.section.json`,
///   `*.png` or a named report file);
/// - two outputs are the same path, or one lies inside an output folder.
///
/// Paths are compared after resolving links and `..`; an output that does not exist yet is
/// its canonical parent plus its file name (the place [`atomic_write`]'s rename writes). An
/// input is compared both as that place and as the file a link points to. Each output must be
/// writable: a file output is not a folder and its folder exists; a folder output is not a
/// regular file and its parent exists; a report folder is not a regular file.
#[derive(Debug, Default)]
pub struct OutputPlan {
    inputs: Vec<(String, PathBuf)>,
    outputs: Vec<(String, PathBuf, OutputKind, Vec<String>)>,
    /// The first problem found while the plan was built (an output of an unknown format).
    bad: Option<Error>,
}

impl OutputPlan {
    /// An empty plan.
    pub fn new() -> Self {
        Self::default()
    }

    /// An input file or folder, `what` naming the argument (`--rig`, `--captures`).
    pub fn input(mut self, what: &str, path: impl AsRef<Path>) -> Self {
        self.inputs.push((what.into(), path.as_ref().to_path_buf()));
        self
    }

    /// An optional input.
    pub fn input_opt(self, what: &str, path: Option<impl AsRef<Path>>) -> Self {
        match path {
            Some(p) => self.input(what, p),
            None => self,
        }
    }

    /// An input given as a name or a path (`--expressions arkit` or a TOML file): an input
    /// only when such a file exists.
    pub fn input_if_file(self, what: &str, spec: &str) -> Self {
        let p = Path::new(spec);
        if p.is_file() {
            self.input(what, p)
        } else {
            self
        }
    }

    /// An output file (written by [`atomic_write`]).
    pub fn output(mut self, what: &str, path: impl AsRef<Path>) -> Self {
        let p = path.as_ref().to_path_buf();
        self.outputs
            .push((what.into(), p, OutputKind::File, Vec::new()));
        self
    }

    /// An output file whose format is chosen by its extension, one of `exts` (checked with
    /// the rest of the plan, before any work).
    pub fn output_as(mut self, what: &str, path: impl AsRef<Path>, exts: &[&str]) -> Self {
        let p = path.as_ref();
        let ext = extension(p);
        if !exts.contains(&ext.as_str()) {
            self.bad.get_or_insert_with(|| {
                Error::parse(
                    p,
                    None,
                    format!(
                        "{what}: unknown output format `.{ext}`; expected {}",
                        exts.iter()
                            .map(|e| format!(".{e}"))
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                )
            });
        }
        self.output(what, p)
    }

    /// An optional output file.
    pub fn output_opt(self, what: &str, path: Option<impl AsRef<Path>>) -> Self {
        match path {
            Some(p) => self.output(what, p),
            None => self,
        }
    }

    /// An output folder (written by [`atomic_write_dir`]).
    pub fn folder(mut self, what: &str, path: impl AsRef<Path>) -> Self {
        let p = path.as_ref().to_path_buf();
        self.outputs
            .push((what.into(), p, OutputKind::Folder, Vec::new()));
        self
    }

    /// An optional report folder, with the named files the command writes into it besides
    /// the section, its charts and `index.html`.
    pub fn report(mut self, path: Option<impl AsRef<Path>>, files: &[&str]) -> Self {
        if let Some(p) = path {
            let files = files.iter().map(|f| f.to_string()).collect();
            let p = p.as_ref().to_path_buf();
            self.outputs
                .push(("--report".into(), p, OutputKind::Report, files));
        }
        self
    }

    /// Checks every output against every input and every other output (the rule above).
    pub fn check(&self) -> Result<()> {
        let clash = |what: &str, out: &Path, why: String| {
            Error::invalid(format!(
                "refusing to write {what} `{}`: {why}; choose another output path",
                out.display()
            ))
        };
        // Each input as the place its name resolves to and as the file it points to.
        let inputs: Vec<(&str, &Path, PathBuf, PathBuf)> = self
            .inputs
            .iter()
            .map(|(w, p)| (w.as_str(), p.as_path(), place(p), resolve(p)))
            .collect();
        let mut placed: Vec<(&str, &Path, PathBuf, OutputKind)> = Vec::new();
        for (_, out, _, _) in &self.outputs {
            // What killed runs left next to this output (their temporary siblings) goes now.
            clean_stale_temporaries(out);
        }
        for (what, out, kind, files) in &self.outputs {
            let o = place(out);
            // An output that is a link: the rename would replace the link, but the user
            // named the file it points to.
            let o_target = fs::symlink_metadata(out)
                .is_ok_and(|m| m.file_type().is_symlink())
                .then(|| resolve(out));
            for (iw, ip, iplace, itarget) in &inputs {
                let is_dir = itarget.is_dir();
                let why = if o == *iplace
                    || o == *itarget
                    || o_target
                        .as_ref()
                        .is_some_and(|t| t == iplace || t == itarget)
                {
                    Some(format!(
                        "it would overwrite the input {iw} `{}`",
                        ip.display()
                    ))
                } else if is_dir && o.starts_with(itarget) {
                    Some(format!(
                        "it would overwrite or add a file inside the input folder {iw} `{}`",
                        ip.display()
                    ))
                } else if *kind == OutputKind::Folder
                    && (iplace.starts_with(&o) || itarget.starts_with(&o))
                {
                    Some(format!("the input {iw} `{}` lies inside it", ip.display()))
                } else if *kind == OutputKind::Report
                    && (iplace.parent() == Some(o.as_path())
                        || itarget.parent() == Some(o.as_path()))
                    && iplace
                        .file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| is_report_file(n, files))
                {
                    Some(format!(
                        "the report would overwrite the input {iw} `{}`",
                        ip.display()
                    ))
                } else {
                    None
                };
                if let Some(why) = why {
                    return Err(clash(what, out, why));
                }
            }
            // After the clashes: an output that is an input folder is named as that input.
            check_writable(out, *kind)?;
            for (pw, pp, po, pkind) in &placed {
                let same = o == *po;
                let inside = (*pkind == OutputKind::Folder && o.starts_with(po))
                    || (*kind == OutputKind::Folder && po.starts_with(&o));
                if same || inside {
                    return Err(clash(
                        what,
                        out,
                        format!(
                            "it {} the output {pw} `{}`",
                            if same { "is also" } else { "overlaps" },
                            pp.display()
                        ),
                    ));
                }
            }
            placed.push((what.as_str(), out.as_path(), o, *kind));
        }
        // After the clashes (an output onto an input is named as that): the formats.
        if let Some(e) = &self.bad {
            return Err(Error::invalid(e.to_string()));
        }
        Ok(())
    }
}

/// A file a report folder receives: `index.html`, a section, a chart, or a named file.
fn is_report_file(name: &str, files: &[String]) -> bool {
    name == "index.html"
        || name.ends_with(".section.json")
        || extension(Path::new(name)) == "png"
        || files.iter().any(|f| f == name)
}

/// Whether files can be created in the existing folder `dir` (for the output `path`): a
/// probe file is created there and removed at once, so a read-only place fails before the
/// work instead of after it.
fn probe_folder(path: &Path, dir: &Path) -> Result<()> {
    let k = TMP_COUNTER.fetch_add(1, AtomicOrdering::Relaxed);
    let probe = dir.join(format!(".facecal-probe.{}.{k}.tmp", std::process::id()));
    match fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&probe)
    {
        Ok(f) => {
            drop(f);
            let _ = fs::remove_file(&probe);
            Ok(())
        }
        Err(e) => Err(Error::parse(
            path,
            None,
            format!(
                "cannot write the output: folder `{}` does not take new files ({e})",
                dir.display()
            ),
        )),
    }
}

/// Whether `path` can receive an output of `kind` (see [`OutputPlan`]); the writers check the
/// same before writing. The folder that will receive it must take new files ([`probe_folder`]).
fn check_writable(path: &Path, kind: OutputKind) -> Result<()> {
    check_place(path, kind)?;
    let dir = match kind {
        OutputKind::Folder | OutputKind::Report if path.is_dir() => path.to_path_buf(),
        _ => {
            let mut a = parent_dir(path);
            while !a.exists() {
                match a.parent() {
                    Some(p) if !p.as_os_str().is_empty() => a = p.to_path_buf(),
                    _ => a = PathBuf::from("."),
                }
            }
            a
        }
    };
    probe_folder(path, &dir)
}

/// [`check_writable`] without the probe: the kind of thing at `path` and its parent.
fn check_place(path: &Path, kind: OutputKind) -> Result<()> {
    match kind {
        OutputKind::File if path.is_dir() => Err(Error::parse(
            path,
            None,
            "is a directory; expected a file path for the output",
        )),
        OutputKind::Folder | OutputKind::Report if path.exists() && !path.is_dir() => {
            Err(Error::parse(
                path,
                None,
                "exists and is not a directory; expected a folder path for the output",
            ))
        }
        OutputKind::Folder if path.is_dir() && !path.join(OUTPUT_MARKER).exists() => {
            let first = fs::read_dir(path)
                .map_err(|e| Error::io(path, e))?
                .flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .min();
            match first {
                None => Ok(()),
                Some(f) => Err(Error::parse(
                    path,
                    None,
                    format!(
                        "exists and holds files facecal did not write (e.g. `{f}`); an output folder is replaced whole, so choose a new or empty folder (or remove this one)"
                    ),
                )),
            }
        }
        OutputKind::Report => {
            // Created with its missing parents: the nearest existing ancestor must be a folder.
            let mut a = parent_dir(path);
            while !a.exists() {
                match a.parent() {
                    Some(p) if !p.as_os_str().is_empty() => a = p.to_path_buf(),
                    _ => return Ok(()),
                }
            }
            if a.is_dir() {
                Ok(())
            } else {
                Err(Error::parse(
                    path,
                    None,
                    format!(
                        "cannot create the report folder: `{}` is not a directory",
                        a.display()
                    ),
                ))
            }
        }
        _ => {
            let dir = parent_dir(path);
            if dir.is_dir() {
                Ok(())
            } else {
                Err(Error::parse(
                    path,
                    None,
                    format!(
                        "cannot write the output: directory `{}` does not exist",
                        dir.display()
                    ),
                ))
            }
        }
    }
}

/// `path` as (parent, file name), an empty parent read as ".".
fn split_path(path: &Path) -> Option<(&Path, &std::ffi::OsStr)> {
    let name = path.file_name()?;
    let parent = path.parent()?;
    Some((
        if parent.as_os_str().is_empty() {
            Path::new(".")
        } else {
            parent
        },
        name,
    ))
}

/// Where a rename onto `path` writes: its canonical parent plus its file name (a link named
/// `path` is replaced, not followed).
fn place(path: &Path) -> PathBuf {
    match split_path(path) {
        Some((parent, name)) => resolve(parent).join(name),
        None => resolve(path),
    }
}

/// `path` made absolute and normalised as far as it exists (the missing tail is appended).
fn resolve(path: &Path) -> PathBuf {
    fs::canonicalize(path).unwrap_or_else(|_| match split_path(path) {
        Some((parent, name)) => resolve(parent).join(name),
        None => path.to_path_buf(),
    })
}

/// How far beyond the rig a coordinate may lie: [`check_magnitude`] rejects coordinates more
/// than this many times the rig's bounding-box size from its centre.
pub const MAX_EXTENT_FACTOR: f64 = 1e3;

/// Rejects geometry (x, y, z triples) of `what` in `path` with a coordinate more than
/// [`MAX_EXTENT_FACTOR`] × the bounding-box size of `reference` (the rig's rest geometry)
/// from its centre: finite but absurd values (1e300) would turn every error and residual into
/// inf or NaN. NaN/Inf are left to the caller (the readers reject them, `track` skips them).
pub fn check_magnitude(path: &Path, what: &str, data: &[f64], reference: &[f64]) -> Result<()> {
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for (k, &x) in reference.iter().enumerate() {
        lo[k % 3] = lo[k % 3].min(x);
        hi[k % 3] = hi[k % 3].max(x);
    }
    let size = (0..3).map(|d| hi[d] - lo[d]).fold(0.0, f64::max);
    if !(size.is_finite() && size > 0.0) {
        return Ok(());
    }
    let limit = MAX_EXTENT_FACTOR * size;
    for (k, &x) in data.iter().enumerate() {
        let d = k % 3;
        if x.is_finite() && (x - 0.5 * (lo[d] + hi[d])).abs() > limit {
            return Err(Error::parse(
                path,
                None,
                format!(
                    "{what}: vertex {} {}: {x:e} lies more than {MAX_EXTENT_FACTOR:e} × the rig's size ({size:.3}) from its centre; expected geometry in the rig's units",
                    k / 3,
                    ["x", "y", "z"][d]
                ),
            ));
        }
    }
    Ok(())
}

/// The centre and size of geometry (x, y, z triples) that a few stray coordinates cannot
/// distort: per axis the median and the range between the 1st and 99th percentiles; the size
/// is the largest range. None without finite coordinates.
pub fn robust_box(points: &[f64]) -> Option<([f64; 3], f64)> {
    let mut centre = [0.0; 3];
    let mut size = 0.0f64;
    for (d, c) in centre.iter_mut().enumerate() {
        let mut a: Vec<f64> = points
            .iter()
            .skip(d)
            .step_by(3)
            .copied()
            .filter(|x| x.is_finite())
            .collect();
        if a.is_empty() {
            return None;
        }
        a.sort_by(f64::total_cmp);
        let q = |p: f64| a[((a.len() - 1) as f64 * p).round() as usize];
        *c = q(0.5);
        size = size.max(q(0.99) - q(0.01));
    }
    Some((centre, size))
}

/// Rejects rig parameters θ (`what`: "θ", "θ_T") of the rig file `path` with an entry beyond
/// [`MAX_EXTENT_FACTOR`] × the rig's size plus the distance of its centre from the origin
/// (size and centre of its rest geometry `rest` by [`robust_box`]), and rest geometry with a
/// coordinate beyond [`MAX_EXTENT_FACTOR`] × that size from the centre. Every framework's
/// parameters are positions, offsets, angles, weights or scales, all far inside that limit;
/// 3e299 is a corrupt file, not a rig. A rig whose rest geometry has no extent is not checked
/// (nothing to measure against).
pub fn check_params(path: &Path, what: &str, theta: &[f64], rest: &[f64]) -> Result<()> {
    let Some((centre, size)) = robust_box(rest) else {
        return Ok(());
    };
    if !(size.is_finite() && size > 0.0) {
        return Ok(());
    }
    let reach = centre.iter().fold(0.0f64, |m, c| m.max(c.abs()));
    let limit = MAX_EXTENT_FACTOR * size + reach;
    if let Some(k) = theta.iter().position(|x| x.abs() > limit) {
        return Err(Error::parse(
            path,
            None,
            format!(
                "{what}[{k}] (tensor `theta{}`) is {:e}, beyond {limit:.3e} ({MAX_EXTENT_FACTOR:e} × the rig's size {size:.3} plus its distance from the origin); a corrupt or mis-scaled rig file",
                if what == "θ_T" { "_tracking" } else { "" },
                theta[k]
            ),
        ));
    }
    if let Some(k) = rest
        .iter()
        .enumerate()
        .position(|(k, x)| (x - centre[k % 3]).abs() > MAX_EXTENT_FACTOR * size)
    {
        return Err(Error::parse(
            path,
            None,
            format!(
                "rest geometry ({what}): vertex {} {} is {:e}, more than {MAX_EXTENT_FACTOR:e} × the rig's size ({size:.3}) from its centre; a corrupt or mis-scaled rig file",
                k / 3,
                ["x", "y", "z"][k % 3],
                rest[k]
            ),
        ));
    }
    Ok(())
}

/// Rejects a degenerate mesh (x, y, z triples) of `what` in `path`: all vertices within
/// 1e-6 × `rig_size` of one point (a collapsed, e.g. all-zero, capture or neutral), which
/// would calibrate or fit a rig onto a point.
pub fn check_not_collapsed(path: &Path, what: &str, data: &[f64], rig_size: f64) -> Result<()> {
    if data.len() < 6 || !(rig_size.is_finite() && rig_size > 0.0) {
        return Ok(());
    }
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for (k, &x) in data.iter().enumerate() {
        lo[k % 3] = lo[k % 3].min(x);
        hi[k % 3] = hi[k % 3].max(x);
    }
    let extent = (0..3).map(|d| hi[d] - lo[d]).fold(0.0, f64::max);
    if extent <= 1e-6 * rig_size {
        return Err(Error::parse(
            path,
            None,
            format!(
                "{what}: all {} vertices lie within {extent:e} of one point (the mesh collapsed, e.g. all zeros); expected a face of about the rig's size ({rig_size:.3})",
                data.len() / 3
            ),
        ));
    }
    Ok(())
}

/// Natural order of strings: runs of digits compare as numbers, so `frame2` < `frame10`.
/// Ties (e.g. `a01` vs `a1`) fall back to plain string order, so the order is total.
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (mut x, mut y) = (a.as_bytes(), b.as_bytes());
    loop {
        match (x.first(), y.first()) {
            (None, None) => return a.cmp(b),
            (None, Some(_)) => return Ordering::Less,
            (Some(_), None) => return Ordering::Greater,
            (Some(p), Some(q)) if p.is_ascii_digit() && q.is_ascii_digit() => {
                let nx = x.iter().take_while(|c| c.is_ascii_digit()).count();
                let ny = y.iter().take_while(|c| c.is_ascii_digit()).count();
                let dx = trim_zeros(&x[..nx]);
                let dy = trim_zeros(&y[..ny]);
                let ord = dx.len().cmp(&dy.len()).then_with(|| dx.cmp(dy));
                if ord != Ordering::Equal {
                    return ord;
                }
                x = &x[nx..];
                y = &y[ny..];
            }
            (Some(p), Some(q)) => {
                if p != q {
                    return p.cmp(q);
                }
                x = &x[1..];
                y = &y[1..];
            }
        }
    }
}

fn trim_zeros(d: &[u8]) -> &[u8] {
    let k = d.iter().take_while(|&&c| c == b'0').count();
    &d[k..]
}

/// Lower-case extension of a path ("" when none).
pub fn extension(path: &Path) -> String {
    path.extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The box ignores a stray coordinate; θ and rest geometry beyond the limit are named;
    /// every built-in rig passes; a collapsed mesh is refused, a small one is not.
    #[test]
    fn params_and_collapse_checks() {
        let p = Path::new("r.rig");
        let mut pts: Vec<f64> = (0..300).map(|k| (k % 17) as f64).collect();
        pts[4] = 1e300;
        let (c, size) = robust_box(&pts).unwrap();
        assert!(
            size <= 16.0 && c.iter().all(|x| x.abs() < 17.0),
            "{c:?} {size}"
        );
        let e = check_params(p, "θ", &[0.0, 3e299], &pts)
            .unwrap_err()
            .to_string();
        assert!(e.contains("θ[1]") && e.contains("r.rig"), "{e}");
        let e = check_params(p, "θ", &[0.0], &pts).unwrap_err().to_string();
        assert!(e.contains("vertex 1 y"), "{e}");
        let rig = crate::rig::demo::demo_rig();
        use crate::rig::RigExt;
        check_params(p, "θ", rig.params(), &rig.rest(rig.params())).unwrap();
        let e = check_not_collapsed(p, "capture `x`", &[0.0; 30], 15.0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("collapsed") && e.contains("capture `x`"), "{e}");
        check_not_collapsed(p, "capture `x`", &[0.0, 0.0, 0.0, 0.1, 0.0, 0.0], 15.0).unwrap();
    }

    /// A folder output replaces an earlier facecal output whole (no stale frame survives),
    /// never writes into a folder of other files, and cleans up the temporaries of a killed run.
    #[test]
    fn folder_outputs_replace_their_earlier_selves() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("frames");
        let frames = |n: usize| {
            move |tmp: &Path| {
                for k in 0..n {
                    fs::write(tmp.join(format!("f{k}.obj")), b"v 0 0 0\n").unwrap();
                }
                Ok(())
            }
        };
        atomic_write_dir(&out, frames(5)).unwrap();
        atomic_write_dir(&out, frames(2)).unwrap();
        let mut names: Vec<String> = fs::read_dir(&out)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        names.sort();
        assert_eq!(names, [OUTPUT_MARKER, "f0.obj", "f1.obj"]);
        // A folder of the user's own files is refused before any work.
        let mine = d.path().join("mine");
        fs::create_dir(&mine).unwrap();
        fs::write(mine.join("notes.txt"), b"keep").unwrap();
        let e = OutputPlan::new().folder("-o", &mine).check().unwrap_err();
        assert!(e.to_string().contains("notes.txt"), "{e}");
        assert!(atomic_write_dir(&mine, frames(1)).is_err());
        assert_eq!(fs::read(mine.join("notes.txt")).unwrap(), b"keep");
        // An empty folder is fine.
        let empty = d.path().join("empty");
        fs::create_dir(&empty).unwrap();
        atomic_write_dir(&empty, frames(1)).unwrap();
        assert!(empty.join("f0.obj").is_file());
        // A killed run's temporary folder (its process is gone) is removed by the next run.
        if cfg!(target_os = "linux") && !Path::new("/proc/4000000").exists() {
            let stale = d.path().join(".frames.4000000.0.tmp");
            fs::create_dir(&stale).unwrap();
            fs::write(stale.join("big.obj"), b"x").unwrap();
            atomic_write_dir(&out, frames(1)).unwrap();
            assert!(!stale.exists());
        }
        let left: Vec<String> = fs::read_dir(d.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".tmp"))
            .collect();
        assert!(left.is_empty(), "{left:?}");
    }

    /// One run at a time per output; a lock whose owner is gone is taken over.
    #[test]
    fn output_locks_exclude_a_second_run() {
        let d = tempfile::tempdir().unwrap();
        let out = d.path().join("t.rig");
        let lock = OutputLock::acquire(&out).unwrap();
        let e = OutputLock::acquire(&out).unwrap_err().to_string();
        assert!(
            e.contains("another facecal run") && e.contains("t.rig.lock"),
            "{e}"
        );
        drop(lock);
        let again = OutputLock::acquire(&out).unwrap();
        drop(again);
        if cfg!(target_os = "linux") && !Path::new("/proc/4000000").exists() {
            fs::write(d.path().join("t.rig.lock"), "4000000\n").unwrap();
            OutputLock::acquire(&out).unwrap();
        }
    }

    /// An output that is a link to an input is refused, not replaced by a regular file.
    #[cfg(unix)]
    #[test]
    fn an_output_linking_to_an_input_is_refused() {
        let d = tempfile::tempdir().unwrap();
        let input = d.path().join("frames.npy");
        fs::write(&input, b"x").unwrap();
        let link = d.path().join("out.npy");
        std::os::unix::fs::symlink(&input, &link).unwrap();
        let e = OutputPlan::new()
            .input("--frames", &input)
            .output("-o", &link)
            .check()
            .unwrap_err()
            .to_string();
        assert!(e.contains("overwrite the input --frames"), "{e}");
    }

    #[test]
    fn natural_sort() {
        let mut v = vec!["frame10", "frame2", "frame1", "frame02", "a", "frame"];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(v, ["a", "frame", "frame1", "frame02", "frame2", "frame10"]);
    }

    #[test]
    fn atomic_write_leaves_nothing_on_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("out.txt");
        let r = atomic_write(&p, |w| {
            w.write_all(b"partial").map_err(|e| Error::io("x", e))?;
            Err(Error::invalid("boom"))
        });
        assert!(r.is_err());
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 0);
        atomic_write(&p, |w| w.write_all(b"ok").map_err(|e| Error::io("x", e))).unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"ok");
        let r = atomic_write(&dir.path().join("missing/out.txt"), |_| Ok(()));
        assert!(r.unwrap_err().to_string().contains("missing"));
    }

    #[test]
    fn refuses_input_as_output() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("in.obj");
        fs::write(&p, "v 0 0 0\n").unwrap();
        let alias = dir.path().join(".").join("in.obj");
        let plan = |out: &Path| {
            OutputPlan::new()
                .input("--in", &p)
                .output("-o", out)
                .check()
        };
        assert!(plan(&alias).is_err());
        assert!(plan(&dir.path().join("out.obj")).is_ok());
        // A file inside an input folder, an input inside an output folder, two equal outputs.
        let d = dir.path();
        let e = OutputPlan::new()
            .input("--captures", d)
            .output("-o", d.join("new.rig"));
        assert!(e
            .check()
            .unwrap_err()
            .to_string()
            .contains("inside the input folder"));
        let e = OutputPlan::new().input("--rig", &p).folder("-o", d);
        assert!(e.check().unwrap_err().to_string().contains("in.obj"));
        let o = d.join("x.csv");
        let e = OutputPlan::new()
            .output("-o", &o)
            .output("--npy", &o)
            .check();
        assert!(e.unwrap_err().to_string().contains("--npy"));
        // A report folder that is a regular file fails the check.
        let e = OutputPlan::new()
            .output("-o", d.join("a.rig"))
            .report(Some(&p), &[]);
        assert!(e.check().is_err());
    }
}
