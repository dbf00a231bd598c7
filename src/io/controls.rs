//! Control tables: one row of control values per frame, in CSV, JSON or `.npy`.
//!
//! - CSV: a header `frame,<control names…>` (the `frame` column is optional; columns in any
//!   order; a subset of the rig's controls is fine — missing controls are 0), one row per frame.
//! - JSON: `{"controls": [names], "frames": [[values…], …], "fps": 30}` (`fps` optional);
//!   each frame lists one value per name, in the order of `controls`.
//! - `.npy` / `.npz`: an (F, n) array (or (n,) for one frame) whose columns are the rig's
//!   controls in rig order (the file carries no names).

use crate::error::{Error, Result};
use crate::io::{atomic_write, extension, npy};
use std::collections::HashMap;
use std::path::Path;

/// Frames of control values, columns named.
#[derive(Clone, Debug, PartialEq)]
pub struct ControlTable {
    /// Column names (after [`read_controls`]: the rig's control names, in rig order).
    pub names: Vec<String>,
    /// One row per frame, one value per name.
    pub frames: Vec<Vec<f64>>,
    /// Frame numbers (CSV `frame` column); 0, 1, 2… when the file has none.
    pub frame_ids: Vec<i64>,
    /// Frames per second, when the file says.
    pub fps: Option<f64>,
}

impl ControlTable {
    /// A table with frame numbers 0, 1, 2….
    pub fn new(names: Vec<String>, frames: Vec<Vec<f64>>) -> Self {
        let frame_ids = (0..frames.len() as i64).collect();
        ControlTable {
            names,
            frames,
            frame_ids,
            fps: None,
        }
    }
    /// Number of frames.
    pub fn n_frames(&self) -> usize {
        self.frames.len()
    }
}

/// Reads a control table (CSV / JSON / `.npy` / `.npz` by extension) and maps its columns onto
/// `control_names` (the rig's controls): the result's columns are exactly `control_names`.
/// Missing controls are 0; a column naming no control is an error that lists the known names.
pub fn read_controls(path: &Path, control_names: &[String]) -> Result<ControlTable> {
    let bytes = crate::files::read(path)?;
    parse_controls(path, &bytes, control_names)
}

/// Parses a control table from memory (format by the extension of `path`, which names the file
/// in errors) and maps its columns onto `control_names`, as [`read_controls`] does.
pub fn parse_controls(path: &Path, bytes: &[u8], control_names: &[String]) -> Result<ControlTable> {
    let raw = parse_controls_raw(path, bytes, Some(control_names))?;
    let index: HashMap<&str, usize> = control_names
        .iter()
        .enumerate()
        .map(|(i, n)| (n.as_str(), i))
        .collect();
    let mut map = Vec::with_capacity(raw.names.len());
    for name in &raw.names {
        match index.get(name.as_str()) {
            Some(&i) => map.push(i),
            None => {
                return Err(Error::parse(
                    path,
                    None,
                    format!(
                        "column `{name}` is not a control of the rig; known controls: {}",
                        control_names.join(", ")
                    ),
                ))
            }
        }
    }
    let frames = raw
        .frames
        .iter()
        .map(|row| {
            let mut full = vec![0.0; control_names.len()];
            for (&i, &x) in map.iter().zip(row) {
                full[i] = x;
            }
            full
        })
        .collect();
    Ok(ControlTable {
        names: control_names.to_vec(),
        frames,
        frame_ids: raw.frame_ids,
        fps: raw.fps,
    })
}

/// Reads a control table with the file's own columns. `.npy` files carry no names: they need
/// `names` (their column count must match).
pub fn read_controls_raw(path: &Path, names: Option<&[String]>) -> Result<ControlTable> {
    let bytes = crate::files::read(path)?;
    parse_controls_raw(path, &bytes, names)
}

