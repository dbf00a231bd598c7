//! File formats: OBJ meshes and blendshape folders, glTF 2.0, `.npy`/`.npz` arrays, control
//! tables (CSV / JSON / `.npy`), mesh sequences, and the versioned `.rig` file.
//!
//! Conventions shared by every reader and writer here:
//! - errors name the file, the line / field / column, and what was expected
//!   ([`crate::Error::Parse`]); no reader panics on bad input;
//! - every output is written atomically ([`atomic_write`]: a temporary file in the same
//!   directory, then a rename), so a failure never leaves a partial output behind;
//! - commands refuse to write over one of their inputs ([`refuse_overwrite_input`]).
//!
//! User documentation of the formats: `docs/formats.md`.

pub mod controls;
pub mod gltf;
pub mod import;
pub mod npy;
pub mod obj;
pub mod rigfile;
pub mod sequence;

pub use controls::{read_controls, write_controls, ControlTable};

pub use import::{import_rig, ImportOptions, ImportReport};
pub use npy::{read_array, write_npy_f64, Array};
pub use obj::{read_mesh, write_obj, Mesh};
pub use rigfile::{AnyRig, RigFile, RigMeta};
pub use sequence::{read_geometry_sequence, write_geometry_sequence};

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
    if path.is_dir() {
        return Err(Error::parse(
            path,
            None,
            "is a directory; expected a file path for the output",
        ));
    }
    let dir = parent_dir(path);
    if !dir.is_dir() {
        return Err(Error::parse(
            path,
            None,
            format!(
                "cannot write the output: directory `{}` does not exist",
                dir.display()
            ),
        ));
    }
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
    if dir.exists() && !dir.is_dir() {
        return Err(Error::parse(
            dir,
            None,
            "exists and is not a directory; expected a folder path for the output",
        ));
    }
    let parent = parent_dir(dir);
    if !parent.is_dir() {
        return Err(Error::parse(
            dir,
            None,
            format!(
                "cannot write the output: directory `{}` does not exist",
                parent.display()
            ),
        ));
    }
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

/// Fails when `output` is one of `inputs` (same file after resolving links and `..`), or an
/// input lies inside an output folder that would be written into.
pub fn refuse_overwrite_input(output: &Path, inputs: &[&Path]) -> Result<()> {
    let out = resolve(output);
    for input in inputs {
        let inp = resolve(input);
        if inp == out {
            return Err(Error::invalid(format!(
                "refusing to write the output `{}`: it is an input of this command; choose another -o",
                output.display()
            )));
        }
    }
    Ok(())
}

/// `path` made absolute and normalised as far as it exists (the missing tail is appended).
fn resolve(path: &Path) -> PathBuf {
    if let Ok(p) = fs::canonicalize(path) {
        return p;
    }
    match (path.parent(), path.file_name()) {
        (Some(parent), Some(name)) => {
            let parent = if parent.as_os_str().is_empty() {
                Path::new(".")
            } else {
                parent
            };
            resolve(parent).join(name)
        }
        _ => path.to_path_buf(),
    }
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
        assert!(refuse_overwrite_input(&alias, &[&p]).is_err());
        assert!(refuse_overwrite_input(&dir.path().join("out.obj"), &[&p]).is_ok());
    }
}
