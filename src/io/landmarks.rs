//! Landmark files: landmark sets (`{"vertices": [i, …]}` or `{"barycentric": [[triangle, u,
//! v], …]}`), cameras (`{"K": 3×3, "R": 3×3, "t": [3], "dist": [k1, k2, p1, p2, k3]}`,
//! OpenCV's convention) and landmark frames (`.npy` (F, K, 2) pixels or (F, K, 3) points, or
//! CSV `frame,x0,y0,…` / `frame,x0,y0,z0,…`). Formats: docs/formats.md, "Landmarks".

use crate::error::{Error, Result};
use crate::rig::{Camera, Landmark, LandmarkSet};
use std::io::Write;
use std::path::Path;

/// Landmark files larger than this are refused before they are read (a set or a camera is a
/// few kB; frames are read by their own readers).
const MAX_JSON_BYTES: u64 = 64 << 20;

fn read_json(path: &Path) -> Result<serde_json::Value> {
    let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
    if meta.len() > MAX_JSON_BYTES {
        return Err(Error::parse(
            path,
            None,
            format!(
                "is {} bytes; a landmark set or camera file is expected to be a small JSON file",
                meta.len()
            ),
        ));
    }
    let text = crate::files::read_to_string(path)?;
    crate::files::json(text.as_bytes())
        .map_err(|e| Error::parse(path, Some(e.line()), format!("not valid JSON: {e}")))
}

fn number(path: &Path, field: &str, v: &serde_json::Value) -> Result<f64> {
    v.as_f64().filter(|x| x.is_finite()).ok_or_else(|| {
        Error::parse(
            path,
            None,
            format!("field `{field}` is {v}; expected a finite number"),
        )
    })
}

fn index(path: &Path, field: &str, v: &serde_json::Value) -> Result<u32> {
    v.as_u64()
        .and_then(|x| u32::try_from(x).ok())
        .ok_or_else(|| {
            Error::parse(
                path,
                None,
                format!("field `{field}` is {v}; expected a vertex index (an integer ≥ 0)"),
            )
        })
}

/// A landmark set from JSON: `{"vertices": [i, …]}` or `{"barycentric": [[triangle, u, v],
/// …]}` (point = (1 − u − v)·a + u·b + v·c of the triangle's corners a, b, c), with optional
/// `"name"` and `"rigid"` (indices of landmarks no control moves). Checked against a rig of
/// `n_points` vertices and its `triangles` (needed for barycentric sets).
pub fn read_landmark_set(
    path: &Path,
    n_points: usize,
    triangles: Option<&[[u32; 3]]>,
) -> Result<LandmarkSet> {
    let v = read_json(path)?;
    let set = landmark_set_from_json(path, &v, triangles)?;
    set.check(n_points, &path.display().to_string())?;
    Ok(set)
}

