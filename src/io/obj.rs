//! Wavefront OBJ: a small, strict reader (positions, polygons of any arity, `vt` texture
//! coordinates with their own indices) and a writer.
//!
//! Why not `tobj`: with separate `vt` indices (`single_index: false`) it re-indexes vertices
//! per `usemtl`/`o`/`g` group, which breaks the vertex order blendshape folders rely on (ICT's
//! neutral has 8 material groups), and its errors carry no line number. This reader keeps the
//! file's vertex order exactly, parses in one pass, and names file + line in every error.
//!
//! Accepted statements: `v x y z [w|r g b]`, `vt u [v [w]]`, `f` (`i`, `i/t`, `i//n`, `i/t/n`,
//! negative = relative), ignored: `vn`, `vp`, `l`, `p`, `g`, `o`, `s`, `usemtl`, `mtllib`,
//! and the free-form curve statements. Anything else is an error (so a non-OBJ file is
//! rejected at its first line rather than read as an empty mesh).

use crate::error::{Error, Result};
use crate::io::atomic_write;
use crate::rig::Topology;
use std::io::Write;
use std::path::Path;

/// A mesh read from a file: positions (3·V, f64) and, when the file has polygons, topology.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    /// xyz per vertex, flattened.
    pub positions: Vec<f64>,
    /// Polygons and UVs; None for a point cloud (no `f` statement).
    pub topology: Option<Topology>,
}

impl Mesh {
    /// Number of vertices.
    pub fn n_vertices(&self) -> usize {
        self.positions.len() / 3
    }
}

/// Reads an OBJ file. Errors (with file and line): unreadable or empty file, invalid UTF-8,
/// unknown statement, missing or malformed numbers, NaN/Inf, face indices out of range,
/// faces with fewer than 3 corners, a file with no vertex.
pub fn read_obj(path: &Path) -> Result<Mesh> {
    let bytes = crate::files::read(path)?;
    parse_obj(path, &bytes)
}