/// Parses a control table from memory with the file's own columns (format by the extension of
/// `path`, which names the file in errors), as [`read_controls_raw`] does.
pub fn parse_controls_raw(
    path: &Path,
    bytes: &[u8],
    names: Option<&[String]>,
) -> Result<ControlTable> {
    let table = match extension(path).as_str() {
        "csv" => parse_csv(path, bytes)?,
        "json" => parse_json(path, bytes)?,
        "npy" | "npz" => {
            let a = npy::parse_array_bytes(path, bytes, None)?;
            let names = names.ok_or_else(|| {
                Error::parse(
                    path,
                    None,
                    "an array of controls needs the rig's control names",
                )
            })?;
            let n = names.len();
            let rows = match a.shape.as_slice() {
                [m] if *m == n => 1,
                [f, m] if *m == n => *f,
                s => {
                    return Err(Error::parse(
                        path,
                        None,
                        format!(
                            "array shape {s:?}; expected (frames, {n}) for the rig's {n} controls"
                        ),
                    ))
                }
            };
            if let Some(k) = a.data.iter().position(|x| !x.is_finite()) {
                return Err(Error::parse(
                    path,
                    None,
                    format!(
                        "frame {}, control `{}` is not finite",
                        k / n.max(1),
                        names[k % n.max(1)]
                    ),
                ));
            }
            let frames = (0..rows)
                .map(|r| a.data[r * n..(r + 1) * n].to_vec())
                .collect();
            ControlTable::new(names.to_vec(), frames)
        }
        other => {
            return Err(Error::parse(
                path,
                None,
                format!(
                    "unknown control file extension `{other}`; expected .csv, .json, .npy or .npz"
                ),
            ))
        }
    };
    let mut seen = std::collections::HashSet::new();
    for n in &table.names {
        if !seen.insert(n.as_str()) {
            return Err(Error::parse(
                path,
                None,
                format!("control `{n}` appears twice"),
            ));
        }
    }
    Ok(table)
}

fn parse_csv(path: &Path, bytes: &[u8]) -> Result<ControlTable> {
    if bytes.iter().all(|b| b.is_ascii_whitespace()) {
        return Err(Error::parse(
            path,
            None,
            "is empty; expected a header `frame,<control names…>`",
        ));
    }
    let mut rdr = csv::ReaderBuilder::new()
        .has_headers(true)
        .trim(csv::Trim::All)
        .from_reader(bytes);
    // The line of a record from its byte offset: the csv crate's own line count is one
    // short after CRLF line ends (Live Link Face writes them).
    // Records come in order: the count resumes where the last one stopped (linear overall).
    let counted = std::cell::Cell::new((0usize, 1usize));
    let line_at = |p: &csv::Position| {
        let mut b = (p.byte() as usize).min(bytes.len());
        while b < bytes.len() && matches!(bytes[b], b'\r' | b'\n') {
            b += 1;
        }
        let (mut from, mut line) = counted.get();
        if b < from {
            (from, line) = (0, 1);
        }
        line += bytes[from..b].iter().filter(|&&c| c == b'\n').count();
        counted.set((b, line));
        line
    };
    let csv_err = |e: csv::Error| {
        let line = e.position().map(line_at);
        Error::parse(path, line, format!("malformed CSV: {e}"))
    };
    let header = rdr.headers().map_err(csv_err)?.clone();
    let mut frame_col = None;
    let mut names = Vec::new();
    let mut cols = Vec::new();
    for (k, h) in header.iter().enumerate() {
        if h.eq_ignore_ascii_case("frame") {
            if frame_col.is_some() {
                return Err(Error::parse(path, Some(1), "column `frame` appears twice"));
            }
            frame_col = Some(k);
        } else if h.is_empty() {
            return Err(Error::parse(
                path,
                Some(1),
                format!("column {} has an empty name", k + 1),
            ));
        } else {
            names.push(h.to_string());
            cols.push(k);
        }
    }
    let mut frames = Vec::new();
    let mut frame_ids = Vec::new();
    let mut seen_ids = std::collections::HashMap::new();
    for rec in rdr.records() {
        let rec = rec.map_err(csv_err)?;
        let line = rec.position().map(line_at);
        let mut row = Vec::with_capacity(cols.len());
        for (&k, name) in cols.iter().zip(&names) {
            let field = rec.get(k).unwrap_or("");
            let x = match field.parse::<f64>() {
                Ok(x) if x.is_finite() => x,
                _ => {
                    return Err(Error::parse(
                        path,
                        line,
                        format!(
                            "column `{name}` (column {}): `{field}` is not a finite number",
                            k + 1
                        ),
                    ))
                }
            };
            row.push(x);
        }
        let id = match frame_col {
            Some(k) => {
                let field = rec.get(k).unwrap_or("");
                field.parse::<i64>().map_err(|_| {
                    Error::parse(
                        path,
                        line,
                        format!(
                            "column `frame` (column {}): `{field}` is not an integer",
                            k + 1
                        ),
                    )
                })?
            }
            None => frames.len() as i64,
        };
        if let Some(&first) = seen_ids.get(&id) {
            return Err(Error::parse(
                path,
                line,
                format!(
                    "frame {id} appears twice (first on line {first}); expected each frame once"
                ),
            ));
        }
        seen_ids.insert(id, line.unwrap_or(0));
        frames.push(row);
        frame_ids.push(id);
    }
    Ok(ControlTable {
        names,
        frames,
        frame_ids,
        fps: None,
    })
}

