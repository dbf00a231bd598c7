//! The `.rig` file: one versioned file holding any rig framework.
//!
//! Layout: a [safetensors](https://github.com/huggingface/safetensors) container. The arrays
//! are little-endian tensors (geometry and θ in float64, so a loaded rig is bit-identical to
//! the saved one); the safetensors `__metadata__` map has one key, `facecal`, whose value is a
//! JSON document ([`Header`]): format name and version, framework, control names and bounds,
//! columns (blendshape), topology summary, units, provenance and a free-form `extra` object.
//!
//! | tensor | dtype | shape | meaning |
//! |---|---|---|---|
//! | `neutral` | F64 | (V, 3) | blendshape neutral |
//! | `theta` | F64 | (P,) | the rig's θ (blendshape: the column deltas, in column order; linear: A row-major) |
//! | `supports` | U32 | (S,) | sparse column supports, concatenated in column order |
//! | `offset` | F64 | (M,) | linear rig offset b |
//! | `face_arities`, `faces`, `face_uvs` | U32 | (F,), (ΣF,), (ΣF,) | polygons |
//! | `uvs` | F32 | (T, 2) | texture coordinates |
//! | `theta_tracking` | F64 | (P,) | optional second θ (a tracking rig θ_T, same structure) |
//! | `extra/<name>` | F64 | any | optional caller arrays |
//!
//! Every field is validated on load; errors name the file and the field.

use crate::error::{Error, Result};
use crate::io::{atomic_write, npy::Array, obj::check_topology};
use crate::rig::{BlendshapeRig, Combination, LinearRig, Rig, Shape, Topology};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// The rig file format version this build writes and the newest it reads.
pub const FORMAT_VERSION: u32 = 1;
/// The value of the header's `format` field.
pub const FORMAT_NAME: &str = "facecal-rig";
/// Frameworks this build can load.
pub const FRAMEWORKS: &[&str] = &["blendshape", "linear"];

/// A rig of any framework the rig file can hold. New frameworks (joint, PCA) add a variant.
#[derive(Clone, Debug)]
pub enum AnyRig {
    /// A [`BlendshapeRig`].
    Blendshape(BlendshapeRig),
    /// A [`LinearRig`].
    Linear(LinearRig),
}

impl AnyRig {
    /// The rig behind the common interface.
    pub fn as_rig(&self) -> &dyn Rig {
        match self {
            AnyRig::Blendshape(r) => r,
            AnyRig::Linear(r) => r,
        }
    }
    /// Mutable access through the common interface.
    pub fn as_rig_mut(&mut self) -> &mut dyn Rig {
        match self {
            AnyRig::Blendshape(r) => r,
            AnyRig::Linear(r) => r,
        }
    }
    /// The blendshape rig, if it is one.
    pub fn as_blendshape(&self) -> Option<&BlendshapeRig> {
        match self {
            AnyRig::Blendshape(r) => Some(r),
            _ => None,
        }
    }
    /// Framework name ("blendshape", "linear").
    pub fn framework(&self) -> &'static str {
        self.as_rig().framework()
    }
}

impl From<BlendshapeRig> for AnyRig {
    fn from(r: BlendshapeRig) -> Self {
        AnyRig::Blendshape(r)
    }
}
impl From<LinearRig> for AnyRig {
    fn from(r: LinearRig) -> Self {
        AnyRig::Linear(r)
    }
}

/// Where a rig came from.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// Source file or folder the rig was imported from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<String>,
    /// The command that made the file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub command: Option<String>,
    /// facecal version that wrote the file (filled by [`RigFile::save`]).
    #[serde(default)]
    pub facecal_version: String,
}

/// Metadata kept with a rig that the rig itself does not hold.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RigMeta {
    /// Length unit of the geometry ("cm", "m", "unknown"…).
    pub units: String,
    /// Where the rig came from.
    pub provenance: Provenance,
    /// Free-form JSON object for callers (e.g. `{"animation_rig": …, "settings": …}` of a
    /// tracking rig).
    pub extra: serde_json::Value,
}