/// Parses OBJ text from memory; `path` is only used in error messages.
pub fn parse_obj(path: &Path, bytes: &[u8]) -> Result<Mesh> {
    if bytes.is_empty() {
        return Err(Error::parse(path, None, "is empty; expected an OBJ mesh"));
    }
    let text = std::str::from_utf8(bytes).map_err(|e| {
        let line = bytes[..e.valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count()
            + 1;
        Error::parse(
            path,
            Some(line),
            "is not text (invalid UTF-8); expected an OBJ mesh",
        )
    })?;
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut obj = ObjState::default();
    let n_lines = text.lines().count();
    let unterminated = !text.ends_with('\n');
    for (k, raw) in text.lines().enumerate() {
        let lineno = k + 1;
        let cut = if unterminated && lineno == n_lines && !raw.contains("truncated") {
            " (last line, without a newline: truncated file?)"
        } else {
            ""
        };
        let line = match raw.find('#') {
            Some(i) => &raw[..i],
            None => raw,
        };
        let mut it = line.split_ascii_whitespace();
        let Some(tag) = it.next() else { continue };
        let err = |msg: String| {
            let cut = if msg.contains("truncated") { "" } else { cut };
            Error::parse(path, Some(lineno), format!("{msg}{cut}"))
        };
        match tag {
            "v" => obj.vertex(it, &err)?,
            "vt" => obj.texcoord(it, &err)?,
            "f" => obj.face(it, &err)?,
            "vn" | "vp" | "l" | "p" | "g" | "o" | "s" | "usemtl" | "mtllib" | "cstype" | "deg"
            | "bmat" | "step" | "curv" | "curv2" | "surf" | "parm" | "trim" | "hole" | "scrv"
            | "sp" | "end" | "con" | "mg" | "lod" | "bevel" | "c_interp" | "d_interp"
            | "usemap" | "maplib" | "shadow_obj" | "trace_obj" | "ctech" | "stech" => {}
            other => {
                let shown: String = other.chars().take(20).collect();
                return Err(err(format!(
                    "unknown statement `{shown}`; expected an OBJ mesh (v, vt, f, …)"
                )));
            }
        }
    }
    obj.finish(path)
}

/// What [`parse_obj`] has read so far.
#[derive(Default)]
struct ObjState {
    positions: Vec<f64>,
    uvs: Vec<[f32; 2]>,
    faces: Vec<Vec<u32>>,
    face_uvs: Vec<Vec<u32>>,
    faces_without_uv: usize,
}

/// An error at the current line.
type LineErr<'a> = &'a dyn Fn(String) -> Error;

impl ObjState {
    /// `v x y z`.
    fn vertex<'t>(&mut self, mut it: impl Iterator<Item = &'t str>, err: LineErr) -> Result<()> {
        for axis in ["x", "y", "z"] {
            let tok = it.next().ok_or_else(|| {
                err(format!(
                    "vertex has no {axis} coordinate; expected `v x y z` (truncated file?)"
                ))
            })?;
            self.positions
                .push(parse_finite(tok).map_err(|m| err(format!("vertex {axis}: {m}")))?);
        }
        Ok(())
    }

    /// `vt u [v]`.
    fn texcoord<'t>(&mut self, mut it: impl Iterator<Item = &'t str>, err: LineErr) -> Result<()> {
        let u = it
            .next()
            .ok_or_else(|| err("texture coordinate has no u; expected `vt u v`".into()))?;
        let u = parse_finite(u).map_err(|m| err(format!("texture u: {m}")))?;
        let v = match it.next() {
            Some(t) => parse_finite(t).map_err(|m| err(format!("texture v: {m}")))?,
            None => 0.0,
        };
        // Stored as f32: a finite f64 beyond its range would become infinite.
        if !((u as f32).is_finite() && (v as f32).is_finite()) {
            return Err(err(format!(
                "texture coordinate ({u:e}, {v:e}) is beyond the f32 range; expected a UV (usually 0-1)"
            )));
        }
        self.uvs.push([u as f32, v as f32]);
        Ok(())
    }

    /// `f v[/vt[/vn]] …`, at least 3 corners, texture indices on all corners or none.
    fn face<'t>(&mut self, it: impl Iterator<Item = &'t str>, err: LineErr) -> Result<()> {
        let nv = self.positions.len() / 3;
        let mut f = Vec::with_capacity(4);
        let mut fu = Vec::with_capacity(4);
        let mut corners = 0usize;
        for tok in it {
            corners += 1;
            let mut parts = tok.split('/');
            let vi = parts.next().unwrap_or("");
            f.push(
                resolve_index(vi, nv)
                    .map_err(|m| err(format!("face corner `{tok}`: vertex {m}")))?,
            );
            match parts.next() {
                Some(t) if !t.is_empty() => fu.push(
                    resolve_index(t, self.uvs.len())
                        .map_err(|m| err(format!("face corner `{tok}`: texture {m}")))?,
                ),
                _ => {}
            }
        }
        if corners < 3 {
            return Err(err(format!(
                "face has {corners} corner(s); expected at least 3 (truncated file?)"
            )));
        }
        if !fu.is_empty() && fu.len() != f.len() {
            return Err(err(
                "face gives texture indices for some corners only; expected all or none".into(),
            ));
        }
        if fu.is_empty() {
            self.faces_without_uv += 1;
        }
        self.faces.push(f);
        self.face_uvs.push(fu);
        Ok(())
    }

    /// The mesh: UVs kept only when every face has them.
    fn finish(self, path: &Path) -> Result<Mesh> {
        let ObjState {
            positions,
            uvs,
            faces,
            face_uvs,
            faces_without_uv,
        } = self;
        if positions.is_empty() {
            return Err(Error::parse(
                path,
                None,
                "has no vertex (`v` line); expected an OBJ mesh",
            ));
        }
        let topology = if faces.is_empty() {
            None
        } else if faces_without_uv > 0 {
            if faces_without_uv < faces.len() {
                tracing::warn!(
                    "{}: {} of {} faces have no texture coordinates; UVs dropped",
                    path.display(),
                    faces_without_uv,
                    faces.len()
                );
            }
            Some(Topology {
                faces,
                uvs: Vec::new(),
                face_uvs: Vec::new(),
            })
        } else {
            Some(Topology {
                faces,
                uvs,
                face_uvs,
            })
        };
        Ok(Mesh {
            positions,
            topology,
        })
    }
}

