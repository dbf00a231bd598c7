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
//! | `joint_rest` | F64 | (J, 3) | joint rig: rest positions of the joints |
//! | `rest_dofs` | F64 | (9J,) | joint rig: rest DOFs q_rest |
//! | `col_ptr` | U64 | (PSD + 1,) | joint rig: CSC column pointers of J (θ = its values) |
//! | `row_idx` | U32 | (P,) | joint rig: DOF row of each nonzero of J |
//! | `skin_rest` | F64 | (V, 3) | joint rig with a skin: rest mesh |
//! | `skin_counts`, `skin_joints` | U32 | (V,), (ΣI,) | influences per vertex, their joints |
//! | `skin_weights` | F64 | (ΣI,) | influence weights |
//! | `base` | F64 | (V, 3) | PCA rig: template + identity (S_shape β) |
//! | `expr_basis` | F64 | (3V·K,) | PCA rig with θ = B: S_expr, column-major |
//! | `map` | F64 | ((K+3)·n,) | PCA rig with θ = S_expr: B, column-major |
//! | `map_offset` | F64 | (K+3,) | PCA rig: g |
//! | `jaw_joint`, `jaw_weights` | F64 | (3,), (V,) | PCA rig: jaw rest position, weights |
//! | `theta_tracking` | F64 | (P,) | optional second θ (a tracking rig θ_T, same structure) |
//! | `extra/<name>` | F64 | any | optional caller arrays |
//!
//! Joint rigs (`framework = "joint"`) add a `joint` header object (tweaker flags,
//! combinations, output `dofs`/`vertices`, whether a skin is stored); PCA rigs (`"pca"`) a
//! `pca` object (θ layout `expr`/`map`/`both`, K). Both were added in format version 1 (older
//! builds refuse them by the `framework` field).
//!
//! Every field is validated on load; errors name the file and the field.

use crate::error::{Error, Result};
use crate::io::{atomic_write, npy::Array, obj::check_topology};
use crate::rig::{
    units, BlendshapeRig, Combination, JointControl, JointMatrix, JointOutput, JointRig, LinearRig,
    PcaArrays, PcaParams, PcaRig, Rig, RigExt, Shape, Topology,
};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// The rig file format version this build writes and the newest it reads.
pub const FORMAT_VERSION: u32 = 1;
/// The value of the header's `format` field.
pub const FORMAT_NAME: &str = "facecal-rig";
/// Frameworks this build can load.
pub const FRAMEWORKS: &[&str] = &["blendshape", "linear", "joint", "pca"];

/// A rig of any framework the rig file can hold.
#[derive(Clone, Debug)]
pub enum AnyRig {
    /// A [`BlendshapeRig`].
    Blendshape(BlendshapeRig),
    /// A [`LinearRig`].
    Linear(LinearRig),
    /// A [`JointRig`] (Section 5.1).
    Joint(JointRig),
    /// A [`PcaRig`] (semantic FLAME, Section 6.3).
    Pca(PcaRig),
}