/// [`read_landmark_set`]'s parser of an already read JSON value (`path` names it in errors).
pub fn landmark_set_from_json(
    path: &Path,
    v: &serde_json::Value,
    triangles: Option<&[[u32; 3]]>,
) -> Result<LandmarkSet> {
    let obj = v.as_object().ok_or_else(|| {
        Error::parse(
            path,
            None,
            "expected a JSON object with `vertices` or `barycentric`",
        )
    })?;
    for k in obj.keys() {
        if !["vertices", "barycentric", "points", "name", "rigid"].contains(&k.as_str()) {
            return Err(Error::parse(
                path,
                None,
                format!("unknown field `{k}`; expected `vertices` or `barycentric`, and optionally `name` and `rigid`"),
            ));
        }
    }
    let name = obj
        .get("name")
        .and_then(|n| n.as_str())
        .map(str::to_string)
        .unwrap_or_else(|| {
            path.file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "landmarks".into())
        });
    let rigid = match obj.get("rigid") {
        None => Vec::new(),
        Some(r) => r
            .as_array()
            .ok_or_else(|| {
                Error::parse(
                    path,
                    None,
                    "field `rigid` is not an array of landmark indices",
                )
            })?
            .iter()
            .enumerate()
            .map(|(k, x)| index(path, &format!("rigid[{k}]"), x).map(|i| i as usize))
            .collect::<Result<Vec<_>>>()?,
    };
    if let Some(p) = obj.get("points") {
        // The weights form: [{"vertices": [a, b, c], "weights": [wa, wb, wc]}, …].
        let points: Vec<Landmark> = serde_json::from_value(p.clone()).map_err(|e| {
            Error::parse(path, None, format!("field `points`: {e}; expected [{{\"vertices\": [a, b, c], \"weights\": [wa, wb, wc]}}, …]"))
        })?;
        return Ok(LandmarkSet {
            name,
            points,
            rigid,
        });
    }
    let points = match (obj.get("vertices"), obj.get("barycentric")) {
        (Some(_), Some(_)) => {
            return Err(Error::parse(
                path,
                None,
                "has both `vertices` and `barycentric`; expected one of them",
            ))
        }
        (Some(vs), None) => {
            let list = vs.as_array().ok_or_else(|| {
                Error::parse(
                    path,
                    None,
                    "field `vertices` is not an array of vertex indices",
                )
            })?;
            list.iter()
                .enumerate()
                .map(|(k, x)| index(path, &format!("vertices[{k}]"), x).map(Landmark::vertex))
                .collect::<Result<Vec<_>>>()?
        }
        (None, Some(bs)) => {
            let tris = triangles.ok_or_else(|| {
                Error::parse(
                    path,
                    None,
                    "holds barycentric landmarks, but the rig has no triangles; use `vertices`",
                )
            })?;
            let list = bs.as_array().ok_or_else(|| {
                Error::parse(
                    path,
                    None,
                    "field `barycentric` is not an array of [triangle, u, v]",
                )
            })?;
            let mut out = Vec::with_capacity(list.len());
            for (k, e) in list.iter().enumerate() {
                let f = format!("barycentric[{k}]");
                let t = e.as_array().filter(|t| t.len() == 3).ok_or_else(|| {
                    Error::parse(
                        path,
                        None,
                        format!("field `{f}` is {e}; expected [triangle, u, v]"),
                    )
                })?;
                let tri = index(path, &format!("{f}[0]"), &t[0])? as usize;
                let u = number(path, &format!("{f}[1]"), &t[1])?;
                let w = number(path, &format!("{f}[2]"), &t[2])?;
                let corners = tris.get(tri).ok_or_else(|| {
                    Error::parse(
                        path,
                        None,
                        format!(
                            "field `{f}`: triangle {tri}, but the rig has {} triangles",
                            tris.len()
                        ),
                    )
                })?;
                if u < -1e-9 || w < -1e-9 || u + w > 1.0 + 1e-9 {
                    return Err(Error::parse(
                        path,
                        None,
                        format!("field `{f}`: (u, v) = ({u}, {w}) is outside the triangle; expected u, v ≥ 0 and u + v ≤ 1"),
                    ));
                }
                out.push(Landmark {
                    vertices: *corners,
                    weights: [1.0 - u - w, u, w],
                });
            }
            out
        }
        (None, None) => {
            return Err(Error::parse(
                path,
                None,
                "has neither `vertices` nor `barycentric`; expected one of them",
            ))
        }
    };
    Ok(LandmarkSet {
        name,
        points,
        rigid,
    })
}

/// A landmark set as the JSON [`read_landmark_set`] reads (vertex sets as `vertices`, others
/// as weights; rigid landmarks when any).
pub fn landmark_set_to_json(set: &LandmarkSet) -> serde_json::Value {
    serde_json::to_value(set).expect("a landmark set serialises")
}

/// A landmark set recorded in a rig file (the form of [`landmark_set_to_json`]).
pub fn landmark_set_from_record(path: &Path, v: &serde_json::Value) -> Result<LandmarkSet> {
    serde_json::from_value(v.clone()).map_err(|e| {
        Error::parse(
            path,
            None,
            format!("its recorded landmark set is not readable: {e}"),
        )
    })
}

/// The key of a rig file's `extra` that holds its default landmark set (`rig import` of an
/// ICT-FaceKit folder: its 68).
pub const DEFAULT_KEY: &str = "landmarks";

