//! Mesh sequences: a folder of OBJ files (one per frame, natural order: `frame2` before
//! `frame10`) or one `.npy`/`.npz` array of shape (F, V, 3), (F, 3V) or (V, 3).

use crate::error::{Error, Result};
use crate::io::{atomic_write_dir, extension, natural_cmp, npy, obj};
use crate::rig::Topology;
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Reads a mesh: OBJ (by content; any extension but `.npy`), or the first frame of an `.npy`
/// geometry array (no topology).
pub fn read_mesh(path: &Path) -> Result<obj::Mesh> {
    match extension(path).as_str() {
        "npy" | "npz" => {
            let frames = read_array_frames(path, None)?;
            match frames.into_iter().next() {
                Some(positions) => Ok(obj::Mesh {
                    positions,
                    topology: None,
                }),
                None => Err(Error::parse(path, None, "holds no frame; expected a mesh")),
            }
        }
        _ => obj::read_obj(path),
    }
}

/// The OBJ files of a folder, in natural order of their names.
pub fn obj_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let entry = entry.map_err(|e| Error::io(dir, e))?;
        let p = entry.path();
        if p.is_file() && extension(&p) == "obj" {
            files.push(p);
        }
    }
    files.sort_by(|a, b| {
        natural_cmp(
            &a.file_name().unwrap_or_default().to_string_lossy(),
            &b.file_name().unwrap_or_default().to_string_lossy(),
        )
    });
    Ok(files)
}

/// Reads a geometry sequence: one 3·V vector per frame. `n_vertices` is the expected V
/// (every frame is checked against it; 0 accepts any V, equal across frames).
pub fn read_geometry_sequence(path: &Path, n_vertices: usize) -> Result<Vec<Vec<f64>>> {
    read_geometry_sequence_with(path, n_vertices, false)
}

/// [`read_geometry_sequence`]; with `keep_non_finite`, frames of an array file holding NaN/Inf
/// are returned as they are (for trackers that report and skip them) instead of an error.
pub fn read_geometry_sequence_with(
    path: &Path,
    n_vertices: usize,
    keep_non_finite: bool,
) -> Result<Vec<Vec<f64>>> {
    let want = (n_vertices > 0).then_some(n_vertices);
    if path.is_dir() {
        let files = obj_files(path)?;
        if files.is_empty() {
            return Err(Error::parse(
                path,
                None,
                "holds no .obj file; expected one OBJ per frame",
            ));
        }
        let meshes: Vec<Result<obj::Mesh>> = files.par_iter().map(|f| obj::read_obj(f)).collect();
        let mut frames = Vec::with_capacity(files.len());
        let mut first_v = want;
        for (f, m) in files.iter().zip(meshes) {
            let m = m?;
            let v = m.n_vertices();
            match first_v {
                Some(w) if w != v => {
                    return Err(Error::parse(
                        f,
                        None,
                        format!("has {v} vertices; expected {w} (same as the rig / first frame)"),
                    ))
                }
                _ => first_v = Some(v),
            }
            frames.push(m.positions);
        }
        Ok(frames)
    } else {
        match extension(path).as_str() {
            "npy" | "npz" => read_array_frames_with(path, want, keep_non_finite),
            "obj" => {
                let m = obj::read_obj(path)?;
                if let Some(w) = want {
                    if m.n_vertices() != w {
                        return Err(Error::parse(
                            path,
                            None,
                            format!("has {} vertices; expected {w}", m.n_vertices()),
                        ));
                    }
                }
                Ok(vec![m.positions])
            }
            _ if !path.exists() => Err(Error::io(
                path,
                std::io::Error::new(std::io::ErrorKind::NotFound, "no such file or directory"),
            )),
            other => Err(Error::parse(
                path,
                None,
                format!("unknown geometry extension `{other}`; expected a folder of OBJs, .obj, .npy or .npz"),
            )),
        }
    }
}

/// Frames of an array file: (F, V, 3), (F, 3V) or (V, 3) (one frame); NaN/Inf rejected.
pub fn read_array_frames(path: &Path, n_vertices: Option<usize>) -> Result<Vec<Vec<f64>>> {
    read_array_frames_with(path, n_vertices, false)
}

fn read_array_frames_with(
    path: &Path,
    n_vertices: Option<usize>,
    keep_non_finite: bool,
) -> Result<Vec<Vec<f64>>> {
    // The shape decides the frame length before any data is read: each frame is read into its
    // own vector (a large take is never held twice).
    let frame_len = |shape: &[usize]| -> Result<usize> {
        let m = match (shape, n_vertices) {
            ([_, v, 3], _) => 3 * v,
            // (V, 3): one frame (V frames of one vertex only when V is not the rig's count).
            ([v, 3], Some(w)) if *v == w => 3 * v,
            ([v, 3], None) => 3 * v,
            ([_, m], _) if m % 3 == 0 => *m,
            (s, _) => {
                return Err(Error::parse(
                    path,
                    None,
                    format!(
                        "array shape {s:?}; expected (frames, vertices, 3) or (frames, 3·vertices)"
                    ),
                ))
            }
        };
        if let Some(w) = n_vertices.filter(|&w| m != 3 * w) {
            return Err(Error::parse(
                path,
                None,
                format!(
                    "array shape {shape:?} has {} vertices per frame; expected {w}",
                    m / 3
                ),
            ));
        }
        Ok(m)
    };
    let (_, frames) = npy::read_array_rows(path, None, &frame_len)?;
    if !keep_non_finite {
        for (i, f) in frames.iter().enumerate() {
            if let Some(k) = f.iter().position(|x| !x.is_finite()) {
                return Err(Error::parse(
                    path,
                    None,
                    format!("frame {i}, vertex {} has a non-finite coordinate", k / 3),
                ));
            }
        }
    }
    Ok(frames)
}