impl AnyRig {
    /// The rig behind the common interface.
    pub fn as_rig(&self) -> &dyn Rig {
        match self {
            AnyRig::Blendshape(r) => r,
            AnyRig::Linear(r) => r,
            AnyRig::Joint(r) => r,
            AnyRig::Pca(r) => r,
        }
    }
    /// Mutable access through the common interface.
    pub fn as_rig_mut(&mut self) -> &mut dyn Rig {
        match self {
            AnyRig::Blendshape(r) => r,
            AnyRig::Linear(r) => r,
            AnyRig::Joint(r) => r,
            AnyRig::Pca(r) => r,
        }
    }
    /// The rig as an owned trait object.
    pub fn into_boxed(self) -> Box<dyn Rig> {
        match self {
            AnyRig::Blendshape(r) => Box::new(r),
            AnyRig::Linear(r) => Box::new(r),
            AnyRig::Joint(r) => Box::new(r),
            AnyRig::Pca(r) => Box::new(r),
        }
    }
    /// The rig behind `&dyn Rig` as an [`AnyRig`] (a clone), when its framework is one the
    /// file can hold ([`RigExt::as_any`](crate::rig::RigExt::as_any)).
    pub fn from_dyn(rig: &dyn Rig) -> Option<AnyRig> {
        let any = rig.as_any()?;
        if let Some(r) = any.downcast_ref::<BlendshapeRig>() {
            Some(r.clone().into())
        } else if let Some(r) = any.downcast_ref::<LinearRig>() {
            Some(r.clone().into())
        } else if let Some(r) = any.downcast_ref::<JointRig>() {
            Some(r.clone().into())
        } else {
            any.downcast_ref::<PcaRig>().map(|r| r.clone().into())
        }
    }
    /// The blendshape rig, if it is one.
    pub fn as_blendshape(&self) -> Option<&BlendshapeRig> {
        match self {
            AnyRig::Blendshape(r) => Some(r),
            _ => None,
        }
    }
    /// The rig's framework.
    pub fn framework(&self) -> crate::rig::Framework {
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
impl From<JointRig> for AnyRig {
    fn from(r: JointRig) -> Self {
        AnyRig::Joint(r)
    }
}
impl From<PcaRig> for AnyRig {
    fn from(r: PcaRig) -> Self {
        AnyRig::Pca(r)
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

/// The structure of a joint rig in the header (its arrays are tensors).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointHeader {
    /// Per control, true for a tweaker.
    pub tweaker: Vec<bool>,
    /// Raw controls of each combination PSD column (columns n, n+1, …).
    pub combinations: Vec<Vec<usize>>,
    /// Number of joints.
    pub n_joints: usize,
    /// The selected output.
    pub output: JointOutput,
    /// Whether `skin_*` tensors are stored.
    pub skin: bool,
}

/// The structure of a PCA rig in the header.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PcaHeader {
    /// Which arrays θ holds.
    pub params: PcaParams,
    /// Number of expression coefficients K.
    pub n_expr: usize,
}

/// The JSON document stored under `facecal` in the safetensors metadata.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Header {
    /// Always [`FORMAT_NAME`].
    pub format: String,
    /// Format version ([`FORMAT_VERSION`] when written by this build).
    pub format_version: u32,
    /// "blendshape", "linear", "joint" or "pca".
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
    /// Joint rig structure.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub joint: Option<JointHeader>,
    /// PCA rig structure.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pca: Option<PcaHeader>,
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
    /// A known unit in `meta` (`m`, `cm`, `mm`) sets the rig's length scale
    /// ([`crate::rig::units`]).
    pub fn new(rig: impl Into<AnyRig>, meta: RigMeta) -> Self {
        let mut rig = rig.into();
        if let Some(s) = units::scale_of_unit(&meta.units) {
            rig.as_rig_mut().inputs_mut().set_length_scale(Some(s));
        }
        RigFile {
            rig,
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
        let mut tensors: Vec<TensorData> = Vec::new();
        let p = rig.n_params();
        tensors.push(("theta".into(), Dtype::F64, vec![p], f64_bytes(rig.params())));
        let fw = match &self.rig {
            AnyRig::Blendshape(b) => push_blendshape(b, &mut tensors),
            AnyRig::Joint(j) => push_joint(j, &mut tensors),
            AnyRig::Pca(r) => push_pca(r, &mut tensors),
            AnyRig::Linear(l) => {
                let offset = l.rest(l.params());
                tensors.push((
                    "offset".into(),
                    Dtype::F64,
                    vec![offset.len()],
                    f64_bytes(&offset),
                ));
                FrameworkHeader::default()
            }
        };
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
            framework: rig.framework().name().into(),
            controls: rig.control_names().to_vec(),
            bounds: rig
                .bounds()
                .iter()
                .map(|&(lo, hi)| [lo.is_finite().then_some(lo), hi.is_finite().then_some(hi)])
                .collect(),
            n_outputs: rig.n_outputs(),
            n_params: p,
            columns: fw.columns,
            joint: fw.joint,
            pca: fw.pca,
            topology: fw.topology,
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
        let bytes = crate::files::read(path)?;
        Self::from_bytes(path, &bytes)
    }

    /// Parses a rig file from memory; `path` names the file in errors.
    pub fn from_bytes(path: &Path, bytes: &[u8]) -> Result<Self> {
        let perr = |m: String| Error::parse(path, None, m);
        let (st, h) = read_header(path, bytes)?;
        let bounds = read_bounds(path, &h)?;
        if !h.meta.extra.is_object() {
            return Err(perr("field `extra` must be a JSON object".into()));
        }
        let t = Tensors { st: &st, path };
        let theta = t.f64("theta", Some(&[h.n_params]))?;
        let rig: AnyRig = match h.framework.as_str() {
            "blendshape" => AnyRig::Blendshape(read_blendshape(&h, &t, &theta, bounds)?),
            "joint" => AnyRig::Joint(read_joint(&h, &t, theta, bounds)?),
            "pca" => AnyRig::Pca(read_pca(&h, &t, &theta, bounds)?),
            _ => AnyRig::Linear(read_linear(&h, &t, &theta, bounds)?),
        };
        if rig.as_rig().n_outputs() != h.n_outputs {
            return Err(perr(format!(
                "field `n_outputs` is {}; the stored {} rig has {} outputs",
                h.n_outputs,
                h.framework,
                rig.as_rig().n_outputs()
            )));
        }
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
        // Finite but absurd parameters (3e299) would make every error inf or NaN downstream.
        {
            let r = rig.as_rig();
            if r.output_kind() == crate::rig::OutputKind::Vertices {
                let rest = r.rest(r.params());
                crate::io::check_params(path, "θ", r.params(), &rest)?;
                if let Some(tt) = &theta_tracking {
                    crate::io::check_params(path, "θ_T", tt, &rest)?;
                }
            }
        }
        let mut rig = rig;
        // The recorded unit sets the rig's length scale (crate::rig::units); another name
        // ("unknown") leaves it to the geometry.
        rig.as_rig_mut()
            .inputs_mut()
            .set_length_scale(units::scale_of_unit(&h.meta.units));
        Ok(RigFile {
            rig,
            meta: h.meta,
            theta_tracking,
            extra_arrays,
        })
    }

    /// Overrides the rig's length unit (`m`, `cm`, `mm`; the command line's `--units`): the
    /// recorded unit and the length scale every length-dependent default is scaled by
    /// ([`crate::rig::units`]). The lengths themselves are not converted. An unknown unit is an
    /// error naming `option`.
    pub fn set_units(&mut self, option: &str, unit: &str) -> Result<()> {
        let s = units::parse_units(option, unit)?;
        self.meta.units = unit.to_string();
        self.rig.as_rig_mut().inputs_mut().set_length_scale(Some(s));
        Ok(())
    }
}

/// A tensor to write: name, dtype, shape and its little-endian bytes.
type TensorData = (String, Dtype, Vec<usize>, Vec<u8>);

/// The framework's parts of the [`Header`] (its arrays are tensors).
#[derive(Default)]
struct FrameworkHeader {
    columns: Option<Vec<ColumnHeader>>,
    topology: Option<TopologyHeader>,
    joint: Option<JointHeader>,
    pca: Option<PcaHeader>,
}

/// A blendshape rig's tensors (neutral, column supports, topology) and its columns.
fn push_blendshape(b: &BlendshapeRig, tensors: &mut Vec<TensorData>) -> FrameworkHeader {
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
    FrameworkHeader {
        columns: Some(cols),
        topology: b.topology().map(|t| push_topology(t, tensors)),
        ..Default::default()
    }
}

/// A joint rig's tensors (rest joints and DOFs, the sparse skinning structure, the skinned
/// mesh) and its structure.
fn push_joint(j: &JointRig, tensors: &mut Vec<TensorData>) -> FrameworkHeader {
    let nj = j.n_joints();
    let rest: Vec<f64> = j.joint_rest().iter().flatten().copied().collect();
    tensors.push((
        "joint_rest".into(),
        Dtype::F64,
        vec![nj, 3],
        f64_bytes(&rest),
    ));
    tensors.push((
        "rest_dofs".into(),
        Dtype::F64,
        vec![j.rest_dofs().len()],
        f64_bytes(j.rest_dofs()),
    ));
    let cp: Vec<u8> = j
        .col_ptr()
        .iter()
        .flat_map(|&x| (x as u64).to_le_bytes())
        .collect();
    tensors.push(("col_ptr".into(), Dtype::U64, vec![j.col_ptr().len()], cp));
    tensors.push((
        "row_idx".into(),
        Dtype::U32,
        vec![j.row_idx().len()],
        u32_bytes(j.row_idx().iter().copied()),
    ));
    let mut topology = None;
    let skin = match (j.rest_vertices(), j.influences()) {
        (Some(rv), Some(inf)) => {
            tensors.push((
                "skin_rest".into(),
                Dtype::F64,
                vec![rv.len() / 3, 3],
                f64_bytes(rv),
            ));
            tensors.push((
                "skin_counts".into(),
                Dtype::U32,
                vec![inf.len()],
                u32_bytes(inf.iter().map(|i| i.len() as u32)),
            ));
            let total: usize = inf.iter().map(|i| i.len()).sum();
            tensors.push((
                "skin_joints".into(),
                Dtype::U32,
                vec![total],
                u32_bytes(inf.iter().flatten().map(|&(k, _)| k)),
            ));
            let w: Vec<f64> = inf.iter().flatten().map(|&(_, w)| w).collect();
            tensors.push((
                "skin_weights".into(),
                Dtype::F64,
                vec![total],
                f64_bytes(&w),
            ));
            topology = j.skin_topology().map(|t| push_topology(t, tensors));
            true
        }
        _ => false,
    };
    FrameworkHeader {
        topology,
        joint: Some(JointHeader {
            tweaker: (0..j.n_controls()).map(|k| j.is_tweaker(k)).collect(),
            combinations: j.combinations(),
            n_joints: nj,
            output: j.output(),
            skin,
        }),
        ..Default::default()
    }
}

/// A PCA rig's tensors (base, the basis or map not in θ, jaw, topology) and its structure.
fn push_pca(r: &PcaRig, tensors: &mut Vec<TensorData>) -> FrameworkHeader {
    let th = r.params();
    let v = r.n_vertices();
    tensors.push(("base".into(), Dtype::F64, vec![v, 3], f64_bytes(r.base())));
    match r.param_kind() {
        PcaParams::Map => {
            let e = r.expr_basis(th);
            tensors.push(("expr_basis".into(), Dtype::F64, vec![e.len()], f64_bytes(e)));
        }
        PcaParams::Expr => {
            let m = r.map(th);
            tensors.push(("map".into(), Dtype::F64, vec![m.len()], f64_bytes(m)));
        }
        PcaParams::Both => {}
    }
    tensors.push((
        "map_offset".into(),
        Dtype::F64,
        vec![r.offset().len()],
        f64_bytes(r.offset()),
    ));
    tensors.push((
        "jaw_joint".into(),
        Dtype::F64,
        vec![3],
        f64_bytes(&r.jaw_joint()),
    ));
    tensors.push((
        "jaw_weights".into(),
        Dtype::F64,
        vec![v],
        f64_bytes(r.jaw_weights()),
    ));
    FrameworkHeader {
        topology: r.topology().map(|t| push_topology(t, tensors)),
        pca: Some(PcaHeader {
            params: r.param_kind(),
            n_expr: r.n_expr(),
        }),
        ..Default::default()
    }
}

/// The safetensors container and its `facecal` header, the format, version and framework
/// checked.
fn read_header<'b>(path: &Path, bytes: &'b [u8]) -> Result<(SafeTensors<'b>, Header)> {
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
    let value: serde_json::Value = crate::files::json(json.as_bytes())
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
    if let Some(m) = crate::rig::control_name_problem(&h.controls) {
        return Err(perr(format!("field `controls`: {m}")));
    }
    Ok((st, h))
}

/// The controls' bounds (a missing bound is infinite), one per control, lower ≤ upper.
fn read_bounds(path: &Path, h: &Header) -> Result<Vec<(f64, f64)>> {
    let perr = |m: String| Error::parse(path, None, m);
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
    Ok(bounds)
}

/// A blendshape rig: its columns (shapes, then combinations) cut from θ and `supports`.
fn read_blendshape(
    h: &Header,
    t: &Tensors,
    theta: &[f64],
    bounds: Vec<(f64, f64)>,
) -> Result<BlendshapeRig> {
    let perr = |m: String| Error::parse(t.path, None, m);
    let ctx = |e: Error| perr(format!("{e}"));
    let n = h.controls.len();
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
        b.set_topology(Some(read_topology(t, th, v)?));
    }
    Ok(b)
}