impl Default for RigMeta {
    fn default() -> Self {
        RigMeta {
            units: "unknown".into(),
            provenance: Provenance::default(),
            extra: serde_json::Value::Object(Default::default()),
        }
    }
}

/// A rig with its metadata and optional arrays: what a `.rig` file holds.
#[derive(Clone, Debug)]
pub struct RigFile {
    /// The rig.
    pub rig: AnyRig,
    /// Units, provenance, free-form extra.
    pub meta: RigMeta,
    /// Optional second parameter vector (a tracking rig's θ_T), same length as the rig's θ.
    pub theta_tracking: Option<Vec<f64>>,
    /// Optional named float64 arrays for callers.
    pub extra_arrays: BTreeMap<String, Array>,
}

/// One internal column of a blendshape rig in the header.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ColumnHeader {
    /// Controls (indices) whose product activates the column.
    pub controls: Vec<usize>,
    /// Number of support vertices, or null for a dense column.
    pub support: Option<usize>,
}

/// The JSON document stored under `facecal` in the safetensors metadata.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Header {
    /// Always [`FORMAT_NAME`].
    pub format: String,
    /// Format version ([`FORMAT_VERSION`] when written by this build).
    pub format_version: u32,
    /// "blendshape" or "linear".
    pub framework: String,
    /// Control names, in order.
    pub controls: Vec<String>,
    /// Per control `[lower, upper]`; null stands for an infinite bound.
    pub bounds: Vec<[Option<f64>; 2]>,
    /// Number of outputs M (3·V for a mesh rig).
    pub n_outputs: usize,
    /// Number of parameters P.
    pub n_params: usize,
    /// Blendshape columns (shapes first, then combinations).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub columns: Option<Vec<ColumnHeader>>,
    /// Number of faces and whether UVs exist, when the rig has topology.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub topology: Option<TopologyHeader>,
    /// Whether a `theta_tracking` tensor is present.
    #[serde(default)]
    pub has_theta_tracking: bool,
    /// Names of the `extra/<name>` tensors.
    #[serde(default)]
    pub extra_arrays: Vec<String>,
    /// Units, provenance, extra.
    #[serde(flatten)]
    pub meta: RigMeta,
}

/// Topology summary in the header.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TopologyHeader {
    /// Number of polygons.
    pub n_faces: usize,
    /// Number of texture coordinates (0 = no UVs).
    pub n_uvs: usize,
}