#[derive(serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct JsonTable {
    controls: Vec<String>,
    frames: Vec<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    fps: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    frame_ids: Option<Vec<i64>>,
}

fn parse_json(path: &Path, bytes: &[u8]) -> Result<ControlTable> {
    let t: JsonTable = crate::files::json(bytes).map_err(|e| {
        Error::parse(
            path,
            Some(e.line()),
            format!("{e}; expected {{\"controls\": [names], \"frames\": [[values], …]}}"),
        )
    })?;
    for (f, row) in t.frames.iter().enumerate() {
        if row.len() != t.controls.len() {
            return Err(Error::parse(
                path,
                None,
                format!(
                    "frames[{f}] has {} values; expected {} (one per name in \"controls\")",
                    row.len(),
                    t.controls.len()
                ),
            ));
        }
    }
    let frame_ids = match t.frame_ids {
        Some(ids) if ids.len() == t.frames.len() => ids,
        Some(ids) => {
            return Err(Error::parse(
                path,
                None,
                format!(
                    "\"frame_ids\" has {} entries; expected {}",
                    ids.len(),
                    t.frames.len()
                ),
            ))
        }
        None => (0..t.frames.len() as i64).collect(),
    };
    let mut seen = std::collections::HashSet::with_capacity(frame_ids.len());
    if let Some(id) = frame_ids.iter().find(|&&id| !seen.insert(id)) {
        return Err(Error::parse(
            path,
            None,
            format!("\"frame_ids\": frame {id} appears twice; expected each frame once"),
        ));
    }
    if let Some(m) = t.fps.and_then(crate::io::fps_problem) {
        return Err(Error::parse(path, None, format!("\"fps\" is {m}")));
    }
    Ok(ControlTable {
        names: t.controls,
        frames: t.frames,
        frame_ids,
        fps: t.fps,
    })
}

