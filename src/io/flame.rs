//! FLAME-structured NPZ models (Section 6.3): the reader and the writer of
//! [`FlameModel`], and the inputs of its import as a semantic
//! [`PcaRig`](crate::rig::PcaRig) (units, the semantic map,
//! its offset and the identity β, each checked against the model).

use crate::error::{Error, Result};
use crate::rig::pca::FlameModel;
use faer::Mat;
use std::path::Path;

fn npz_err(path: &Path, msg: impl Into<String>) -> Error {
    Error::parse(path, None, msg)
}

/// Reads one array as f64 (C order) with its shape; floats and integers of any size.
fn read_array<R: std::io::Read + std::io::Seek>(
    npz: &mut npyz::npz::NpzArchive<R>,
    path: &Path,
    key: &str,
) -> Result<(Vec<f64>, Vec<usize>)> {
    use npyz::{DType, TypeChar};
    let npy = npz
        .by_name(key)
        .map_err(|e| npz_err(path, format!("array `{key}`: {e}")))?
        .ok_or_else(|| npz_err(path, format!("missing key `{key}`")))?;
    let shape: Vec<usize> = npy.shape().iter().map(|&d| d as usize).collect();
    let fortran = npy.order() == npyz::Order::Fortran;
    let ts = match npy.dtype() {
        DType::Plain(ts) => ts,
        other => {
            return Err(npz_err(
                path,
                format!("array `{key}`: unsupported dtype {other:?}"),
            ))
        }
    };
    let bad = |e: std::io::Error| npz_err(path, format!("array `{key}`: {e}"));
    let data: Vec<f64> = match (ts.type_char(), ts.size_field()) {
        (TypeChar::Float, 8) => npy.into_vec::<f64>().map_err(bad)?,
        (TypeChar::Float, 4) => npy
            .into_vec::<f32>()
            .map_err(bad)?
            .into_iter()
            .map(f64::from)
            .collect(),
        (TypeChar::Int, 8) => npy
            .into_vec::<i64>()
            .map_err(bad)?
            .into_iter()
            .map(|x| x as f64)
            .collect(),
        (TypeChar::Int, 4) => npy
            .into_vec::<i32>()
            .map_err(bad)?
            .into_iter()
            .map(f64::from)
            .collect(),
        (TypeChar::Uint, 8) => npy
            .into_vec::<u64>()
            .map_err(bad)?
            .into_iter()
            .map(|x| x as f64)
            .collect(),
        (TypeChar::Uint, 4) => npy
            .into_vec::<u32>()
            .map_err(bad)?
            .into_iter()
            .map(f64::from)
            .collect(),
        _ => {
            return Err(npz_err(
                path,
                format!("array `{key}`: unsupported dtype {ts}"),
            ))
        }
    };
    let data = if fortran && shape.len() > 1 {
        // Fortran → C order.
        let total = data.len();
        let mut out = vec![0.0; total];
        let mut idx = vec![0usize; shape.len()];
        for (c_pos, o) in out.iter_mut().enumerate() {
            let mut rem = c_pos;
            for d in (0..shape.len()).rev() {
                idx[d] = rem % shape[d];
                rem /= shape[d];
            }
            let mut f_pos = 0;
            for d in (0..shape.len()).rev() {
                f_pos = f_pos * shape[d] + idx[d];
            }
            *o = data[f_pos];
        }
        out
    } else {
        data
    };
    Ok((data, shape))
}

fn expect_shape(
    path: &Path,
    key: &str,
    shape: &[usize],
    expected: &[Option<usize>],
    what: &str,
) -> Result<()> {
    let ok = shape.len() == expected.len()
        && shape
            .iter()
            .zip(expected)
            .all(|(s, e)| e.is_none_or(|e| e == *s));
    if ok {
        Ok(())
    } else {
        Err(Error::shape(
            format!("{}: `{key}`", path.display()),
            what,
            format!("{shape:?}"),
        ))
    }
}