fn f64_bytes(x: &[f64]) -> Vec<u8> {
    let mut out = Vec::with_capacity(8 * x.len());
    for v in x {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}
fn u32_bytes(x: impl Iterator<Item = u32>) -> Vec<u8> {
    let mut out = Vec::new();
    for v in x {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

impl RigFile {
    /// A rig file with default metadata and no optional arrays.
    pub fn new(rig: impl Into<AnyRig>, meta: RigMeta) -> Self {
        RigFile {
            rig: rig.into(),
            meta,
            theta_tracking: None,
            extra_arrays: BTreeMap::new(),
        }
    }

    /// Writes the file atomically.
    pub fn save(&self, path: &Path) -> Result<()> {
        // A rig with a NaN/Inf parameter would be unreadable (and meaningless): refuse it here,
        // whatever stage produced it.
        let rig = self.rig.as_rig();
        for (what, theta) in [
            ("θ", Some(rig.params())),
            ("θ_T", self.theta_tracking.as_deref()),
        ] {
            if let Some(k) = theta.and_then(|t| t.iter().position(|x| !x.is_finite())) {
                return Err(Error::numerical(
                    format!(
                        "refusing to write {}: parameter {k} of {what} is not finite",
                        path.display()
                    ),
                    "the stage that produced this rig diverged; lower its learning rate or \
                     iterations, or check its inputs for NaN/Inf",
                ));
            }
        }
        let bytes = self.to_bytes()?;
        atomic_write(path, |w| {
            std::io::Write::write_all(w, &bytes).map_err(|e| Error::io(path, e))
        })
    }

    /// Serialises to the file's bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let rig = self.rig.as_rig();
        let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
        let p = rig.n_params();
        tensors.push(("theta".into(), Dtype::F64, vec![p], f64_bytes(rig.params())));
        let mut columns = None;
        let mut topology = None;
        match &self.rig {
            AnyRig::Blendshape(b) => {
                let v = b.n_vertices();
                tensors.push((
                    "neutral".into(),
                    Dtype::F64,
                    vec![v, 3],
                    f64_bytes(b.neutral()),
                ));
                let mut cols = Vec::with_capacity(b.n_columns());
                let mut supports: Vec<u32> = Vec::new();
                for k in 0..b.n_columns() {
                    let s = b.column_support(k);
                    if let Some(s) = s {
                        supports.extend_from_slice(s);
                    }
                    cols.push(ColumnHeader {
                        controls: b.column_controls(k).to_vec(),
                        support: s.map(|s| s.len()),
                    });
                }
                tensors.push((
                    "supports".into(),
                    Dtype::U32,
                    vec![supports.len()],
                    u32_bytes(supports.into_iter()),
                ));
                columns = Some(cols);
                if let Some(t) = b.topology() {
                    let arities = u32_bytes(t.faces.iter().map(|f| f.len() as u32));
                    let flat = u32_bytes(t.faces.iter().flatten().copied());
                    let n_corners: usize = t.faces.iter().map(|f| f.len()).sum();
                    tensors.push((
                        "face_arities".into(),
                        Dtype::U32,
                        vec![t.faces.len()],
                        arities,
                    ));
                    tensors.push(("faces".into(), Dtype::U32, vec![n_corners], flat));
                    if !t.face_uvs.is_empty() {
                        let uv: Vec<u8> = t
                            .uvs
                            .iter()
                            .flatten()
                            .flat_map(|x| x.to_le_bytes())
                            .collect();
                        tensors.push(("uvs".into(), Dtype::F32, vec![t.uvs.len(), 2], uv));
                        let fu = u32_bytes(t.face_uvs.iter().flatten().copied());
                        tensors.push(("face_uvs".into(), Dtype::U32, vec![n_corners], fu));
                    }
                    topology = Some(TopologyHeader {
                        n_faces: t.faces.len(),
                        n_uvs: if t.face_uvs.is_empty() {
                            0
                        } else {
                            t.uvs.len()
                        },
                    });
                }
            }
            AnyRig::Linear(l) => {
                let offset = l.rest(l.params());
                tensors.push((
                    "offset".into(),
                    Dtype::F64,
                    vec![offset.len()],
                    f64_bytes(&offset),
                ));
            }
        }
        if let Some(tt) = &self.theta_tracking {
            if tt.len() != p {
                return Err(Error::shape("theta_tracking", p, tt.len()));
            }
            tensors.push(("theta_tracking".into(), Dtype::F64, vec![p], f64_bytes(tt)));
        }
        for (name, a) in &self.extra_arrays {
            if a.shape.iter().product::<usize>() != a.data.len() {
                return Err(Error::shape(
                    format!("extra array `{name}`"),
                    format!("{:?}", a.shape),
                    a.data.len(),
                ));
            }
            tensors.push((
                format!("extra/{name}"),
                Dtype::F64,
                a.shape.clone(),
                f64_bytes(&a.data),
            ));
        }
        if !self.meta.extra.is_object() {
            return Err(Error::invalid("rig metadata `extra` must be a JSON object"));
        }
        let mut meta = self.meta.clone();
        meta.provenance.facecal_version = env!("CARGO_PKG_VERSION").to_string();
        let header = Header {
            format: FORMAT_NAME.into(),
            format_version: FORMAT_VERSION,
            framework: rig.framework().into(),
            controls: rig.control_names().to_vec(),
            bounds: rig
                .bounds()
                .iter()
                .map(|&(lo, hi)| [lo.is_finite().then_some(lo), hi.is_finite().then_some(hi)])
                .collect(),
            n_outputs: rig.n_outputs(),
            n_params: p,
            columns,
            topology,
            has_theta_tracking: self.theta_tracking.is_some(),
            extra_arrays: self.extra_arrays.keys().cloned().collect(),
            meta,
        };
        let json = serde_json::to_string(&header)
            .map_err(|e| Error::invalid(format!("rig header: {e}")))?;
        let info = Some(HashMap::from([("facecal".to_string(), json)]));
        let views: Vec<(String, TensorView)> = tensors
            .iter()
            .map(|(n, d, s, b)| {
                TensorView::new(*d, s.clone(), b)
                    .map(|v| (n.clone(), v))
                    .map_err(|e| Error::invalid(format!("tensor `{n}`: {e:?}")))
            })
            .collect::<Result<_>>()?;
        safetensors::serialize(views, &info).map_err(|e| Error::invalid(format!("rig file: {e:?}")))
    }

    /// Reads and validates a rig file.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(path, &bytes)
    }

    /// Parses a rig file from memory; `path` names the file in errors.
    pub fn from_bytes(path: &Path, bytes: &[u8]) -> Result<Self> {
        let perr = |m: String| Error::parse(path, None, m);
        if bytes.is_empty() {
            return Err(perr("is empty; expected a facecal rig file".into()));
        }
        let (_, st_meta) = SafeTensors::read_metadata(bytes).map_err(|e| {
            perr(format!(
                "not a facecal rig file (bad safetensors header: {e:?})"
            ))
        })?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| {
            perr(format!(
                "not a facecal rig file (corrupt safetensors data: {e:?})"
            ))
        })?;
        let json = st_meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get("facecal"))
            .ok_or_else(|| perr("has no `facecal` metadata; not a facecal rig file".into()))?;
        let value: serde_json::Value = serde_json::from_str(json)
            .map_err(|e| perr(format!("metadata `facecal` is not valid JSON: {e}")))?;
        // Check the format and version before the rest of the schema, so that a newer file
        // gets the "newer version" message rather than a schema complaint.
        match value.get("format").and_then(|v| v.as_str()) {
            Some(FORMAT_NAME) => {}
            other => {
                return Err(perr(format!(
                    "field `format` is {other:?}; expected \"{FORMAT_NAME}\""
                )))
            }
        }
        match value.get("format_version").and_then(|v| v.as_u64()) {
            Some(v) if v >= 1 && v <= FORMAT_VERSION as u64 => {}
            Some(v) if v > FORMAT_VERSION as u64 => {
                return Err(perr(format!(
                    "field `format_version` is {v}, newer than this facecal reads ({FORMAT_VERSION}); upgrade facecal"
                )))
            }
            other => {
                return Err(perr(format!(
                    "field `format_version` is {other:?}; expected an integer from 1 to {FORMAT_VERSION}"
                )))
            }
        }
        let h: Header =
            serde_json::from_value(value).map_err(|e| perr(format!("metadata `facecal`: {e}")))?;
        if !FRAMEWORKS.contains(&h.framework.as_str()) {
            return Err(perr(format!(
                "field `framework` is \"{}\"; this facecal knows {}",
                h.framework,
                FRAMEWORKS.join(", ")
            )));
        }
        let n = h.controls.len();
        if h.bounds.len() != n {
            return Err(perr(format!(
                "field `bounds` has {} entries; expected {n} (one per control)",
                h.bounds.len()
            )));
        }
        let bounds: Vec<(f64, f64)> = h
            .bounds
            .iter()
            .map(|[lo, hi]| (lo.unwrap_or(f64::NEG_INFINITY), hi.unwrap_or(f64::INFINITY)))
            .collect();
        if let Some(k) = bounds
            .iter()
            .position(|b| b.0 > b.1 || b.0.is_nan() || b.1.is_nan())
        {
            return Err(perr(format!(
                "field `bounds[{k}]` of `{}`: lower exceeds upper",
                h.controls[k]
            )));
        }
        if !h.meta.extra.is_object() {
            return Err(perr("field `extra` must be a JSON object".into()));
        }
        let t = Tensors { st: &st, path };
        let theta = t.f64("theta", Some(&[h.n_params]))?;
        let ctx = |e: Error| perr(format!("{e}"));
        let rig: AnyRig = match h.framework.as_str() {
            "blendshape" => {
                if h.n_outputs % 3 != 0 {
                    return Err(perr(format!(
                        "field `n_outputs` is {}; expected 3·vertices",
                        h.n_outputs
                    )));
                }
                let v = h.n_outputs / 3;
                let neutral = t.f64("neutral", Some(&[v, 3]))?;
                let cols = h
                    .columns
                    .as_ref()
                    .ok_or_else(|| perr("field `columns` is missing".into()))?;
                if cols.len() < n {
                    return Err(perr(format!(
                        "field `columns` has {} entries; expected at least {n}",
                        cols.len()
                    )));
                }
                let supports = t.u32("supports", None)?;
                let mut s_at = 0usize;
                let mut th_at = 0usize;
                let mut shapes = Vec::with_capacity(n);
                let mut combos = Vec::new();
                for (k, c) in cols.iter().enumerate() {
                    let len = c.support.unwrap_or(v);
                    let support = match c.support {
                        Some(s) => {
                            let Some(sl) = supports.get(s_at..s_at + s) else {
                                return Err(perr(format!(
                                    "tensor `supports` is too short for column {k}"
                                )));
                            };
                            s_at += s;
                            Some(sl.to_vec())
                        }
                        None => None,
                    };
                    let Some(d) = theta.get(th_at..th_at + 3 * len) else {
                        return Err(perr(format!(
                            "tensor `theta` is too short for column {k} (support {len})"
                        )));
                    };
                    th_at += 3 * len;
                    if k < n {
                        if c.controls != [k] {
                            return Err(perr(format!(
                                "field `columns[{k}].controls` is {:?}; expected [{k}]",
                                c.controls
                            )));
                        }
                        shapes.push(Shape {
                            name: h.controls[k].clone(),
                            support,
                            deltas: d.to_vec(),
                        });
                    } else {
                        combos.push(Combination {
                            controls: c.controls.clone(),
                            support,
                            deltas: d.to_vec(),
                        });
                    }
                }
                if s_at != supports.len() {
                    return Err(perr(format!(
                        "tensor `supports` has {} entries; the columns use {s_at}",
                        supports.len()
                    )));
                }
                if th_at != theta.len() {
                    return Err(perr(format!(
                        "tensor `theta` has {} entries; the columns use {th_at}",
                        theta.len()
                    )));
                }
                let mut b = BlendshapeRig::new(neutral, shapes).map_err(ctx)?;
                for (k, c) in combos.into_iter().enumerate() {
                    b.add_combination(c)
                        .map_err(|e| perr(format!("column {}: {e}", n + k)))?;
                }
                b.set_bounds(bounds).map_err(ctx)?;
                if let Some(th) = &h.topology {
                    let arities = t.u32("face_arities", Some(&[th.n_faces]))?;
                    let total: usize = arities.iter().map(|&a| a as usize).sum();
                    let flat = t.u32("faces", Some(&[total]))?;
                    let faces = split(&flat, &arities);
                    let (uvs, face_uvs) = if th.n_uvs > 0 {
                        let uv = t.f32("uvs", Some(&[th.n_uvs, 2]))?;
                        let fu = t.u32("face_uvs", Some(&[total]))?;
                        (
                            uv.chunks_exact(2).map(|c| [c[0], c[1]]).collect(),
                            split(&fu, &arities),
                        )
                    } else {
                        (Vec::new(), Vec::new())
                    };
                    let topo = Topology {
                        faces,
                        uvs,
                        face_uvs,
                    };
                    check_topology(&topo, v).map_err(|m| perr(format!("topology: {m}")))?;
                    b.set_topology(Some(topo));
                }
                AnyRig::Blendshape(b)
            }
            _ => {
                let m = h.n_outputs;
                let offset = t.f64("offset", Some(&[m]))?;
                if theta.len() != m * n {
                    return Err(perr(format!(
                        "tensor `theta` has {} entries; expected {m}·{n}",
                        theta.len()
                    )));
                }
                AnyRig::Linear(
                    LinearRig::new(m, n, &theta)
                        .with_offset(offset)
                        .with_bounds(bounds)
                        .with_names(h.controls.clone()),
                )
            }
        };
        let theta_tracking = if h.has_theta_tracking {
            Some(t.f64("theta_tracking", Some(&[h.n_params]))?)
        } else {
            None
        };
        let mut extra_arrays = BTreeMap::new();
        for name in &h.extra_arrays {
            let key = format!("extra/{name}");
            let view = st
                .tensor(&key)
                .map_err(|_| perr(format!("tensor `{key}` is missing")))?;
            let shape = view.shape().to_vec();
            extra_arrays.insert(
                name.clone(),
                Array {
                    data: t.f64(&key, Some(&shape))?,
                    shape,
                },
            );
        }
        Ok(RigFile {
            rig,
            meta: h.meta,
            theta_tracking,
            extra_arrays,
        })
    }
}