fn parse_finite(tok: &str) -> std::result::Result<f64, String> {
    match tok.parse::<f64>() {
        Ok(x) if x.is_finite() => Ok(x),
        Ok(x) => Err(format!("`{tok}` is {x}; expected a finite number")),
        Err(_) => Err(format!("`{tok}` is not a number")),
    }
}

/// 1-based (or negative, relative) OBJ index → 0-based, checked against `n` items so far.
fn resolve_index(tok: &str, n: usize) -> std::result::Result<u32, String> {
    let i: i64 = tok
        .parse()
        .map_err(|_| format!("index `{tok}` is not an integer"))?;
    let idx = if i > 0 {
        i - 1
    } else if i < 0 {
        n as i64 + i
    } else {
        return Err("index 0 is invalid (OBJ indices start at 1)".into());
    };
    if idx < 0 || idx as usize >= n {
        return Err(format!(
            "index {i} is out of range: {n} defined before this line"
        ));
    }
    Ok(idx as u32)
}

/// Writes an OBJ file (atomically): `v` lines at full f64 precision (shortest round-trip
/// representation), and, with `topology`, `vt` lines and `f` lines (`v/vt` when UVs exist).
pub fn write_obj(path: &Path, positions: &[f64], topology: Option<&Topology>) -> Result<()> {
    if positions.len() % 3 != 0 {
        return Err(Error::shape(
            format!("positions for {}", path.display()),
            "a multiple of 3 coordinates",
            positions.len(),
        ));
    }
    let nv = positions.len() / 3;
    if let Some(t) = topology {
        check_topology(t, nv).map_err(|m| Error::invalid(format!("{}: {m}", path.display())))?;
    }
    atomic_write(path, |w| {
        let io = |e| Error::io(path, e);
        writeln!(w, "# written by facecal {}", env!("CARGO_PKG_VERSION")).map_err(io)?;
        for p in positions.chunks_exact(3) {
            writeln!(w, "v {} {} {}", p[0], p[1], p[2]).map_err(io)?;
        }
        if let Some(t) = topology {
            let with_uv = !t.face_uvs.is_empty();
            if with_uv {
                for uv in &t.uvs {
                    writeln!(w, "vt {} {}", uv[0], uv[1]).map_err(io)?;
                }
            }
            for (k, f) in t.faces.iter().enumerate() {
                w.write_all(b"f").map_err(io)?;
                for (c, &v) in f.iter().enumerate() {
                    if with_uv {
                        write!(w, " {}/{}", v + 1, t.face_uvs[k][c] + 1).map_err(io)?;
                    } else {
                        write!(w, " {}", v + 1).map_err(io)?;
                    }
                }
                w.write_all(b"\n").map_err(io)?;
            }
        }
        Ok(())
    })
}