/// A linear rig: A (row-major) is θ, the offset its own tensor.
fn read_linear(
    h: &Header,
    t: &Tensors,
    theta: &[f64],
    bounds: Vec<(f64, f64)>,
) -> Result<LinearRig> {
    let perr = |m: String| Error::parse(t.path, None, m);
    let n = h.controls.len();
    let m = h.n_outputs;
    let offset = t.f64("offset", Some(&[m]))?;
    if theta.len() != m * n {
        return Err(perr(format!(
            "tensor `theta` has {} entries; expected {m}·{n}",
            theta.len()
        )));
    }
    Ok(LinearRig::new(m, n, theta)
        .with_offset(offset)
        .with_bounds(bounds)
        .with_names(h.controls.clone()))
}

fn push_topology(t: &Topology, tensors: &mut Vec<TensorData>) -> TopologyHeader {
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
    TopologyHeader {
        n_faces: t.faces.len(),
        n_uvs: if t.face_uvs.is_empty() {
            0
        } else {
            t.uvs.len()
        },
    }
}

fn read_topology(t: &Tensors, th: &TopologyHeader, v: usize) -> Result<Topology> {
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
    check_topology(&topo, v).map_err(|m| Error::parse(t.path, None, format!("topology: {m}")))?;
    Ok(topo)
}