fn split(flat: &[u32], arities: &[u32]) -> Vec<Vec<u32>> {
    let mut out = Vec::with_capacity(arities.len());
    let mut at = 0;
    for &a in arities {
        out.push(flat[at..at + a as usize].to_vec());
        at += a as usize;
    }
    out
}

struct Tensors<'a> {
    st: &'a SafeTensors<'a>,
    path: &'a Path,
}

impl Tensors<'_> {
    fn get(&self, name: &str, dtype: Dtype, shape: Option<&[usize]>) -> Result<&[u8]> {
        let perr = |m: String| Error::parse(self.path, None, m);
        let v = self
            .st
            .tensor(name)
            .map_err(|_| perr(format!("tensor `{name}` is missing")))?;
        if v.dtype() != dtype {
            return Err(perr(format!(
                "tensor `{name}` is {:?}; expected {dtype:?}",
                v.dtype()
            )));
        }
        if let Some(s) = shape {
            if v.shape() != s {
                return Err(perr(format!(
                    "tensor `{name}` has shape {:?}; expected {s:?}",
                    v.shape()
                )));
            }
        }
        Ok(v.data())
    }
    fn f64(&self, name: &str, shape: Option<&[usize]>) -> Result<Vec<f64>> {
        let d = self.get(name, Dtype::F64, shape)?;
        let out: Vec<f64> = d
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
            .collect();
        if let Some(k) = out.iter().position(|x| !x.is_finite()) {
            return Err(Error::parse(
                self.path,
                None,
                format!("tensor `{name}`[{k}] is not finite"),
            ));
        }
        Ok(out)
    }
    fn f32(&self, name: &str, shape: Option<&[usize]>) -> Result<Vec<f32>> {
        let d = self.get(name, Dtype::F32, shape)?;
        Ok(d.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap_or([0; 4])))
            .collect())
    }
    fn u32(&self, name: &str, shape: Option<&[usize]>) -> Result<Vec<u32>> {
        let d = self.get(name, Dtype::U32, shape)?;
        Ok(d.chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().unwrap_or([0; 4])))
            .collect())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn small_rig() -> BlendshapeRig {
        let neutral = vec![0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 0.0];
        let shapes = vec![
            Shape::from_dense(
                "a",
                &[0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                Some(0.0),
            ),
            Shape::from_dense(
                "b",
                &[0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
                None,
            ),
        ];
        let mut r = BlendshapeRig::new(neutral, shapes).unwrap();
        r.add_combination(Combination {
            controls: vec![0, 1],
            support: Some(vec![2]),
            deltas: vec![0.0, 0.0, -0.25],
        })
        .unwrap();
        r.set_bounds(vec![(0.0, 1.0), (-1.0, 2.0)]).unwrap();
        r.set_topology(Some(Topology {
            faces: vec![vec![0, 1, 2, 3]],
            uvs: vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]],
            face_uvs: vec![vec![0, 1, 2, 3]],
        }));
        r
    }

    #[test]
    fn blendshape_round_trip() {
        let r = small_rig();
        let mut f = RigFile::new(
            r.clone(),
            RigMeta {
                units: "cm".into(),
                ..Default::default()
            },
        );
        f.theta_tracking = Some(r.params().iter().map(|x| 2.0 * x).collect());
        f.meta.extra = serde_json::json!({"settings": {"k": 1}});
        f.extra_arrays.insert(
            "w".into(),
            Array {
                shape: vec![2, 1],
                data: vec![1.0, 2.0],
            },
        );
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.rig");
        f.save(&p).unwrap();
        let g = RigFile::load(&p).unwrap();
        let b = g.rig.as_blendshape().unwrap();
        assert_eq!(b.params(), r.params());
        assert_eq!(b.neutral(), r.neutral());
        assert_eq!(b.control_names(), r.control_names());
        assert_eq!(b.bounds(), r.bounds());
        assert_eq!(b.topology(), r.topology());
        assert_eq!(b.n_combinations(), 1);
        for c in [[1.0, 0.0], [0.3, 0.7], [1.0, 1.0]] {
            assert_eq!(b.eval(&c, b.params()), r.eval(&c, r.params()));
        }
        assert_eq!(g.theta_tracking, f.theta_tracking);
        assert_eq!(g.meta.extra, f.meta.extra);
        assert_eq!(g.meta.units, "cm");
        assert_eq!(g.extra_arrays, f.extra_arrays);
    }

    #[test]
    fn linear_round_trip_keeps_names_and_infinite_bounds() {
        let l = LinearRig::new(3, 2, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
            .with_offset(vec![0.5, 0.0, -1.0])
            .with_names(vec!["p".into(), "q".into()]);
        let f = RigFile::new(l.clone(), RigMeta::default());
        let g = RigFile::from_bytes(Path::new("x.rig"), &f.to_bytes().unwrap()).unwrap();
        let r = g.rig.as_rig();
        assert_eq!(r.framework(), "linear");
        assert_eq!(r.control_names(), l.control_names());
        assert_eq!(r.bounds(), l.bounds());
        assert_eq!(
            r.eval(&[1.0, -1.0], r.params()),
            l.eval(&[1.0, -1.0], l.params())
        );
    }

    fn with_header(edit: impl Fn(&mut serde_json::Value)) -> Vec<u8> {
        let bytes = RigFile::new(small_rig(), RigMeta::default())
            .to_bytes()
            .unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let (_, m) = SafeTensors::read_metadata(&bytes).unwrap();
        let mut h: serde_json::Value =
            serde_json::from_str(&m.metadata().as_ref().unwrap()["facecal"]).unwrap();
        edit(&mut h);
        let info = Some(HashMap::from([("facecal".to_string(), h.to_string())]));
        let views: Vec<(String, TensorView)> = st.tensors().into_iter().collect();
        safetensors::serialize(views, &info).unwrap()
    }

    #[test]
    fn corrupt_and_newer_files_are_clear_errors() {
        let p = Path::new("bad.rig");
        let good = RigFile::new(small_rig(), RigMeta::default())
            .to_bytes()
            .unwrap();
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (Vec::new(), "empty"),
            (b"hello, I am not a rig".to_vec(), "not a facecal rig file"),
            (good[..good.len() - 10].to_vec(), "not a facecal rig file"),
            (with_header(|h| h["format_version"] = 99.into()), "newer"),
            (
                with_header(|h| h["framework"] = "joint".into()),
                "field `framework`",
            ),
            (
                with_header(|h| h["format"] = "other".into()),
                "field `format`",
            ),
            (with_header(|h| h["n_params"] = 3.into()), "tensor `theta`"),
            (
                with_header(|h| h["bounds"] = serde_json::json!([[0, 1]])),
                "field `bounds`",
            ),
            (
                with_header(|h| h["columns"][0]["support"] = 7.into()),
                "supports",
            ),
        ];
        for (bytes, needle) in cases {
            let e = RigFile::from_bytes(p, &bytes).unwrap_err().to_string();
            assert!(e.contains("bad.rig") && e.contains(needle), "{needle}: {e}");
        }
    }
}