/// Frames computed and written together by [`write_geometry_stream`].
pub const STREAM_CHUNK: usize = 64;

/// [`write_geometry_sequence`] of `n_frames` frames of `m` coordinates that `frame(k)`
/// computes, streamed: [`STREAM_CHUNK`] frames at a time are computed (in parallel) and
/// written, so memory holds one chunk, not the take. The same files, atomically.
pub fn write_geometry_stream(
    path: &Path,
    n_frames: usize,
    m: usize,
    topology: Option<&Topology>,
    frame: &(dyn Fn(usize) -> Vec<f64> + Sync),
) -> Result<()> {
    let chunk = |start: usize| -> Result<Vec<Vec<f64>>> {
        let end = (start + STREAM_CHUNK).min(n_frames);
        let frames: Vec<Vec<f64>> = (start..end).into_par_iter().map(frame).collect();
        if let Some(k) = frames.iter().position(|f| f.len() != m || m % 3 != 0) {
            return Err(Error::shape(
                format!("frame {} of the geometry", start + k),
                m,
                frames[k].len(),
            ));
        }
        Ok(frames)
    };
    if extension(path) == "npy" {
        return npy::write_npy_f64_rows(path, &[n_frames, m / 3, 3], m, |out| {
            for start in (0..n_frames).step_by(STREAM_CHUNK) {
                for f in chunk(start)? {
                    out(&f)?;
                }
            }
            Ok(())
        });
    }
    atomic_write_dir(path, |tmp| {
        for start in (0..n_frames).step_by(STREAM_CHUNK) {
            let frames = chunk(start)?;
            frames
                .par_iter()
                .enumerate()
                .map(|(k, f)| {
                    let name = format!("frame_{:05}.obj", start + k);
                    obj::write_obj(&tmp.join(name), f, topology)
                })
                .collect::<Result<Vec<()>>>()?;
        }
        Ok(())
    })
}

/// Writes a geometry sequence: `.npy` → one float64 (F, V, 3) array; otherwise a folder with
/// one `frame_00000.obj`… per frame (with `topology` when given). Atomic.
pub fn write_geometry_sequence(
    path: &Path,
    frames: &[Vec<f64>],
    topology: Option<&Topology>,
) -> Result<()> {
    let m = frames.first().map_or(0, |f| f.len());
    if let Some(k) = frames.iter().position(|f| f.len() != m || m % 3 != 0) {
        return Err(Error::shape(
            format!("frame {k} of the geometry"),
            m,
            frames[k].len(),
        ));
    }
    if extension(path) == "npy" {
        let data: Vec<f64> = frames.iter().flatten().copied().collect();
        return npy::write_npy_f64(path, &[frames.len(), m / 3, 3], &data);
    }
    atomic_write_dir(path, |tmp| {
        frames
            .par_iter()
            .enumerate()
            .map(|(k, f)| obj::write_obj(&tmp.join(format!("frame_{k:05}.obj")), f, topology))
            .collect::<Result<Vec<()>>>()
            .map(|_| ())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folder_in_natural_order_and_npy() {
        let dir = tempfile::tempdir().unwrap();
        let seq = dir.path().join("seq");
        std::fs::create_dir(&seq).unwrap();
        for k in [1, 2, 10] {
            std::fs::write(
                seq.join(format!("frame{k}.obj")),
                format!("v {k} 0 0\nv 0 0 0\n"),
            )
            .unwrap();
        }
        let f = read_geometry_sequence(&seq, 2).unwrap();
        assert_eq!(
            f.iter().map(|x| x[0]).collect::<Vec<_>>(),
            vec![1.0, 2.0, 10.0]
        );
        let e = read_geometry_sequence(&seq, 3).unwrap_err().to_string();
        assert!(e.contains("frame1.obj") && e.contains("expected 3"), "{e}");
        let p = dir.path().join("g.npy");
        write_geometry_sequence(&p, &f, None).unwrap();
        assert_eq!(read_geometry_sequence(&p, 2).unwrap(), f);
        npy::write_npy_f64(&p, &[3, 6], &f.concat()).unwrap();
        assert_eq!(read_geometry_sequence(&p, 2).unwrap(), f);
        let out = dir.path().join("out");
        write_geometry_sequence(&out, &f, None).unwrap();
        assert_eq!(read_geometry_sequence(&out, 2).unwrap(), f);
        assert!(read_geometry_sequence(&dir.path().join("none"), 2).is_err());
    }

    #[test]
    fn a_vertices_by_3_array_is_one_mesh() {
        // (V, 3) is one frame of V vertices, as a mesh (`read_mesh`: a neutral, a capture)
        // and as a sequence of unknown vertex count; with V known it is the same.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("mesh.npy");
        let v: Vec<f64> = (0..15).map(f64::from).collect();
        npy::write_npy_f64(&p, &[5, 3], &v).unwrap();
        assert_eq!(read_mesh(&p).unwrap().positions, v);
        assert_eq!(read_geometry_sequence(&p, 0).unwrap(), vec![v.clone()]);
        assert_eq!(read_geometry_sequence(&p, 5).unwrap(), vec![v.clone()]);
        // (F, 3) for a one-vertex rig: F frames.
        let one = read_geometry_sequence(&p, 1).unwrap();
        assert_eq!(one.len(), 5);
        assert_eq!(one[1], vec![3.0, 4.0, 5.0]);
        // A 3-vertex rig's (3, 3) frame.
        npy::write_npy_f64(&p, &[3, 3], &v[..9]).unwrap();
        assert_eq!(
            read_geometry_sequence(&p, 3).unwrap(),
            vec![v[..9].to_vec()]
        );
    }
}