/// Reads a FLAME-structured NPZ (Section 6.3): keys `v_template` (V,3), `shapedirs` (V,3,D),
/// `posedirs` (V,3,P), `J_regressor` (J,V), `weights` (V,J), `kintree_table` (2,J) with parent
/// −1 or 2³²−1 for the root, `f` (F,3). `n_shape` is the number of identity directions at the
/// start of `shapedirs`; None means 300 when D ≥ 300 (FLAME), else 0. Errors name the key and
/// the expected shape; a kintree that is not a tree is rejected.
pub fn read_flame_npz(path: impl AsRef<Path>, n_shape: Option<usize>) -> Result<FlameModel> {
    let path = path.as_ref();
    let mut npz = npyz::npz::NpzArchive::open(path).map_err(|e| Error::io(path, e))?;
    let (v_template, sh) = read_array(&mut npz, path, "v_template")?;
    expect_shape(path, "v_template", &sh, &[None, Some(3)], "(V, 3)")?;
    let nv = sh[0];
    let (shapedirs, sh) = read_array(&mut npz, path, "shapedirs")?;
    expect_shape(
        path,
        "shapedirs",
        &sh,
        &[Some(nv), Some(3), None],
        &format!("(V = {nv}, 3, D) like v_template"),
    )?;
    let n_dirs = sh[2];
    let n_shape = n_shape.unwrap_or(if n_dirs >= 300 { 300 } else { 0 });
    if n_shape > n_dirs {
        return Err(Error::shape(
            format!("{}: `shapedirs` identity directions", path.display()),
            format!("at most D = {n_dirs}"),
            n_shape,
        ));
    }
    let (posedirs, sh) = read_array(&mut npz, path, "posedirs")?;
    expect_shape(
        path,
        "posedirs",
        &sh,
        &[Some(nv), Some(3), None],
        &format!("(V = {nv}, 3, P) like v_template"),
    )?;
    let n_pose = sh[2];
    let (j_regressor, sh) = read_array(&mut npz, path, "J_regressor")?;
    expect_shape(
        path,
        "J_regressor",
        &sh,
        &[None, Some(nv)],
        &format!("(J, V = {nv}) like v_template"),
    )?;
    let nj = sh[0];
    let (weights, sh) = read_array(&mut npz, path, "weights")?;
    expect_shape(
        path,
        "weights",
        &sh,
        &[Some(nv), Some(nj)],
        &format!("(V = {nv}, J = {nj}) like v_template and J_regressor"),
    )?;
    let (kt, sh) = read_array(&mut npz, path, "kintree_table")?;
    expect_shape(
        path,
        "kintree_table",
        &sh,
        &[Some(2), Some(nj)],
        &format!("(2, J = {nj}) like J_regressor"),
    )?;
    let (f, sh) = read_array(&mut npz, path, "f")?;
    expect_shape(path, "f", &sh, &[None, Some(3)], "(F, 3)")?;
    if n_pose != 9 * nj.saturating_sub(1) && n_pose != 0 {
        return Err(Error::shape(
            format!("{}: `posedirs`", path.display()),
            format!(
                "(V, 3, 9·(J−1) = {}) for J = {nj} joints",
                9 * nj.saturating_sub(1)
            ),
            format!("(V, 3, {n_pose})"),
        ));
    }
    let parents = kintree_parents(path, &kt, nj)?;
    let faces = faces(path, &f, nv)?;
    Ok(FlameModel {
        v_template,
        shapedirs,
        n_dirs,
        n_shape,
        posedirs,
        n_pose,
        j_regressor,
        weights,
        parents,
        faces,
    })
}

/// The parent of each joint from `kintree_table` (2×J, row 0 parents, row 1 joint ids; a
/// parent −1 or 2³²−1 is the root): an error unless the ids are a permutation of 0..J and the
/// parents form one tree.
fn kintree_parents(path: &Path, kt: &[f64], nj: usize) -> Result<Vec<Option<usize>>> {
    let not_tree = |m: String| npz_err(path, format!("`kintree_table` is not a tree: {m}"));
    let mut parents = vec![None; nj];
    let mut seen = vec![false; nj];
    for i in 0..nj {
        let id = kt[nj + i];
        if id < 0.0 || id.fract() != 0.0 || id as usize >= nj || seen[id as usize] {
            return Err(not_tree(format!(
                "joint id {id} in column {i} is not a permutation of 0..{nj}"
            )));
        }
        seen[id as usize] = true;
        let p = kt[i];
        parents[id as usize] = if p < 0.0 || p == 4_294_967_295.0 || p >= 1.8e19 {
            None
        } else if p.fract() == 0.0 && (p as usize) < nj {
            Some(p as usize)
        } else {
            return Err(not_tree(format!(
                "parent {p} of joint {id} is out of range"
            )));
        };
    }
    let roots = parents.iter().filter(|p| p.is_none()).count();
    if roots != 1 {
        return Err(not_tree(format!("{roots} roots, expected exactly one")));
    }
    for j in 0..nj {
        let mut a = parents[j];
        let mut steps = 0;
        while let Some(x) = a {
            steps += 1;
            if steps > nj {
                return Err(not_tree(format!("joint {j} is on a cycle")));
            }
            a = parents[x];
        }
    }
    Ok(parents)
}