fn read_joint(
    h: &Header,
    t: &Tensors,
    theta: Vec<f64>,
    bounds: Vec<(f64, f64)>,
) -> Result<JointRig> {
    let perr = |m: String| Error::parse(t.path, None, m);
    let jh = h
        .joint
        .as_ref()
        .ok_or_else(|| perr("field `joint` is missing (a joint rig's structure)".into()))?;
    let n = h.controls.len();
    if jh.tweaker.len() != n {
        return Err(perr(format!(
            "field `joint.tweaker` has {} entries; expected {n} (one per control)",
            jh.tweaker.len()
        )));
    }
    let nj = jh.n_joints;
    let n_psd = n + jh.combinations.len();
    let rest = t.f64("joint_rest", Some(&[nj, 3]))?;
    let q_rest = t.f64("rest_dofs", Some(&[9 * nj]))?;
    let col_ptr: Vec<usize> = t
        .get("col_ptr", Dtype::U64, Some(&[n_psd + 1]))?
        .chunks_exact(8)
        .map(|c| u64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as usize)
        .collect();
    let row_idx = t.u32("row_idx", Some(&[h.n_params]))?;
    if col_ptr.last() != Some(&h.n_params) {
        return Err(perr(format!(
            "tensor `col_ptr` ends at {:?}; expected the {} nonzeros of `theta`",
            col_ptr.last(),
            h.n_params
        )));
    }
    let field = |name: &'static str| {
        move |e: Error| Error::parse(t.path, None, format!("field `{name}`: {e}"))
    };
    let controls = h
        .controls
        .iter()
        .zip(&jh.tweaker)
        .map(|(name, &tweaker)| JointControl {
            name: name.clone(),
            tweaker,
        })
        .collect();
    let mut rig = JointRig::new(
        controls,
        jh.combinations.clone(),
        rest.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        JointMatrix {
            col_ptr,
            row_idx,
            values: theta,
        },
    )
    .map_err(|e| {
        let what = if e.to_string().contains("combination") {
            "field `joint.combinations`"
        } else {
            "tensors `col_ptr`/`row_idx` (the joint matrix)"
        };
        perr(format!("{what}: {e}"))
    })?;
    rig.set_rest_dofs(q_rest).map_err(field("rest_dofs"))?;
    rig.set_bounds(bounds).map_err(field("bounds"))?;
    if jh.skin {
        let sr = t.f64("skin_rest", None)?;
        let nv = sr.len() / 3;
        t.get("skin_rest", Dtype::F64, Some(&[nv, 3]))?;
        let counts = t.u32("skin_counts", Some(&[nv]))?;
        let total: usize = counts.iter().map(|&c| c as usize).sum();
        let joints = t.u32("skin_joints", Some(&[total]))?;
        let weights = t.f64("skin_weights", Some(&[total]))?;
        let mut at = 0usize;
        let influences = counts
            .iter()
            .map(|&c| {
                let c = c as usize;
                let inf = (at..at + c).map(|i| (joints[i], weights[i])).collect();
                at += c;
                inf
            })
            .collect();
        let topo = match &h.topology {
            Some(th) => Some(read_topology(t, th, nv)?),
            None => None,
        };
        rig.set_skin(sr, influences, topo)
            .map_err(|e| perr(format!("tensors `skin_*`: {e}")))?;
    }
    rig.set_output(jh.output).map_err(field("joint.output"))?;
    Ok(rig)
}