/// Writes a control table, format by extension: `.csv` (header `frame,<names>`), `.json`, or
/// `.npy` (an (F, n) float64 array, names not stored). Atomic.
pub fn write_controls(path: &Path, table: &ControlTable) -> Result<()> {
    let n = table.names.len();
    if let Some(f) = table.frames.iter().position(|r| r.len() != n) {
        return Err(Error::shape(
            format!("frame {f} of the control table"),
            n,
            table.frames[f].len(),
        ));
    }
    match extension(path).as_str() {
        "csv" => atomic_write(path, |w| {
            let mut wr = csv::Writer::from_writer(w);
            let err = |e: csv::Error| Error::parse(path, None, format!("writing CSV: {e}"));
            let mut header = vec!["frame".to_string()];
            header.extend(table.names.iter().cloned());
            wr.write_record(&header).map_err(err)?;
            for (k, row) in table.frames.iter().enumerate() {
                let id = table.frame_ids.get(k).copied().unwrap_or(k as i64);
                let mut rec = vec![id.to_string()];
                rec.extend(row.iter().map(|x| x.to_string()));
                wr.write_record(&rec).map_err(err)?;
            }
            wr.flush().map_err(|e| Error::io(path, e))
        }),
        "json" => {
            // Frame numbers other than 0, 1, … are kept (CSV keeps them in its `frame` column).
            let plain = table.frame_ids.is_empty()
                || table
                    .frame_ids
                    .iter()
                    .enumerate()
                    .all(|(k, &id)| id == k as i64);
            let t = JsonTable {
                controls: table.names.clone(),
                frames: table.frames.clone(),
                fps: table.fps,
                frame_ids: (!plain).then(|| table.frame_ids.clone()),
            };
            let s = serde_json::to_string(&t)
                .map_err(|e| Error::invalid(format!("{}: {e}", path.display())))?;
            atomic_write(path, |w| {
                std::io::Write::write_all(w, s.as_bytes()).map_err(|e| Error::io(path, e))
            })
        }
        "npy" => {
            let data: Vec<f64> = table.frames.iter().flatten().copied().collect();
            npy::write_npy_f64(path, &[table.frames.len(), n], &data)
        }
        other => Err(Error::parse(
            path,
            None,
            format!("unknown control file extension `{other}`; expected .csv, .json or .npy"),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    /// JSON keeps frame numbers other than 0, 1, … as `frame_ids`, as CSV keeps them.
    #[test]
    fn json_tables_keep_their_frame_numbers() {
        let d = tempfile::tempdir().unwrap();
        let mut t = ControlTable::new(names(&["jawOpen"]), vec![vec![0.5], vec![0.25]]);
        t.frame_ids = vec![100, 101];
        let p = d.path().join("t.json");
        write_controls(&p, &t).unwrap();
        let back = read_controls(&p, &names(&["jawOpen"])).unwrap();
        assert_eq!(back.frame_ids, [100, 101]);
        t.frame_ids = vec![0, 1];
        write_controls(&p, &t).unwrap();
        assert!(!std::fs::read_to_string(&p).unwrap().contains("frame_ids"));
    }

    /// Errors name the line of the bad value with LF and CRLF line ends alike (the csv
    /// crate's own count is one short after CRLF).
    #[test]
    fn csv_errors_name_the_right_line() {
        for end in ["\n", "\r\n"] {
            let text = ["Timecode,jawOpen", "0,0.5", "1,0.25", "2,abc", ""].join(end);
            let e = parse_csv(Path::new("ll.csv"), text.as_bytes())
                .unwrap_err()
                .to_string();
            assert!(
                e.starts_with("ll.csv:4:") && e.contains("abc"),
                "{end:?}: {e}"
            );
            let text = ["jawOpen", "x", ""].join(end);
            let e = parse_csv(Path::new("ll.csv"), text.as_bytes())
                .unwrap_err()
                .to_string();
            assert!(e.starts_with("ll.csv:2:"), "{end:?}: {e}");
        }
    }

    #[test]
    fn csv_subset_any_order() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.csv");
        std::fs::write(&p, "jawOpen, frame ,\"a,b\"\n0.5,3,1\n0.25,4,0\n").unwrap();
        let rig = names(&["x", "a,b", "jawOpen"]);
        let t = read_controls(&p, &rig).unwrap();
        assert_eq!(t.frames, vec![vec![0.0, 1.0, 0.5], vec![0.0, 0.0, 0.25]]);
        assert_eq!(t.frame_ids, vec![3, 4]);
    }

    #[test]
    fn csv_errors_name_file_line_column() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.csv");
        let rig = names(&["a", "b"]);
        std::fs::write(&p, "frame,a,zzz\n0,1,2\n").unwrap();
        let e = read_controls(&p, &rig).unwrap_err().to_string();
        assert!(
            e.contains("c.csv") && e.contains("zzz") && e.contains("known controls: a, b"),
            "{e}"
        );
        std::fs::write(&p, "frame,a,b\n0,1,2\n1,0.5,oops\n").unwrap();
        let e = read_controls(&p, &rig).unwrap_err().to_string();
        assert!(
            e.contains("c.csv:3") && e.contains("column `b`") && e.contains("oops"),
            "{e}"
        );
        std::fs::write(&p, "frame,a,b\n0,1,nan\n").unwrap();
        assert!(read_controls(&p, &rig)
            .unwrap_err()
            .to_string()
            .contains("finite"));
        std::fs::write(&p, "frame,a,a\n0,1,2\n").unwrap();
        assert!(read_controls(&p, &rig)
            .unwrap_err()
            .to_string()
            .contains("twice"));
        std::fs::write(&p, "frame,a,b\n0,1\n").unwrap();
        assert!(read_controls(&p, &rig)
            .unwrap_err()
            .to_string()
            .contains("c.csv"));
        std::fs::write(&p, "").unwrap();
        assert!(read_controls(&p, &rig)
            .unwrap_err()
            .to_string()
            .contains("empty"));
    }

    #[test]
    fn json_and_npy_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let rig = names(&["a", "b", "c"]);
        let mut t = ControlTable::new(rig.clone(), vec![vec![0.1, 0.2, 0.3], vec![1.0, 0.0, -0.5]]);
        for ext in ["csv", "json", "npy"] {
            let p = dir.path().join(format!("t.{ext}"));
            t.fps = if ext == "json" { Some(24.0) } else { None };
            write_controls(&p, &t).unwrap();
            let back = read_controls(&p, &rig).unwrap();
            assert_eq!(back, t, "{ext}");
        }
        let p = dir.path().join("bad.json");
        std::fs::write(&p, r#"{"controls": ["a","b"], "frames": [[1,2],[3]]}"#).unwrap();
        let e = read_controls(&p, &rig).unwrap_err().to_string();
        assert!(e.contains("frames[1]"), "{e}");
        std::fs::write(&p, "[1,2]").unwrap();
        assert!(read_controls(&p, &rig)
            .unwrap_err()
            .to_string()
            .contains("bad.json:1"));
        let q = dir.path().join("w.npy");
        npy::write_npy_f64(&q, &[2, 2], &[0.0; 4]).unwrap();
        assert!(read_controls(&q, &rig)
            .unwrap_err()
            .to_string()
            .contains("(frames, 3)"));
    }
}