/// The key of a rig file's `extra` that holds the view θ_T was fine-tuned for: `{"landmarks":
/// set, "camera": camera or null}` (`finetune --landmarks`).
pub const VIEW_KEY: &str = "tracking_view";

/// A rig file's default landmark set (`path` names the file in errors).
pub fn default_set(meta: &crate::io::RigMeta, path: &Path) -> Result<Option<LandmarkSet>> {
    meta.extra
        .get(DEFAULT_KEY)
        .map(|v| landmark_set_from_record(path, v))
        .transpose()
}

/// The view a rig file's θ_T was fine-tuned for: its landmark set and camera (None: 3D).
pub fn tracking_view(
    meta: &crate::io::RigMeta,
    path: &Path,
) -> Result<Option<(LandmarkSet, Option<Camera>)>> {
    let Some(v) = meta.extra.get(VIEW_KEY) else {
        return Ok(None);
    };
    let set = landmark_set_from_record(path, &v["landmarks"])?;
    let cam = match &v["camera"] {
        serde_json::Value::Null => None,
        c => Some(serde_json::from_value::<Camera>(c.clone()).map_err(|e| {
            Error::parse(
                path,
                None,
                format!("its recorded tracking camera is not readable: {e}"),
            )
        })?),
    };
    Ok(Some((set, cam)))
}

/// The record of [`tracking_view`].
pub fn view_record(set: &LandmarkSet, camera: Option<&Camera>) -> serde_json::Value {
    serde_json::json!({"landmarks": landmark_set_to_json(set), "camera": camera})
}

/// A camera from JSON (`K`, `R`, `t`, optional `dist`; `width` and `height` are allowed and
/// ignored), checked ([`Camera::check`]).
pub fn read_camera(path: &Path) -> Result<Camera> {
    let mut v = read_json(path)?;
    if let Some(o) = v.as_object_mut() {
        o.remove("width");
        o.remove("height");
        for k in o.keys() {
            if !["K", "R", "t", "dist"].contains(&k.as_str()) {
                return Err(Error::parse(
                    path,
                    None,
                    format!("unknown field `{k}`; expected `K`, `R`, `t` and optionally `dist`, `width`, `height`"),
                ));
            }
        }
    }
    let cam: Camera = serde_json::from_value(v).map_err(|e| {
        Error::parse(
            path,
            None,
            format!("not a camera ({e}); expected {{\"K\": 3×3, \"R\": 3×3, \"t\": [3], \"dist\": [k1, k2, p1, p2, k3]}}"),
        )
    })?;
    cam.check(&path.display().to_string())?;
    Ok(cam)
}

/// Writes a camera as [`read_camera`] reads it (atomically).
pub fn write_camera(path: &Path, cam: &Camera) -> Result<()> {
    write_json(
        path,
        &serde_json::to_value(cam).expect("a camera serialises"),
    )
}

/// Writes a landmark set as [`read_landmark_set`] reads it (atomically): `vertices` when every
/// landmark is a vertex, else the weights form.
pub fn write_landmark_set(path: &Path, set: &LandmarkSet) -> Result<()> {
    let verts: Option<Vec<u32>> = set
        .points
        .iter()
        .map(|l| (l.weights[0] == 1.0).then_some(l.vertices[0]))
        .collect();
    let v = match verts {
        Some(v) => serde_json::json!({"name": set.name, "vertices": v, "rigid": set.rigid}),
        None => landmark_set_to_json(set),
    };
    write_json(path, &v)
}

fn write_json(path: &Path, v: &serde_json::Value) -> Result<()> {
    super::atomic_write(path, |w| {
        let s = serde_json::to_string_pretty(v).expect("JSON serialises");
        w.write_all(s.as_bytes()).map_err(|e| Error::io(path, e))
    })
}

/// Landmark frames: F frames of K landmarks, `dim` values each (2: pixels, 3: points).
#[derive(Clone, Debug)]
pub struct LandmarkFrames {
    /// 2 or 3.
    pub dim: usize,
    /// Each frame flat (K·dim).
    pub frames: Vec<Vec<f64>>,
}

