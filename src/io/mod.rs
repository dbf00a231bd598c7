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
pub mod input;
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

/// Writes a folder of files atomically enough for a command's output: every file is first
/// written into a temporary sibling folder by `write(tmp_dir)`; on success the files are moved
/// into `dir` (created if needed; existing files of the same names are replaced, others kept).
/// On failure nothing is left in `dir`.
pub fn atomic_write_dir<F>(dir: &Path, write: F) -> Result<()>
where
    F: FnOnce(&Path) -> Result<()>,
{
    check_writable(dir, OutputKind::Folder)?;
    let tmp = temp_sibling(dir);
    fs::create_dir(&tmp).map_err(|e| Error::io(dir, e))?;
    let result = write(&tmp).and_then(|()| {
        if !dir.exists() {
            return fs::rename(&tmp, dir).map_err(|e| Error::io(dir, e));
        }
        let entries = fs::read_dir(&tmp).map_err(|e| Error::io(&tmp, e))?;
        for entry in entries {
            let entry = entry.map_err(|e| Error::io(&tmp, e))?;
            let target = dir.join(entry.file_name());
            fs::rename(entry.path(), &target).map_err(|e| Error::io(&target, e))?;
        }
        fs::remove_dir(&tmp).map_err(|e| Error::io(&tmp, e))
    });
    if result.is_err() {
        let _ = fs::remove_dir_all(&tmp);
    }
    result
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
        for (what, out, kind, files) in &self.outputs {
            let o = place(out);
            for (iw, ip, iplace, itarget) in &inputs {
                let is_dir = itarget.is_dir();
                let why = if o == *iplace || o == *itarget {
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

/// Whether `path` can receive an output of `kind` (see [`OutputPlan`]); the writers check the
/// same before writing.
fn check_writable(path: &Path, kind: OutputKind) -> Result<()> {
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