fn read_pca(h: &Header, t: &Tensors, theta: &[f64], bounds: Vec<(f64, f64)>) -> Result<PcaRig> {
    let perr = |m: String| Error::parse(t.path, None, m);
    let ph = h
        .pca
        .as_ref()
        .ok_or_else(|| perr("field `pca` is missing (a PCA rig's structure)".into()))?;
    if h.n_outputs % 3 != 0 {
        return Err(perr(format!(
            "field `n_outputs` is {}; expected 3·vertices",
            h.n_outputs
        )));
    }
    let v = h.n_outputs / 3;
    let n = h.controls.len();
    let k = ph.n_expr;
    let (ne, nm) = (3 * v * k, (k + 3) * n);
    let expected = match ph.params {
        PcaParams::Expr => ne,
        PcaParams::Map => nm,
        PcaParams::Both => ne + nm,
    };
    if theta.len() != expected {
        return Err(perr(format!(
            "tensor `theta` has {} entries; expected {expected} for θ = {:?} (3V = {}, K = {k}, n = {n})",
            theta.len(),
            ph.params,
            3 * v
        )));
    }
    let (expr_basis, map) = match ph.params {
        PcaParams::Expr => (theta.to_vec(), t.f64("map", Some(&[nm]))?),
        PcaParams::Map => (t.f64("expr_basis", Some(&[ne]))?, theta.to_vec()),
        PcaParams::Both => (theta[..ne].to_vec(), theta[ne..].to_vec()),
    };
    let jj = t.f64("jaw_joint", Some(&[3]))?;
    let topology = match &h.topology {
        Some(th) => Some(read_topology(t, th, v)?),
        None => None,
    };
    let mut rig = PcaRig::new(
        PcaArrays {
            names: h.controls.clone(),
            template: t.f64("base", Some(&[v, 3]))?,
            shape_basis: Vec::new(),
            beta: Vec::new(),
            expr_basis,
            n_expr: k,
            map,
            offset: t.f64("map_offset", Some(&[k + 3]))?,
            jaw_joint: [jj[0], jj[1], jj[2]],
            jaw_weights: t.f64("jaw_weights", Some(&[v]))?,
            topology,
        },
        ph.params,
    )
    .map_err(|e| perr(format!("PCA rig: {e}")))?;
    rig.set_bounds(bounds)
        .map_err(|e| perr(format!("field `bounds`: {e}")))?;
    Ok(rig)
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
                with_header(|h| h["framework"] = "bones".into()),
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
            (
                with_header(|h| h["controls"][0] = "jaw\nOpen".into()),
                "control character '\\n'",
            ),
            (
                with_header(|h| {
                    let first = h["controls"][0].clone();
                    h["controls"][1] = first;
                }),
                "is named twice",
            ),
            (with_header(|h| h["controls"][0] = " ".into()), "empty name"),
        ];
        for (bytes, needle) in cases {
            let e = RigFile::from_bytes(p, &bytes).unwrap_err().to_string();
            assert!(e.contains("bad.rig") && e.contains(needle), "{needle}: {e}");
        }
    }

    fn small_joint(output: JointOutput) -> JointRig {
        let mut j =
            crate::synth::synth_joint_rig(crate::synth::SynthJointOptions::small(3)).unwrap();
        j.set_output(output).unwrap();
        j
    }

    fn small_pca(kind: PcaParams) -> PcaRig {
        use crate::synth::flame::{synth_flame, synth_semantic_map};
        let model = synth_flame(4, 300, 4, 6);
        let names: Vec<String> = ["jawOpen", "mouthLeft", "browDownL", "browDownR"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let b = synth_semantic_map(&names, 6, 5);
        let g = [0.1, 0.0, -0.2, 0.0, 0.0, 0.05, 0.02, 0.0, 0.0];
        PcaRig::from_flame(&model, &b, Some(&g), names, &[0.5, -0.3], kind).unwrap()
    }

    fn round_trip(f: &RigFile) -> RigFile {
        RigFile::from_bytes(Path::new("x.rig"), &f.to_bytes().unwrap()).unwrap()
    }

    #[test]
    fn joint_round_trip_is_bit_identical() {
        for output in [JointOutput::Dofs, JointOutput::Vertices] {
            let mut j = small_joint(output);
            j.set_bounds(vec![(-0.5, 1.0); j.n_controls()]).unwrap();
            let mut q = j.rest_dofs().to_vec();
            q[4] = 0.01;
            j.set_rest_dofs(q).unwrap();
            let mut f = RigFile::new(j.clone(), RigMeta::default());
            f.theta_tracking = Some(j.params().iter().map(|x| 0.5 * x).collect());
            let g = round_trip(&f);
            let AnyRig::Joint(k) = &g.rig else {
                panic!("not a joint rig")
            };
            assert_eq!(k.output(), output);
            assert_eq!(k.params(), j.params());
            assert_eq!(k.control_names(), j.control_names());
            assert_eq!(k.bounds(), j.bounds());
            assert_eq!(k.combinations(), j.combinations());
            assert_eq!(k.n_tweakers(), j.n_tweakers());
            assert_eq!(k.rest_dofs(), j.rest_dofs());
            assert_eq!(k.skin_topology(), j.skin_topology());
            assert_eq!(k.topology().is_some(), output == JointOutput::Vertices);
            let n = j.n_controls();
            for c in [vec![0.0; n], (0..n).map(|i| 0.05 * i as f64).collect()] {
                assert_eq!(k.eval(&c, k.params()), j.eval(&c, j.params()));
            }
            assert_eq!(g.theta_tracking, f.theta_tracking);
        }
    }

    #[test]
    fn pca_round_trip_is_bit_identical() {
        for kind in [PcaParams::Expr, PcaParams::Map, PcaParams::Both] {
            let r = small_pca(kind);
            let g = round_trip(&RigFile::new(r.clone(), RigMeta::default()));
            let AnyRig::Pca(p) = &g.rig else {
                panic!("not a PCA rig")
            };
            assert_eq!(p.param_kind(), kind);
            assert_eq!(p.params(), r.params());
            assert_eq!(p.base(), r.base());
            assert_eq!(p.offset(), r.offset());
            assert_eq!(p.topology(), r.topology());
            for c in [[0.0; 4], [0.7, 0.2, 0.0, 1.0]] {
                assert_eq!(p.eval(&c, p.params()), r.eval(&c, r.params()));
            }
        }
    }

    /// The bytes of `f` with tensor `name` replaced by `data` (same dtype and shape).
    fn with_tensor(f: &RigFile, name: &str, data: Vec<u8>) -> Vec<u8> {
        let bytes = f.to_bytes().unwrap();
        let st = SafeTensors::deserialize(&bytes).unwrap();
        let (_, m) = SafeTensors::read_metadata(&bytes).unwrap();
        let info = m.metadata().clone();
        let owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = st
            .tensors()
            .into_iter()
            .map(|(n, v)| {
                let d = if n == name {
                    data.clone()
                } else {
                    v.data().to_vec()
                };
                (n, v.dtype(), v.shape().to_vec(), d)
            })
            .collect();
        let views: Vec<(String, TensorView)> = owned
            .iter()
            .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
            .collect();
        safetensors::serialize(views, &info).unwrap()
    }

    #[test]
    fn bad_joint_and_pca_files_are_clear_errors() {
        let p = Path::new("bad.rig");
        let j = small_joint(JointOutput::Vertices);
        let f = RigFile::new(j.clone(), RigMeta::default());
        // A row index past the 9·joints DOFs.
        let mut rows = j.row_idx().to_vec();
        *rows.last_mut().unwrap() = 9 * j.n_joints() as u32 + 5;
        let bad_rows = with_tensor(&f, "row_idx", u32_bytes(rows.into_iter()));
        // A skin influence on a joint that does not exist.
        let mut sj = Vec::new();
        for inf in j.influences().unwrap() {
            sj.extend(inf.iter().map(|&(k, _)| k));
        }
        sj[0] = 10_000;
        let bad_skin = with_tensor(&f, "skin_joints", u32_bytes(sj.into_iter()));
        let e = RigFile::from_bytes(p, &bad_rows).unwrap_err().to_string();
        assert!(
            e.contains("bad.rig") && e.contains("row_idx") && e.contains("out of range"),
            "{e}"
        );
        let e = RigFile::from_bytes(p, &bad_skin).unwrap_err().to_string();
        assert!(e.contains("skin_") && e.contains("joints"), "{e}");
        let edit = |f: &RigFile, edit: &dyn Fn(&mut serde_json::Value)| {
            let bytes = f.to_bytes().unwrap();
            let st = SafeTensors::deserialize(&bytes).unwrap();
            let (_, m) = SafeTensors::read_metadata(&bytes).unwrap();
            let mut h: serde_json::Value =
                serde_json::from_str(&m.metadata().as_ref().unwrap()["facecal"]).unwrap();
            edit(&mut h);
            let info = Some(HashMap::from([("facecal".to_string(), h.to_string())]));
            let views: Vec<(String, TensorView)> = st.tensors().into_iter().collect();
            safetensors::serialize(views, &info).unwrap()
        };
        let pf = RigFile::new(small_pca(PcaParams::Expr), RigMeta::default());
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (
                edit(&f, &|h| {
                    h["joint"]["combinations"][0] = serde_json::json!([0, 0])
                }),
                "joint.combinations",
            ),
            (
                edit(&f, &|h| h["joint"]["n_joints"] = 3.into()),
                "tensor `joint_rest`",
            ),
            (
                edit(&f, &|h| h["joint"]["tweaker"] = serde_json::json!([true])),
                "joint.tweaker",
            ),
            (
                edit(&f, &|h| {
                    h.as_object_mut().unwrap().remove("joint");
                }),
                "field `joint`",
            ),
            (
                edit(&pf, &|h| h["pca"]["n_expr"] = 5.into()),
                "tensor `theta`",
            ),
            (
                edit(&pf, &|h| h["pca"]["params"] = "map".into()),
                "tensor `theta`",
            ),
        ];
        for (bytes, needle) in cases {
            let e = RigFile::from_bytes(p, &bytes).unwrap_err().to_string();
            assert!(e.contains("bad.rig") && e.contains(needle), "{needle}: {e}");
        }
    }

    #[test]
    fn set_rest_is_exact_for_joint_and_pca_rigs() {
        let mut rigs: Vec<Box<dyn Rig>> = vec![
            Box::new(small_joint(JointOutput::Vertices)),
            Box::new(small_joint(JointOutput::Dofs)),
            Box::new(small_pca(PcaParams::Expr)),
        ];
        for r in rigs.iter_mut() {
            let rest = r.rest(r.params());
            let target: Vec<f64> = rest
                .iter()
                .enumerate()
                .map(|(i, x)| x + 0.01 * (i as f64 * 0.37).sin())
                .collect();
            r.set_rest(&target).unwrap();
            let got = r.rest(r.params());
            let err = got
                .iter()
                .zip(&target)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(err < 1e-12, "{}: {err}", r.framework());
            assert!(r.set_rest(&target[1..]).is_err());
        }
    }
}