/// Reads landmark frames of `k` landmarks: `.npy` of shape (F, K, 2) or (F, K, 3), or CSV
/// `frame,x0,y0,…` (with `z0, …` for 3D; the header is optional, and without one the column
/// count tells). Every value must be finite: a NaN names its frame and landmark.
pub fn read_landmark_frames(path: &Path, k: usize) -> Result<LandmarkFrames> {
    let out = match super::extension(path).as_str() {
        "npy" => {
            let a = super::npy::read_array(path, None)?;
            let dim = match a.shape.as_slice() {
                [_, kk, d @ (2 | 3)] if *kk == k => *d,
                [_, kk, 2 | 3] => {
                    return Err(Error::parse(
                        path,
                        None,
                        format!("holds {kk} landmarks per frame, but the landmark set has {k}"),
                    ))
                }
                s => {
                    return Err(Error::parse(
                        path,
                        None,
                        format!("has shape {s:?}; expected (frames, {k}, 2) pixels or (frames, {k}, 3) points"),
                    ))
                }
            };
            LandmarkFrames {
                dim,
                frames: a.data.chunks(k * dim).map(<[f64]>::to_vec).collect(),
            }
        }
        "csv" => read_csv(path, k)?,
        e => {
            return Err(Error::parse(
                path,
                None,
                format!("landmark frames of extension `{e}`; expected .npy (F, K, 2|3) or .csv"),
            ))
        }
    };
    let dim = out.dim;
    for (f, fr) in out.frames.iter().enumerate() {
        if let Some(i) = fr.iter().position(|x| !x.is_finite()) {
            return Err(Error::parse(
                path,
                None,
                format!(
                    "frame {f}, landmark {}: coordinate {} is {}; expected finite {}",
                    i / dim,
                    ["x", "y", "z"][i % dim],
                    fr[i],
                    if dim == 2 { "pixels" } else { "points" }
                ),
            ));
        }
    }
    if out.frames.is_empty() {
        return Err(Error::parse(
            path,
            None,
            "holds no frame; expected at least one",
        ));
    }
    Ok(out)
}

fn read_csv(path: &Path, k: usize) -> Result<LandmarkFrames> {
    let text = crate::files::read_to_string(path)?;
    let mut dim = None;
    let mut frames = Vec::new();
    for (ln, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let cells: Vec<&str> = line.split(',').map(str::trim).collect();
        if frames.is_empty() && dim.is_none() && cells[0].parse::<f64>().is_err() {
            // The header.
            dim = Some(if cells.contains(&"z0") { 3 } else { 2 });
            if cells.len() != 1 + k * dim.unwrap() {
                return Err(Error::parse(
                    path,
                    Some(ln + 1),
                    format!(
                        "the header has {} columns; expected frame and {} coordinates of {k} landmarks",
                        cells.len(),
                        k * dim.unwrap()
                    ),
                ));
            }
            continue;
        }
        let d = *dim.get_or_insert_with(|| if cells.len() == 1 + 3 * k { 3 } else { 2 });
        if cells.len() != 1 + k * d {
            return Err(Error::parse(
                path,
                Some(ln + 1),
                format!(
                    "{} columns; expected frame and {} coordinates ({k} landmarks × {d})",
                    cells.len(),
                    k * d
                ),
            ));
        }
        let mut row = Vec::with_capacity(k * d);
        for (i, c) in cells[1..].iter().enumerate() {
            let x = if c.eq_ignore_ascii_case("nan") || c.is_empty() {
                f64::NAN
            } else {
                c.parse::<f64>().map_err(|_| {
                    Error::parse(
                        path,
                        Some(ln + 1),
                        format!("landmark {}, `{c}` is not a number", i / d),
                    )
                })?
            };
            row.push(x);
        }
        frames.push(row);
    }
    Ok(LandmarkFrames {
        dim: dim.unwrap_or(2),
        frames,
    })
}