/// Checks that a topology indexes `nv` vertices and its UV tables agree; Err names the problem.
pub fn check_topology(t: &Topology, nv: usize) -> std::result::Result<(), String> {
    for (k, f) in t.faces.iter().enumerate() {
        if f.len() < 3 {
            return Err(format!(
                "face {k} has {} corners; expected at least 3",
                f.len()
            ));
        }
        if let Some(&v) = f.iter().find(|&&v| v as usize >= nv) {
            return Err(format!(
                "face {k} uses vertex {v}; the mesh has {nv} vertices"
            ));
        }
    }
    if let Some(k) = t
        .uvs
        .iter()
        .position(|uv| !(uv[0].is_finite() && uv[1].is_finite()))
    {
        return Err(format!(
            "UV {k} (`uvs` row {k}) is ({}, {}); expected finite texture coordinates",
            t.uvs[k][0], t.uvs[k][1]
        ));
    }
    if !t.face_uvs.is_empty() {
        if t.face_uvs.len() != t.faces.len() {
            return Err(format!(
                "{} faces but {} UV faces; expected the same number",
                t.faces.len(),
                t.face_uvs.len()
            ));
        }
        for (k, (f, fu)) in t.faces.iter().zip(&t.face_uvs).enumerate() {
            if f.len() != fu.len() {
                return Err(format!(
                    "face {k}: {} corners but {} UV indices",
                    f.len(),
                    fu.len()
                ));
            }
            if let Some(&u) = fu.iter().find(|&&u| u as usize >= t.uvs.len()) {
                return Err(format!(
                    "face {k} uses UV {u}; there are {} UVs",
                    t.uvs.len()
                ));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(s: &str) -> Result<Mesh> {
        parse_obj(Path::new("t.obj"), s.as_bytes())
    }

    #[test]
    fn quads_and_separate_uv_indices_round_trip() {
        let src = "# c\nmtllib x.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 2 0 0\n\
                   vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0.5 0.5\nvt 0.25 0.75\nusemtl A\n\
                   f 1/1 2/2 3/3 4/4\nusemtl B\nf 2/5 5/6 3/3\n";
        let m = parse(src).unwrap();
        assert_eq!(m.n_vertices(), 5);
        let t = m.topology.clone().unwrap();
        assert_eq!(t.faces, vec![vec![0, 1, 2, 3], vec![1, 4, 2]]);
        assert_eq!(t.face_uvs, vec![vec![0, 1, 2, 3], vec![4, 5, 2]]);
        assert_eq!(t.uvs.len(), 6);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.obj");
        write_obj(&p, &m.positions, m.topology.as_ref()).unwrap();
        assert_eq!(read_obj(&p).unwrap(), m);
    }

    #[test]
    fn negative_indices_and_normals() {
        let m = parse("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf -3//1 -2//1 -1//1\n").unwrap();
        assert_eq!(m.topology.unwrap().faces, vec![vec![0, 1, 2]]);
    }

    #[test]
    fn bom_and_crlf_are_accepted() {
        let m = parse("\u{feff}v 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nf 1 2 3\r\n").unwrap();
        assert_eq!(m.n_vertices(), 3);
        assert_eq!(m.topology.unwrap().faces, vec![vec![0, 1, 2]]);
    }

    #[test]
    fn point_cloud_has_no_topology() {
        let m = parse("v 0 0 0\nv 1e-3 2.5 -7\n").unwrap();
        assert!(m.topology.is_none());
        assert_eq!(m.positions, vec![0.0, 0.0, 0.0, 1e-3, 2.5, -7.0]);
    }

    #[test]
    fn bad_inputs_name_the_line() {
        let cases = [
            ("", "empty"),
            ("v 0 0 0\nv 1 nan 0\n", ":2"),
            ("v 0 0 0\nv 1 inf 0\n", "finite"),
            ("v 0 0 0\nv 1 0", "truncated"),
            ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/", "truncated"),
            ("v 0 0 0\nf 1 2 3\n", "out of range"),
            ("hello world\n", "unknown statement"),
            ("v 0 0 x\n", "not a number"),
            ("# only a comment\n", "no vertex"),
            ("v 0 0 0\nv 0 0 0\nv 0 0 0\nf 1 2\n", "corner"),
        ];
        for (src, needle) in cases {
            let e = parse(src).unwrap_err().to_string();
            assert!(e.contains("t.obj"), "{e}");
            assert!(e.contains(needle), "`{src}` → {e}");
        }
        let e = parse_obj(Path::new("b.obj"), &[0xff, 0xfe, 0, 1]).unwrap_err();
        assert!(e.to_string().contains("not text"));
    }
}