/// The triangles of `f` (F×3), each index checked against the `nv` vertices.
fn faces(path: &Path, f: &[f64], nv: usize) -> Result<Vec<[u32; 3]>> {
    let mut faces = Vec::with_capacity(f.len() / 3);
    for t in f.chunks_exact(3) {
        if t.iter().any(|&x| x < 0.0 || x as usize >= nv) {
            return Err(npz_err(
                path,
                format!("`f`: face {t:?} indexes a vertex outside 0..{nv}"),
            ));
        }
        faces.push([t[0] as u32, t[1] as u32, t[2] as u32]);
    }
    Ok(faces)
}

/// Writes a [`FlameModel`] as a FLAME-structured NPZ (f64 arrays, `f` as uint32,
/// `kintree_table` as int64 with −1 for the root), atomically (uncompressed).
pub fn write_flame_npz(path: impl AsRef<Path>, m: &FlameModel) -> Result<()> {
    use npyz::WriterBuilder;
    let path = path.as_ref();
    let io = |e: std::io::Error| Error::io(path, e);
    let mut buf = std::io::Cursor::new(Vec::new());
    {
        let mut npz = npyz::npz::NpzWriter::new(&mut buf);
        let opts = || {
            npyz::zip::write::FileOptions::default()
                .compression_method(npyz::zip::CompressionMethod::Stored)
        };
        let (nv, nj) = (m.n_vertices() as u64, m.n_joints() as u64);
        let f64s: [(&str, &[f64], Vec<u64>); 5] = [
            ("v_template", &m.v_template, vec![nv, 3]),
            ("shapedirs", &m.shapedirs, vec![nv, 3, m.n_dirs as u64]),
            ("posedirs", &m.posedirs, vec![nv, 3, m.n_pose as u64]),
            ("J_regressor", &m.j_regressor, vec![nj, nv]),
            ("weights", &m.weights, vec![nv, nj]),
        ];
        for (key, data, shape) in f64s {
            let mut w = npz
                .array::<f64>(key, opts())
                .map_err(io)?
                .default_dtype()
                .shape(&shape)
                .begin_nd()
                .map_err(io)?;
            w.extend(data.iter().copied()).map_err(io)?;
            w.finish().map_err(io)?;
        }
        let kt: Vec<i64> = m
            .parents
            .iter()
            .map(|p| p.map_or(-1, |x| x as i64))
            .chain((0..m.n_joints()).map(|j| j as i64))
            .collect();
        let mut w = npz
            .array::<i64>("kintree_table", opts())
            .map_err(io)?
            .default_dtype()
            .shape(&[2, nj])
            .begin_nd()
            .map_err(io)?;
        w.extend(kt).map_err(io)?;
        w.finish().map_err(io)?;
        let mut w = npz
            .array::<u32>("f", opts())
            .map_err(io)?
            .default_dtype()
            .shape(&[m.faces.len() as u64, 3])
            .begin_nd()
            .map_err(io)?;
        w.extend(m.faces.iter().flatten().copied()).map_err(io)?;
        w.finish().map_err(io)?;
        npz.zip_writer()
            .finish()
            .map_err(|e| Error::parse(path, None, format!("writing the archive: {e}")))?;
    }
    super::atomic_write(path, |w| {
        std::io::Write::write_all(w, buf.get_ref()).map_err(io)
    })
}

/// Scales a model's lengths by `factor` (e.g. [`crate::rig::units::cm_per_unit`]): the template and the shape,
/// expression and pose directions. The regressor and the weights are unitless.
pub fn scale_lengths(model: &mut FlameModel, factor: f64) {
    for x in model
        .v_template
        .iter_mut()
        .chain(model.shapedirs.iter_mut())
        .chain(model.posedirs.iter_mut())
    {
        *x *= factor;
    }
}

/// Reads a names file: one name a line, blank lines and `#` comments ignored; a duplicate name
/// or a file without any name is an error naming the file (and line).
pub fn read_control_names(path: &Path) -> Result<Vec<String>> {
    let text = crate::files::read_to_string(path)?;
    let mut names: Vec<String> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let n = line.trim();
        if n.is_empty() || n.starts_with('#') {
            continue;
        }
        if names.iter().any(|m| m == n) {
            return Err(Error::parse(
                path,
                Some(i + 1),
                format!("duplicate control name `{n}`"),
            ));
        }
        names.push(n.to_string());
    }
    if names.is_empty() {
        return Err(Error::parse(
            path,
            None,
            "holds no control name; expected one name a line",
        ));
    }
    Ok(names)
}