/// Writes landmark frames as `.npy` (F, K, dim) or CSV `frame,x0,y0,…` (atomically).
pub fn write_landmark_frames(path: &Path, frames: &LandmarkFrames) -> Result<()> {
    let dim = frames.dim;
    let k = frames.frames.first().map_or(0, |f| f.len() / dim);
    if super::extension(path) == "csv" {
        return super::atomic_write(path, |w| {
            let axes = ["x", "y", "z"];
            let mut head = vec!["frame".to_string()];
            for i in 0..k {
                head.extend((0..dim).map(|d| format!("{}{i}", axes[d])));
            }
            writeln!(w, "{}", head.join(",")).map_err(|e| Error::io(path, e))?;
            for (f, fr) in frames.frames.iter().enumerate() {
                let cells: Vec<String> = fr.iter().map(|x| format!("{x}")).collect();
                writeln!(w, "{f},{}", cells.join(",")).map_err(|e| Error::io(path, e))?;
            }
            Ok(())
        });
    }
    let flat: Vec<f64> = frames.frames.iter().flatten().copied().collect();
    super::npy::write_npy_f64(path, &[frames.frames.len(), k, dim], &flat)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("facecal-lm-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn sets_cameras_and_frames_round_trip_and_bad_ones_name_the_culprit() {
        let d = tmp("rt");
        let set = LandmarkSet::from_vertices("s", &[3, 1, 4]);
        write_landmark_set(&d.join("s.json"), &set).unwrap();
        assert_eq!(read_landmark_set(&d.join("s.json"), 10, None).unwrap(), set);
        let e = read_landmark_set(&d.join("s.json"), 4, None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("landmark 2 uses vertex 4"), "{e}");
        std::fs::write(
            d.join("b.json"),
            r#"{"barycentric": [[0, 0.2, 0.3], [1, 0.9, 0.3]]}"#,
        )
        .unwrap();
        let tris = [[0, 1, 2], [2, 3, 4]];
        let e = read_landmark_set(&d.join("b.json"), 10, Some(&tris))
            .unwrap_err()
            .to_string();
        assert!(e.contains("barycentric[1]") && e.contains("outside"), "{e}");
        std::fs::write(d.join("b.json"), r#"{"barycentric": [[1, 0.2, 0.3]]}"#).unwrap();
        let b = read_landmark_set(&d.join("b.json"), 10, Some(&tris)).unwrap();
        assert_eq!(b.points[0].vertices, [2, 3, 4]);
        assert!((b.points[0].weights[0] - 0.5).abs() < 1e-12);

        let cam = Camera::frontal([0.0, 0.0, 0.0], 50.0, 1000.0, [640.0, 480.0]);
        write_camera(&d.join("c.json"), &cam).unwrap();
        assert_eq!(read_camera(&d.join("c.json")).unwrap(), cam);
        std::fs::write(
            d.join("c2.json"),
            r#"{"K": [[0,0,320],[0,1000,240],[0,0,1]], "R": [[1,0,0],[0,1,0],[0,0,1]], "t": [0,0,50]}"#,
        )
        .unwrap();
        let e = read_camera(&d.join("c2.json")).unwrap_err().to_string();
        assert!(e.contains("c2.json") && e.contains("not invertible"), "{e}");

        let fr = LandmarkFrames {
            dim: 2,
            frames: vec![vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]; 2],
        };
        for ext in ["npy", "csv"] {
            let p = d.join(format!("f.{ext}"));
            write_landmark_frames(&p, &fr).unwrap();
            let back = read_landmark_frames(&p, 3).unwrap();
            assert_eq!((back.dim, back.frames), (2, fr.frames.clone()));
            let e = read_landmark_frames(&p, 4).unwrap_err().to_string();
            assert!(e.contains('4') && e.contains("f."), "{e}");
        }
        std::fs::write(d.join("n.csv"), "frame,x0,y0\n0,1,2\n1,nan,3\n").unwrap();
        let e = read_landmark_frames(&d.join("n.csv"), 1)
            .unwrap_err()
            .to_string();
        assert!(e.contains("frame 1, landmark 0"), "{e}");
        let _ = std::fs::remove_dir_all(d);
    }
}