/// The files of a semantic FLAME import (Section 6.3).
#[derive(Clone, Copy, Debug)]
pub struct FlameSources<'a> {
    /// The FLAME-structured NPZ ([`read_flame_npz`]).
    pub model: &'a Path,
    /// Identity directions at the start of `shapedirs` (None: [`read_flame_npz`]'s default).
    pub shape_dims: Option<usize>,
    /// Centimetres per model unit ([`crate::rig::units::cm_per_unit`]).
    pub cm_per_unit: f64,
    /// The semantic map B, `.npy` of shape (K+3, n).
    pub semantic_map: &'a Path,
    /// The n control names, one a line ([`read_control_names`]).
    pub control_names: &'a Path,
    /// The offset g, `.npy` of K+3 values.
    pub offset: Option<&'a Path>,
    /// The identity β, `.npy` of at most S values.
    pub identity: Option<&'a Path>,
}

/// What [`read_flame_inputs`] read, checked against each other: the arguments of
/// [`PcaRig::from_flame`](crate::rig::PcaRig::from_flame).
#[derive(Clone, Debug)]
pub struct FlameInputs {
    /// The model, its lengths in cm.
    pub model: FlameModel,
    /// The semantic control names (n).
    pub names: Vec<String>,
    /// B, (K+3) × n with K ≤ the model's expression directions.
    pub map: Mat<f64>,
    /// g, K+3 values.
    pub offset: Option<Vec<f64>>,
    /// β, at most the model's shape directions.
    pub beta: Vec<f64>,
}

/// Reads the model (its lengths scaled to cm; jaw angles are radians), the names, the
/// semantic map, the offset and the identity of a semantic FLAME import; a map of the wrong
/// shape (with a hint when it looks transposed), an offset or identity of the wrong length is
/// an error naming the file and the expected shape.
pub fn read_flame_inputs(src: &FlameSources) -> Result<FlameInputs> {
    let mut model = read_flame_npz(src.model, src.shape_dims)?;
    scale_lengths(&mut model, src.cm_per_unit);
    let names = read_control_names(src.control_names)?;
    let map_path = src.semantic_map;
    let b = super::npy::read_array(map_path, None)?;
    let n = names.len();
    let k_max = model.n_expr();
    let expect = format!(
        "(K+3, {n}): K ≤ {k_max} expression coefficients of the model plus 3 jaw rows, one column per name in {}",
        src.control_names.display()
    );
    if b.shape.len() != 2 {
        return Err(Error::parse(
            map_path,
            None,
            format!("semantic map has shape {:?}; expected {expect}", b.shape),
        ));
    }
    let (rows, cols) = (b.shape[0], b.shape[1]);
    if cols != n || rows < 3 || rows - 3 > k_max {
        let hint = if rows == n && cols >= 3 && cols - 3 <= k_max {
            " (it looks transposed)"
        } else {
            ""
        };
        return Err(Error::parse(
            map_path,
            None,
            format!("semantic map has shape ({rows}, {cols}); expected {expect}{hint}"),
        ));
    }
    let map = Mat::from_fn(rows, cols, |r, c| b.data[r * cols + c]);
    let offset = match src.offset {
        Some(p) => {
            let g = super::npy::read_array(p, None)?;
            if g.data.len() != rows || g.shape.len() > 2 {
                return Err(Error::parse(
                    p,
                    None,
                    format!(
                        "offset has shape {:?}; expected ({rows},) like the semantic map's rows",
                        g.shape
                    ),
                ));
            }
            Some(g.data)
        }
        None => None,
    };
    let beta = match src.identity {
        Some(p) => {
            let g = super::npy::read_array(p, None)?;
            if g.data.len() > model.n_shape || g.shape.len() > 2 {
                return Err(Error::parse(
                    p,
                    None,
                    format!(
                        "identity β has shape {:?}; expected (S,) with S ≤ {} (the model's shape directions)",
                        g.shape, model.n_shape
                    ),
                ));
            }
            g.data
        }
        None => Vec::new(),
    };
    Ok(FlameInputs {
        model,
        names,
        map,
        offset,
        beta,
    })
}
