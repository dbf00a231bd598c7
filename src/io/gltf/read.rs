//! Reading a blendshape rig from a glTF 2.0 asset as artists ship it.
//!
//! The reader works on the JSON itself (not on a validated document), so that parts facecal
//! never reads (materials, textures, images, animations) cannot block an import:
//!
//! - **Extensions.** `KHR_mesh_quantization` (integer and normalized accessors for positions,
//!   UVs and morph targets) and `EXT_meshopt_compression` (compressed buffer views) are
//!   decoded. Extensions that change only appearance or the scene around the face (materials,
//!   textures, lights, VRM metadata, …) are ignored with a note. A *required* extension that
//!   changes geometry and is not supported (`KHR_draco_mesh_compression`, …) is an error naming
//!   it; an unknown required extension is read past with a warning.
//! - **Mesh.** `--mesh NAME` (a mesh or node name) picks the mesh; by default the mesh whose
//!   morph targets move the most vertices, never one named like an eye unless nothing else has
//!   targets.
//! - **World space.** Positions are transformed by the world matrix of the first node (in scene
//!   order) that instances the mesh (its node hierarchy's matrices / TRS); morph target deltas
//!   by its linear part (they rotate and scale, never translate). A negative determinant flips
//!   the polygons' winding back.
//! - **Skins.** A skinned mesh is placed by its joints, not by its own node (glTF 2.0, 3.7.3):
//!   each joint's matrix is its world matrix times its inverse bind matrix. At the bind pose
//!   (every joint matrix the same, as most assets ship) that one matrix places the mesh; in a
//!   posed file every vertex is skinned by its `JOINTS_n`/`WEIGHTS_n` blend of them, and its
//!   morph deltas by the blend's linear part. A skin without weights on every primitive is
//!   noted and the node's transform is used.
//! - **Primitives** are merged into one vertex list: primitives sharing a POSITION accessor
//!   share their vertices, the others are appended in order; [`GltfSource::primitives`] is the
//!   vertex map (the first rig vertex and the count of each primitive).
//!
//! Every index into the document is checked: a bad file is an error naming the file and the
//! JSON field, never a panic.

use super::meshopt;
use crate::error::{Error, Result};
use crate::rig::{BlendshapeRig, Shape, Topology};
use serde_json::Value;
use std::collections::HashMap;
use std::path::Path;
use std::rc::Rc;

/// Options of [`parse_gltf`].
#[derive(Clone, Debug, Default)]
pub struct GltfReadOptions {
    /// Mesh to read: a mesh name, or the name of a node that instances a mesh.
    pub mesh: Option<String>,
}

/// One primitive's place in the merged vertex list.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PrimitiveMap {
    /// Index of the primitive in its mesh.
    pub primitive: usize,
    /// First rig vertex of its vertices.
    pub first_vertex: usize,
    /// Number of its vertices.
    pub vertices: usize,
}

/// A mesh with morph targets that the file offers.
#[derive(Clone, Debug, serde::Serialize)]
pub struct MeshCandidate {
    /// Mesh name (or `mesh <i>` when unnamed).
    pub name: String,
    /// Index in `meshes`.
    pub index: usize,
    /// Morph targets.
    pub targets: usize,
    /// Vertices moved by at least one target.
    pub moved_vertices: usize,
}

/// Where the rig came from inside the file.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct GltfSource {
    /// Name of the mesh read (or `mesh <i>`).
    pub mesh: String,
    /// Its index in `meshes`.
    pub mesh_index: usize,
    /// The node whose world transform was applied (none: the mesh is instanced by no node).
    pub node: Option<String>,
    /// That node's index.
    pub node_index: Option<usize>,
    /// World matrix applied (column-major 4 × 4, as glTF writes matrices): the node's, or a
    /// skin's common joint matrix at the bind pose. For a posed skin (each vertex its own
    /// matrix, see `notes`) the node's.
    pub world_matrix: Vec<f64>,
    /// The vertex map of the merged primitives.
    pub primitives: Vec<PrimitiveMap>,
    /// Extensions the file uses that facecal does not need (appearance, scene), ignored.
    pub ignored_extensions: Vec<String>,
    /// Every mesh with morph targets, with the vertices its targets move.
    pub candidates: Vec<MeshCandidate>,
    /// `asset.generator`.
    pub generator: Option<String>,
    /// A facecal export whose node scales the rig's units to metres (`extras.facecal.lengths`
    /// = "m"): its positions, with the node's transform applied, are metres like any glTF's.
    pub facecal_metres: bool,
    /// Notes for the import summary (what was ignored or assumed).
    pub notes: Vec<String>,
}

impl GltfSource {
    /// Whether the file was written by facecal (`rig export`).
    pub fn written_by_facecal(&self) -> bool {
        self.generator
            .as_deref()
            .is_some_and(|g| g.starts_with("facecal"))
    }
    /// Whether its lengths are of unknown unit: a facecal export of a rig whose unit was not
    /// known (written in the rig's own units, no scale to metres). Every other glTF is metres.
    pub fn units_unknown(&self) -> bool {
        self.written_by_facecal() && !self.facecal_metres
    }
}

/// Extensions decoded by the reader.
pub const SUPPORTED_EXTENSIONS: &[&str] = &["KHR_mesh_quantization", "EXT_meshopt_compression"];

/// Extensions that change the geometry facecal reads and that it cannot decode.
pub const UNSUPPORTED_GEOMETRY_EXTENSIONS: &[&str] = &[
    "KHR_draco_mesh_compression",
    "KHR_meshopt_compression",
    "EXT_mesh_gpu_instancing",
];

/// Whether an extension changes only what facecal never reads (appearance, lights, metadata).
pub fn is_ignorable_extension(name: &str) -> bool {
    const PREFIXES: &[&str] = &[
        "KHR_materials_",
        "KHR_texture_",
        "EXT_texture_",
        "MSFT_texture_",
        "KHR_lights_",
        "EXT_lights_",
        "KHR_xmp",
        "KHR_animation_pointer",
        "KHR_node_visibility",
        "MSFT_lod",
        "MSFT_packing_",
        "VRM",
        "VRMC_",
        "EXT_materials_",
        "ADOBE_materials_",
        "KHR_techniques_",
    ];
    PREFIXES.iter().any(|p| name.starts_with(p))
}

/// A field path for messages, e.g. `accessors[3].count`.
struct Ctx<'a> {
    path: &'a Path,
}

impl Ctx<'_> {
    fn err(&self, m: impl Into<String>) -> Error {
        Error::parse(self.path, None, m.into())
    }
}

fn get<'v>(v: &'v Value, key: &str) -> Option<&'v Value> {
    v.get(key).filter(|x| !x.is_null())
}

struct Doc<'a> {
    cx: Ctx<'a>,
    root: Value,
    buffers: Vec<Option<Rc<Vec<u8>>>>,
    decoded: HashMap<usize, Rc<Vec<u8>>>,
}

/// Bytes of one view: (data, start, length, byteStride).
type ViewBytes = (Rc<Vec<u8>>, usize, usize, Option<usize>);

impl<'a> Doc<'a> {
    fn array(&self, key: &str) -> &[Value] {
        self.root
            .get(key)
            .and_then(Value::as_array)
            .map_or(&[], Vec::as_slice)
    }
    fn item(&self, key: &str, i: usize, field: &str) -> Result<&Value> {
        self.array(key).get(i).ok_or_else(|| {
            self.cx.err(format!(
                "{field} is {i}; the file has {} {key}",
                self.array(key).len()
            ))
        })
    }
    fn usize_of(&self, v: &Value, key: &str, field: &str) -> Result<Option<usize>> {
        match get(v, key) {
            None => Ok(None),
            Some(x) => x.as_u64().map(|u| Some(u as usize)).ok_or_else(|| {
                self.cx
                    .err(format!("{field}.{key} is {x}; expected an index"))
            }),
        }
    }
    fn need_usize(&self, v: &Value, key: &str, field: &str) -> Result<usize> {
        self.usize_of(v, key, field)?
            .ok_or_else(|| self.cx.err(format!("{field} has no `{key}`")))
    }

    fn buffer(&self, bi: usize, field: &str) -> Result<Rc<Vec<u8>>> {
        match self.buffers.get(bi) {
            Some(Some(b)) => Ok(b.clone()),
            Some(None) => Err(self.cx.err(format!(
                "{field}: buffer {bi} has no data (no uri, not the GLB's binary chunk)"
            ))),
            None => Err(self.cx.err(format!(
                "{field} is buffer {bi}; the file has {} buffers",
                self.buffers.len()
            ))),
        }
    }

    /// The bytes of `bufferViews[vi]`, decoded when meshopt-compressed.
    fn view(&mut self, vi: usize, field: &str) -> Result<ViewBytes> {
        let f = format!("bufferViews[{vi}]");
        let v = self.item("bufferViews", vi, field)?.clone();
        let stride = self.usize_of(&v, "byteStride", &f)?;
        if let Some(ext) = v.pointer("/extensions/EXT_meshopt_compression") {
            if let Some(d) = self.decoded.get(&vi) {
                return Ok((d.clone(), 0, d.len(), stride));
            }
            let fe = format!("{f}.extensions.EXT_meshopt_compression");
            let bi = self.need_usize(ext, "buffer", &fe)?;
            let off = self.usize_of(ext, "byteOffset", &fe)?.unwrap_or(0);
            let len = self.need_usize(ext, "byteLength", &fe)?;
            let c = meshopt::Compressed {
                count: self.need_usize(ext, "count", &fe)?,
                stride: self.need_usize(ext, "byteStride", &fe)?,
                mode: get(ext, "mode")
                    .and_then(Value::as_str)
                    .ok_or_else(|| self.cx.err(format!("{fe} has no string `mode`")))?
                    .to_string(),
                filter: get(ext, "filter")
                    .and_then(Value::as_str)
                    .unwrap_or("NONE")
                    .to_string(),
            };
            let buf = self.buffer(bi, &format!("{fe}.buffer"))?;
            let src = off
                .checked_add(len)
                .and_then(|e| buf.get(off..e))
                .ok_or_else(|| {
                    self.cx.err(format!(
                        "{fe}: bytes {off}..{off}+{len} lie outside buffer {bi} ({} bytes)",
                        buf.len()
                    ))
                })?;
            // meshopt's codecs expand at most 64× (16 zero bytes from a 2-bit header): a larger
            // count is forged, refused before the decoder allocates it.
            if c.count.saturating_mul(c.stride) > 64 * src.len() + 4096 {
                return Err(self.cx.err(format!(
                    "{fe}: count {} × byteStride {} is more than its {} compressed bytes can hold",
                    c.count,
                    c.stride,
                    src.len()
                )));
            }
            let out = meshopt::decode(&c, src).map_err(|m| self.cx.err(format!("{fe}: {m}")))?;
            let out = Rc::new(out);
            self.decoded.insert(vi, out.clone());
            let n = out.len();
            return Ok((out, 0, n, Some(c.stride)));
        }
        let bi = self.need_usize(&v, "buffer", &f)?;
        let off = self.usize_of(&v, "byteOffset", &f)?.unwrap_or(0);
        let len = self.need_usize(&v, "byteLength", &f)?;
        let buf = self.buffer(bi, &format!("{f}.buffer"))?;
        if off.checked_add(len).is_none_or(|e| e > buf.len()) {
            return Err(self.cx.err(format!(
                "{f}: bytes {off}..{off}+{len} lie outside buffer {bi} ({} bytes)",
                buf.len()
            )));
        }
        Ok((buf, off, len, stride))
    }

    /// Reads `accessors[ai]` as f64, `count × components` values (normalized integers mapped
    /// to [−1, 1] / [0, 1] as glTF defines; sparse substitution applied).
    fn accessor(&mut self, ai: usize, field: &str) -> Result<(Vec<f64>, usize, Component)> {
        let f = format!("accessors[{ai}]");
        let a = self.item("accessors", ai, field)?.clone();
        let lay = self.accessor_layout(&a, &f)?;
        let mut out = match self.usize_of(&a, "bufferView", &f)? {
            Some(vi) => self.accessor_view(&a, &f, vi, lay)?,
            None => {
                let (count, nc) = (lay.count, lay.nc);
                if count.saturating_mul(nc) > MAX_IMPLICIT_VALUES {
                    return Err(self.cx.err(format!(
                        "{f}: count {count} without a bufferView; at most {} elements",
                        MAX_IMPLICIT_VALUES / nc
                    )));
                }
                vec![0.0; count * nc]
            }
        };
        if let Some(sp) = get(&a, "sparse").cloned() {
            self.accessor_sparse(&sp, &f, lay, &mut out)?;
        }
        Ok((out, lay.nc, lay.comp))
    }

    /// An accessor's count, component type, components per element and normalization.
    fn accessor_layout(&self, a: &Value, f: &str) -> Result<AccessorLayout> {
        let count = self.need_usize(a, "count", f)?;
        let ct = self.need_usize(a, "componentType", f)?;
        let comp = Component::from_code(ct).ok_or_else(|| {
            self.cx
                .err(format!("{f}.componentType {ct} is not a glTF type"))
        })?;
        let ty = get(a, "type").and_then(Value::as_str).unwrap_or("");
        let nc = match ty {
            "SCALAR" => 1,
            "VEC2" => 2,
            "VEC3" => 3,
            "VEC4" => 4,
            "MAT2" => 4,
            "MAT3" => 9,
            "MAT4" => 16,
            other => {
                return Err(self.cx.err(format!(
                    "{f}.type `{other}`; expected SCALAR, VEC2…VEC4, MAT2…MAT4"
                )))
            }
        };
        let normalized = get(a, "normalized")
            .and_then(Value::as_bool)
            .unwrap_or(false);
        if normalized && !comp.normalizable() {
            return Err(self.cx.err(format!(
                "{f} is normalized with componentType {ct}; only 8- and 16-bit integers can be"
            )));
        }
        Ok(AccessorLayout {
            count,
            comp,
            nc,
            normalized,
        })
    }

    /// An accessor's values read from its buffer view `vi`.
    fn accessor_view(
        &mut self,
        a: &Value,
        f: &str,
        vi: usize,
        lay: AccessorLayout,
    ) -> Result<Vec<f64>> {
        let (count, comp, nc, normalized) = lay.parts();
        let esize = comp.size() * nc;
        let off = self.usize_of(a, "byteOffset", f)?.unwrap_or(0);
        let (data, start, len, stride) = self.view(vi, &format!("{f}.bufferView"))?;
        let stride = stride.unwrap_or(esize);
        if stride < esize {
            return Err(self.cx.err(format!(
                "bufferViews[{vi}].byteStride {stride} is smaller than {f}'s element ({esize} bytes)"
            )));
        }
        let need = match count {
            0 => Some(off),
            n => (n - 1)
                .checked_mul(stride)
                .and_then(|x| x.checked_add(esize))
                .and_then(|x| x.checked_add(off)),
        };
        if need.is_none_or(|n| n > len) {
            return Err(self.cx.err(format!(
                "{f}: {count} elements of {esize} bytes (stride {stride}, offset {off}) do not fit in bufferViews[{vi}] ({len} bytes)"
            )));
        }
        let bytes = &data[start + off..start + len];
        let mut out = Vec::with_capacity(count * nc);
        for i in 0..count {
            let e = &bytes[i * stride..i * stride + esize];
            for c in 0..nc {
                out.push(comp.read(&e[c * comp.size()..], normalized));
            }
        }
        Ok(out)
    }

    /// An accessor's sparse substitution `sp` applied to its values `out`.
    fn accessor_sparse(
        &mut self,
        sp: &Value,
        f: &str,
        lay: AccessorLayout,
        out: &mut [f64],
    ) -> Result<()> {
        let (count, comp, nc, normalized) = lay.parts();
        let fs = format!("{f}.sparse");
        let n = self.need_usize(sp, "count", &fs)?;
        let ind =
            get(sp, "indices").ok_or_else(|| self.cx.err(format!("{fs} has no `indices`")))?;
        let val = get(sp, "values").ok_or_else(|| self.cx.err(format!("{fs} has no `values`")))?;
        let ict = self.need_usize(ind, "componentType", &format!("{fs}.indices"))?;
        let icomp = match Component::from_code(ict) {
            Some(c @ (Component::U8 | Component::U16 | Component::U32)) => c,
            _ => {
                return Err(self.cx.err(format!(
                    "{fs}.indices.componentType {ict}; expected 5121, 5123 or 5125"
                )))
            }
        };
        let read_block = |doc: &mut Self,
                          obj: &Value,
                          sub: &str,
                          c: Component,
                          k: usize,
                          norm: bool|
         -> Result<Vec<f64>> {
            let fo = format!("{fs}.{sub}");
            let vi = doc.need_usize(obj, "bufferView", &fo)?;
            let off = doc.usize_of(obj, "byteOffset", &fo)?.unwrap_or(0);
            let (data, start, len, _) = doc.view(vi, &format!("{fo}.bufferView"))?;
            let size = c.size() * k;
            if n.checked_mul(size)
                .and_then(|x| x.checked_add(off))
                .is_none_or(|e| e > len)
            {
                return Err(doc.cx.err(format!(
                    "{fo}: {n} elements of {size} bytes do not fit in bufferViews[{vi}] ({len} bytes)"
                )));
            }
            let b = &data[start + off..start + off + n * size];
            Ok((0..n * k)
                .map(|j| c.read(&b[j * c.size()..], norm))
                .collect())
        };
        let idx = read_block(self, ind, "indices", icomp, 1, false)?;
        let vals = read_block(self, val, "values", comp, nc, normalized)?;
        for (j, &i) in idx.iter().enumerate() {
            let i = i as usize;
            if i >= count {
                return Err(self.cx.err(format!(
                    "{fs}.indices[{j}] is {i}; the accessor has {count} elements"
                )));
            }
            out[i * nc..(i + 1) * nc].copy_from_slice(&vals[j * nc..(j + 1) * nc]);
        }
        Ok(())
    }
}

/// Largest accessor without a bufferView (all zeros, maybe sparse) the reader allocates, in
/// values (16.7 M: 5.6 M vertices).
const MAX_IMPLICIT_VALUES: usize = 1 << 24;

/// The most morph-target delta values (targets × vertices × 3, f64) a mesh may make: 2 GB.
pub const MAX_DELTA_VALUES: u64 = 1 << 28;

/// The layout of an accessor's elements.
#[derive(Clone, Copy, Debug)]
struct AccessorLayout {
    count: usize,
    comp: Component,
    /// Components per element.
    nc: usize,
    normalized: bool,
}

impl AccessorLayout {
    /// (count, component, components per element, normalized).
    fn parts(self) -> (usize, Component, usize, bool) {
        (self.count, self.comp, self.nc, self.normalized)
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Component {
    I8,
    U8,
    I16,
    U16,
    U32,
    F32,
}

impl Component {
    fn from_code(c: usize) -> Option<Self> {
        Some(match c {
            5120 => Self::I8,
            5121 => Self::U8,
            5122 => Self::I16,
            5123 => Self::U16,
            5125 => Self::U32,
            5126 => Self::F32,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::U32 | Self::F32 => 4,
        }
    }
    fn normalizable(self) -> bool {
        !matches!(self, Self::U32 | Self::F32)
    }
    fn is_integer(self) -> bool {
        self != Self::F32
    }
    /// One component from little-endian bytes (glTF's normalization when `norm`).
    fn read(self, b: &[u8], norm: bool) -> f64 {
        match self {
            Self::I8 => {
                let x = b[0] as i8 as f64;
                if norm {
                    (x / 127.0).max(-1.0)
                } else {
                    x
                }
            }
            Self::U8 => {
                let x = b[0] as f64;
                if norm {
                    x / 255.0
                } else {
                    x
                }
            }
            Self::I16 => {
                let x = i16::from_le_bytes([b[0], b[1]]) as f64;
                if norm {
                    (x / 32767.0).max(-1.0)
                } else {
                    x
                }
            }
            Self::U16 => {
                let x = u16::from_le_bytes([b[0], b[1]]) as f64;
                if norm {
                    x / 65535.0
                } else {
                    x
                }
            }
            Self::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Self::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
        }
    }
}

/// Splits a GLB into its JSON and binary chunks; a file not starting with `glTF` is JSON.
fn split_glb<'b>(cx: &Ctx, bytes: &'b [u8]) -> Result<(&'b [u8], Option<&'b [u8]>)> {
    if bytes.len() < 4 || &bytes[..4] != b"glTF" {
        return Ok((bytes, None));
    }
    let u32_at = |o: usize| -> Option<usize> {
        bytes
            .get(o..o + 4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
    };
    let bad = |m: &str| cx.err(format!("not a valid GLB file: {m}"));
    if u32_at(4) != Some(2) {
        return Err(bad("version is not 2"));
    }
    let total = u32_at(8).ok_or_else(|| bad("truncated header"))?;
    if total > bytes.len() || total < 12 {
        return Err(bad(&format!(
            "the header declares a length of {total} bytes but the file holds {}",
            bytes.len()
        )));
    }
    // Only what the header declares is read; bytes after it are not part of the GLB.
    let bytes = &bytes[..total];
    let end = total;
    let mut at = 12;
    let (mut json, mut bin) = (None, None);
    while at + 8 <= end {
        let (len, kind) = (u32_at(at).unwrap_or(0), u32_at(at + 4).unwrap_or(0));
        let body = bytes
            .get(at + 8..)
            .and_then(|b| b.get(..len))
            .ok_or_else(|| bad("a chunk runs past the end of the file"))?;
        match kind {
            0x4E4F_534A if json.is_none() => json = Some(body),
            0x004E_4942 if bin.is_none() => bin = Some(body),
            _ => {}
        }
        at += 8 + len;
    }
    Ok((json.ok_or_else(|| bad("no JSON chunk"))?, bin))
}

/// The JSON and binary chunks of a GLB (`bytes` not starting with `glTF`: all JSON, no binary);
/// `path` names the file in errors.
pub(crate) fn split_glb_bytes<'b>(
    path: &Path,
    bytes: &'b [u8],
) -> Result<(&'b [u8], Option<&'b [u8]>)> {
    split_glb(&Ctx { path }, bytes)
}

/// A `data:` URI's base64 payload, read leniently as writers produce it: whitespace, padding
/// and the URL-safe alphabet allowed, trailing bits ignored (the `base64` crate).
fn base64_decode(s: &str) -> Option<Vec<u8>> {
    let s: String = s
        .chars()
        .filter(|c| !c.is_ascii_whitespace() && *c != '=')
        .map(|c| match c {
            '-' => '+',
            '_' => '/',
            c => c,
        })
        .collect();
    ::base64::decode_config(
        s,
        ::base64::STANDARD_NO_PAD.decode_allow_trailing_bits(true),
    )
    .ok()
}

fn load_buffers(
    cx: &Ctx,
    root: &Value,
    bin: Option<&[u8]>,
    base: Option<&Path>,
) -> Result<Vec<Option<Rc<Vec<u8>>>>> {
    let list = root
        .get("buffers")
        .and_then(Value::as_array)
        .map_or(&[][..], Vec::as_slice);
    let mut out = Vec::with_capacity(list.len());
    for (bi, b) in list.iter().enumerate() {
        let f = format!("buffers[{bi}]");
        if let Some(n) = b.get("byteLength").filter(|n| n.as_u64().is_none()) {
            return Err(cx.err(format!(
                "{f}.byteLength is {n}; expected a whole number of bytes ≥ 0"
            )));
        }
        let data = match get(b, "uri").map(|u| u.as_str()) {
            Some(None) => return Err(cx.err(format!("{f}.uri is not a string"))),
            Some(Some(u)) if u.starts_with("data:") => {
                let payload = u
                    .split_once(";base64,")
                    .map(|(_, p)| p)
                    .ok_or_else(|| cx.err(format!("{f}.uri is a data URI without base64")))?;
                Some(
                    base64_decode(payload)
                        .ok_or_else(|| cx.err(format!("{f}.uri: invalid base64")))?,
                )
            }
            Some(Some(u)) => {
                let Some(base) = base else {
                    return Err(cx.err(format!(
                        "{f}.uri `{u}` names an external file; only embedded buffers can be read here"
                    )));
                };
                let rel = percent_decode(u).ok_or_else(|| {
                    cx.err(format!("{f}.uri is not a valid percent-encoded UTF-8 path"))
                })?;
                let field = format!("{f}.uri");
                let p = crate::files::resolve_within(cx.path, &field, base, &rel)?;
                let read = match b.get("byteLength").and_then(Value::as_u64) {
                    Some(n) => crate::files::read_declared(&p, n, &f),
                    None => crate::files::read(&p),
                };
                Some(read.map_err(|e| cx.err(format!("{f}.uri `{u}`: {e}")))?)
            }
            None if bi == 0 => bin.map(<[u8]>::to_vec),
            None => None,
        };
        let mut data = data;
        if let (Some(d), Some(n)) = (&mut data, b.get("byteLength").and_then(Value::as_u64)) {
            if (d.len() as u64) < n {
                return Err(cx.err(format!(
                    "{f}: byteLength is {n} but only {} bytes are present",
                    d.len()
                )));
            }
            // The buffer is what it declares: views beyond byteLength are out of range even
            // where the data (a GLB chunk's padding, a longer data URI) goes on.
            d.truncate(n as usize);
        }
        out.push(data.map(Rc::new));
    }
    Ok(out)
}

fn percent_decode(u: &str) -> Option<String> {
    let b = u.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        let hex = |c: u8| (c as char).to_digit(16);
        if b[i] == b'%' && i + 2 < b.len() {
            if let (Some(h), Some(l)) = (hex(b[i + 1]), hex(b[i + 2])) {
                out.push((h * 16 + l) as u8);
                i += 3;
                continue;
            }
        }
        out.push(b[i]);
        i += 1;
    }
    String::from_utf8(out).ok()
}

/// 4 × 4 matrix, row-major.
type Mat4 = [[f64; 4]; 4];

const IDENTITY: Mat4 = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

fn mat_mul(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut c = [[0.0; 4]; 4];
    for (i, row) in c.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

fn numbers(cx: &Ctx, v: &Value, n: usize, field: &str) -> Result<Vec<f64>> {
    let a = v
        .as_array()
        .filter(|a| a.len() == n)
        .ok_or_else(|| cx.err(format!("{field} is not an array of {n} numbers")))?;
    a.iter()
        .map(|x| {
            x.as_f64()
                .filter(|x| x.is_finite())
                .ok_or_else(|| cx.err(format!("{field} holds `{x}`; expected a finite number")))
        })
        .collect()
}

/// The local matrix of `nodes[i]` (its `matrix`, else T · R · S).
fn local_matrix(cx: &Ctx, node: &Value, i: usize) -> Result<Mat4> {
    let f = format!("nodes[{i}]");
    if let Some(m) = get(node, "matrix") {
        let m = numbers(cx, m, 16, &format!("{f}.matrix"))?;
        let mut out = [[0.0; 4]; 4];
        for c in 0..4 {
            for r in 0..4 {
                out[r][c] = m[4 * c + r];
            }
        }
        return Ok(out);
    }
    let t = match get(node, "translation") {
        Some(v) => numbers(cx, v, 3, &format!("{f}.translation"))?,
        None => vec![0.0; 3],
    };
    let q = match get(node, "rotation") {
        Some(v) => numbers(cx, v, 4, &format!("{f}.rotation"))?,
        None => vec![0.0, 0.0, 0.0, 1.0],
    };
    let s = match get(node, "scale") {
        Some(v) => numbers(cx, v, 3, &format!("{f}.scale"))?,
        None => vec![1.0; 3],
    };
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    if n < 1e-12 {
        return Err(cx.err(format!("{f}.rotation is a zero quaternion")));
    }
    let (x, y, z, w) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    let r = [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ];
    let mut m = IDENTITY;
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = r[i][j] * s[j];
        }
        m[i][3] = t[i];
    }
    Ok(m)
}

/// The parent of every node (None for roots); an error for a child index out of range, a
/// node with two parents or a node that is its own child.
fn node_parents(cx: &Ctx, nodes: &[Value]) -> Result<Vec<Option<usize>>> {
    let mut parent: Vec<Option<usize>> = vec![None; nodes.len()];
    for (i, n) in nodes.iter().enumerate() {
        for (k, c) in get(n, "children")
            .and_then(Value::as_array)
            .map_or(&[][..], Vec::as_slice)
            .iter()
            .enumerate()
        {
            let c = c
                .as_u64()
                .map(|c| c as usize)
                .filter(|&c| c < nodes.len())
                .ok_or_else(|| {
                    cx.err(format!(
                        "nodes[{i}].children[{k}] is {c}; the file has {} nodes",
                        nodes.len()
                    ))
                })?;
            if parent[c].is_some() || c == i {
                return Err(cx.err(format!(
                    "nodes[{i}].children[{k}]: node {c} has two parents (the node hierarchy must be a forest)"
                )));
            }
            parent[c] = Some(i);
        }
    }
    Ok(parent)
}

/// The world matrix of node `ni`: the product of its ancestors' local matrices and its own.
fn world_of(cx: &Ctx, nodes: &[Value], parent: &[Option<usize>], ni: usize) -> Result<Mat4> {
    let mut m = IDENTITY;
    let mut at = Some(ni);
    let mut depth = 0;
    while let Some(i) = at {
        m = mat_mul(&local_matrix(cx, &nodes[i], i)?, &m);
        at = parent[i];
        depth += 1;
        if depth > nodes.len() {
            return Err(cx.err("the node hierarchy has a cycle"));
        }
    }
    Ok(m)
}

fn nodes_of(root: &Value) -> &[Value] {
    root.get("nodes")
        .and_then(Value::as_array)
        .map_or(&[][..], Vec::as_slice)
}

/// The node that instances mesh `mi` (first in scene order, else in index order) and its
/// world matrix.
fn mesh_node(cx: &Ctx, root: &Value, mi: usize) -> Result<Option<(usize, Mat4)>> {
    let nodes = nodes_of(root);
    let parent = node_parents(cx, nodes)?;
    let instances = |i: usize| nodes[i].get("mesh").and_then(Value::as_u64) == Some(mi as u64);
    // Scene order: depth first from the default scene's roots.
    let scene = root.get("scene").and_then(Value::as_u64).unwrap_or(0) as usize;
    let mut found = None;
    if let Some(roots) = root
        .get("scenes")
        .and_then(|s| s.get(scene))
        .and_then(|s| s.get("nodes"))
        .and_then(Value::as_array)
    {
        let mut stack: Vec<usize> = roots
            .iter()
            .rev()
            .filter_map(|r| r.as_u64().map(|r| r as usize))
            .filter(|&r| r < nodes.len())
            .collect();
        let mut seen = vec![false; nodes.len()];
        while let Some(i) = stack.pop() {
            if std::mem::replace(&mut seen[i], true) {
                continue;
            }
            if instances(i) {
                found = Some(i);
                break;
            }
            if let Some(ch) = get(&nodes[i], "children").and_then(Value::as_array) {
                stack.extend(
                    ch.iter()
                        .rev()
                        .filter_map(|c| c.as_u64().map(|c| c as usize)),
                );
            }
        }
    }
    let Some(ni) = found.or_else(|| (0..nodes.len()).find(|&i| instances(i))) else {
        return Ok(None);
    };
    Ok(Some((ni, world_of(cx, nodes, &parent, ni)?)))
}

/// Per vertex, the (joint slot, weight) pairs of its `JOINTS_n` / `WEIGHTS_n` attributes.
type SkinWeights = Vec<Vec<(usize, f64)>>;

/// How the skin of node `ni` places the mesh: None when the node has no skin; else one matrix
/// per vertex, or `Uniform` when every joint matrix (joint world · inverse bind matrix) is
/// the same, as at the bind pose of most assets. glTF ignores the transform of a skinned
/// mesh's own node: only the joints place it.
enum Skinning {
    Uniform(Mat4),
    PerVertex(Vec<Mat4>),
}

/// The skin of node `ni` ([`Skinning`]), from its joints, their inverse bind matrices and the
/// mesh's skin weights; notes say how the mesh was placed.
fn skinning(
    doc: &mut Doc,
    ni: usize,
    weights: Option<&SkinWeights>,
    notes: &mut Vec<String>,
) -> Result<Option<Skinning>> {
    // The nodes alone (the accessor reads below borrow the document mutably).
    let nodes: Vec<Value> = nodes_of(&doc.root).to_vec();
    let nodes = nodes.as_slice();
    let Some(si) = doc.usize_of(&nodes[ni], "skin", &format!("nodes[{ni}]"))? else {
        return Ok(None);
    };
    let skin = doc.item("skins", si, &format!("nodes[{ni}].skin"))?.clone();
    let f = format!("skins[{si}]");
    let joints = skin_joints(doc, &skin, &f, nodes.len())?;
    let ibm = inverse_bind_matrices(doc, &skin, &f, joints.len())?;
    let parent = node_parents(&doc.cx, nodes)?;
    let mats: Vec<Mat4> = joints
        .iter()
        .zip(&ibm)
        .map(|(&j, b)| Ok(mat_mul(&world_of(&doc.cx, nodes, &parent, j)?, b)))
        .collect::<Result<_>>()?;
    let Some(weights) = weights else {
        notes.push(format!(
            "{f}: the mesh has no JOINTS_0/WEIGHTS_0 on every primitive; it is placed by its node's transform"
        ));
        return Ok(None);
    };
    if let Some((v, &(k, _))) = weights
        .iter()
        .enumerate()
        .find_map(|(v, w)| w.iter().find(|(k, _)| *k >= joints.len()).map(|p| (v, p)))
    {
        return Err(doc.cx.err(format!(
            "vertex {v}: joint {k} of its JOINTS_n is not in {f}.joints ({} joints)",
            joints.len()
        )));
    }
    if let Some(m) = common_matrix(&mats, weights) {
        notes.push(format!(
            "{f}: the mesh is at its bind pose; placed by its joints' common matrix (its node's own transform is ignored, as glTF specifies)"
        ));
        return Ok(Some(Skinning::Uniform(m)));
    }
    notes.push(format!(
        "{f}: the skin is posed (its joints' matrices differ); every vertex is skinned in the file's pose"
    ));
    Ok(Some(Skinning::PerVertex(per_vertex_matrices(
        doc, &f, &mats, weights,
    )?)))
}

/// The node indices of a skin's `joints` (non-empty, each below `n_nodes`).
fn skin_joints(doc: &Doc, skin: &Value, f: &str, n_nodes: usize) -> Result<Vec<usize>> {
    let joints: Vec<usize> = get(skin, "joints")
        .and_then(Value::as_array)
        .ok_or_else(|| {
            doc.cx
                .err(format!("{f}.joints is not an array of node indices"))
        })?
        .iter()
        .enumerate()
        .map(|(k, j)| {
            j.as_u64()
                .map(|j| j as usize)
                .filter(|&j| j < n_nodes)
                .ok_or_else(|| {
                    doc.cx.err(format!(
                        "{f}.joints[{k}] is {j}; expected a node index below {}",
                        n_nodes
                    ))
                })
        })
        .collect::<Result<_>>()?;
    if joints.is_empty() {
        return Err(doc.cx.err(format!("{f}.joints is empty")));
    }
    Ok(joints)
}

/// A skin's inverse bind matrices (identity when it has none), one per joint.
fn inverse_bind_matrices(
    doc: &mut Doc,
    skin: &Value,
    f: &str,
    n_joints: usize,
) -> Result<Vec<Mat4>> {
    Ok(match doc.usize_of(skin, "inverseBindMatrices", f)? {
        None => vec![IDENTITY; n_joints],
        Some(ai) => {
            let (v, nc, _) = doc.accessor(ai, &format!("{f}.inverseBindMatrices"))?;
            if nc != 16 || v.len() / 16 < n_joints {
                return Err(doc.cx.err(format!(
                    "{f}.inverseBindMatrices: accessor {ai} holds {} MAT4; expected {} (one per joint)",
                    v.len() / nc.max(1),
                    n_joints
                )));
            }
            v.chunks_exact(16)
                .take(n_joints)
                .map(|m| {
                    let mut out = [[0.0; 4]; 4];
                    for c in 0..4 {
                        for r in 0..4 {
                            out[r][c] = m[4 * c + r];
                        }
                    }
                    out
                })
                .collect()
        }
    })
}

/// The matrix of the joints the weights use when all of them are the same (to 1e-9 of the
/// largest entry), else None.
fn common_matrix(mats: &[Mat4], weights: &SkinWeights) -> Option<Mat4> {
    let scale = mats
        .iter()
        .flat_map(|m| m.iter().flatten())
        .fold(0.0f64, |a, x| a.max(x.abs()))
        .max(1e-300);
    let mut used = vec![false; mats.len()];
    weights.iter().flatten().for_each(|&(k, _)| used[k] = true);
    let first = (0..mats.len()).find(|&k| used[k]).unwrap_or(0);
    let uniform = (0..mats.len()).filter(|&k| used[k]).all(|k| {
        (0..4).all(|r| (0..4).all(|c| (mats[k][r][c] - mats[first][r][c]).abs() <= 1e-9 * scale))
    });
    uniform.then(|| mats[first])
}

/// One matrix per vertex: the joints' matrices averaged with the vertex's normalised weights
/// (an error when they do not sum to a positive value).
fn per_vertex_matrices(
    doc: &Doc,
    f: &str,
    mats: &[Mat4],
    weights: &SkinWeights,
) -> Result<Vec<Mat4>> {
    weights
        .iter()
        .enumerate()
        .map(|(v, w)| {
            let total: f64 = w.iter().map(|p| p.1).sum();
            if total <= 0.0 {
                return Err(doc.cx.err(format!(
                    "{f}: vertex {v}: its WEIGHTS_n sum to {total}; expected a positive sum"
                )));
            }
            let mut m = [[0.0; 4]; 4];
            for &(k, x) in w {
                for r in 0..4 {
                    for c in 0..4 {
                        m[r][c] += x / total * mats[k][r][c];
                    }
                }
            }
            Ok(m)
        })
        .collect()
}

/// Places the merged mesh in world space: positions by `m(v)`, deltas by its linear part; a
/// negative determinant (at the first vertex) flips the polygons' winding back.
fn place(
    positions: &mut [f64],
    deltas: &mut [Vec<f64>],
    faces: &mut [Vec<u32>],
    m: &dyn Fn(usize) -> Mat4,
) {
    for (v, p) in positions.chunks_exact_mut(3).enumerate() {
        let w = m(v);
        let q = [p[0], p[1], p[2]];
        for r in 0..3 {
            p[r] = w[r][0] * q[0] + w[r][1] * q[1] + w[r][2] * q[2] + w[r][3];
        }
    }
    for d in deltas.iter_mut() {
        for (v, p) in d.chunks_exact_mut(3).enumerate() {
            let w = m(v);
            let q = [p[0], p[1], p[2]];
            for r in 0..3 {
                p[r] = w[r][0] * q[0] + w[r][1] * q[1] + w[r][2] * q[2];
            }
        }
    }
    let w = m(0);
    let det = w[0][0] * (w[1][1] * w[2][2] - w[1][2] * w[2][1])
        - w[0][1] * (w[1][0] * w[2][2] - w[1][2] * w[2][0])
        + w[0][2] * (w[1][0] * w[2][1] - w[1][1] * w[2][0]);
    if det < 0.0 {
        for f in faces.iter_mut() {
            f.reverse();
        }
    }
}

/// A mesh's merged data before it becomes a rig.
struct MeshData {
    positions: Vec<f64>,
    deltas: Vec<Vec<f64>>,
    faces: Vec<Vec<u32>>,
    uvs: Option<Vec<[f32; 2]>>,
    primitives: Vec<PrimitiveMap>,
    single_primitive: bool,
    /// Skin weights of every vertex (None when a primitive has no JOINTS_0/WEIGHTS_0).
    skin: Option<SkinWeights>,
}

fn mesh_name(m: &Value, mi: usize) -> String {
    m.get("name")
        .and_then(Value::as_str)
        .map_or_else(|| format!("mesh {mi}"), str::to_string)
}

fn prim_targets(p: &Value) -> &[Value] {
    p.get("targets")
        .and_then(Value::as_array)
        .map_or(&[][..], Vec::as_slice)
}

/// A vertex block: its POSITION accessor and its targets' POSITION accessors.
type BlockKey = (usize, Vec<Option<usize>>);

fn read_mesh(doc: &mut Doc, mi: usize, notes: &mut Vec<String>) -> Result<MeshData> {
    let mesh = doc.array("meshes")[mi].clone();
    let prims = mesh
        .get("primitives")
        .and_then(Value::as_array)
        .cloned()
        .unwrap_or_default();
    if prims.is_empty() {
        return Err(doc.cx.err(format!("meshes[{mi}] has no primitives")));
    }
    let n_targets = prim_targets(&prims[0]).len();
    let mut m = Merged {
        positions: Vec::new(),
        deltas: vec![Vec::new(); n_targets],
        texcoords: Vec::new(),
        all_uv: true,
        skin: Some(Vec::new()),
    };
    let mut faces: Vec<Vec<u32>> = Vec::new();
    let mut maps = Vec::new();
    // POSITION accessor + target accessors → first vertex of the block.
    let mut blocks: HashMap<BlockKey, (usize, usize)> = HashMap::new();
    for (pi, p) in prims.iter().enumerate() {
        let what = format!("meshes[{mi}].primitives[{pi}]");
        let targets = prim_targets(p);
        if targets.len() != n_targets {
            return Err(doc.cx.err(format!(
                "{what} has {} morph targets; expected {n_targets} (as primitive 0)",
                targets.len()
            )));
        }
        let pos_ai = p
            .pointer("/attributes/POSITION")
            .ok_or_else(|| doc.cx.err(format!("{what} has no POSITION attribute")))?
            .as_u64()
            .ok_or_else(|| {
                doc.cx
                    .err(format!("{what}.attributes.POSITION is not an index"))
            })? as usize;
        let mut tkeys = Vec::with_capacity(n_targets);
        for (k, t) in targets.iter().enumerate() {
            tkeys.push(doc.usize_of(t, "POSITION", &format!("{what}.targets[{k}]"))?);
        }
        let key = (pos_ai, tkeys.clone());
        let (base, count) = match blocks.get(&key) {
            Some(&b) => b,
            None => {
                // Dense deltas are targets × vertices: bounded before they are allocated (a
                // small file may repeat one target accessor thousands of times).
                let count = doc
                    .item("accessors", pos_ai, &format!("{what}.attributes.POSITION"))?
                    .get("count")
                    .and_then(Value::as_u64)
                    .unwrap_or(0);
                let values = (m.positions.len() as u64 / 3 + count)
                    .saturating_mul(n_targets as u64)
                    .saturating_mul(3);
                if values > MAX_DELTA_VALUES {
                    return Err(doc.cx.err(format!(
                        "meshes[{mi}]: {n_targets} morph targets × {} vertices make {values} delta values; at most {MAX_DELTA_VALUES} (2 GB) are read",
                        m.positions.len() as u64 / 3 + count
                    )));
                }
                let b = m.append_block(doc, p, &what, pos_ai, &tkeys)?;
                blocks.insert(key, b);
                b
            }
        };
        maps.push(PrimitiveMap {
            primitive: pi,
            first_vertex: base,
            vertices: count,
        });
        let Some(tris) = triangles(doc, p, &what, count)? else {
            continue;
        };
        let b = base as u32;
        faces.extend(tris.iter().map(|t| t.iter().map(|&i| i + b).collect()));
    }
    if !m.all_uv && !m.texcoords.is_empty() {
        notes.push(format!(
            "meshes[{mi}]: UVs left out (missing on a primitive, or quantized without normalization)"
        ));
    }
    Ok(MeshData {
        positions: m.positions,
        deltas: m.deltas,
        faces,
        uvs: m.all_uv.then_some(m.texcoords),
        primitives: maps,
        single_primitive: prims.len() == 1,
        skin: m.skin,
    })
}

/// The vertex blocks of a mesh's primitives, merged.
struct Merged {
    positions: Vec<f64>,
    deltas: Vec<Vec<f64>>,
    texcoords: Vec<[f32; 2]>,
    /// Whether every block has usable UVs.
    all_uv: bool,
    skin: Option<SkinWeights>,
}

impl Merged {
    /// Appends the vertex block of primitive `p` (POSITION accessor `pos_ai`, its targets'
    /// POSITION accessors `tkeys`, its UVs and skin weights): (first vertex, count).
    fn append_block(
        &mut self,
        doc: &mut Doc,
        p: &Value,
        what: &str,
        pos_ai: usize,
        tkeys: &[Option<usize>],
    ) -> Result<(usize, usize)> {
        let (pos, nc, _) = doc.accessor(pos_ai, &format!("{what}.attributes.POSITION"))?;
        if nc != 3 {
            return Err(doc.cx.err(format!(
                "{what}.attributes.POSITION: accessor {pos_ai} is not VEC3"
            )));
        }
        let count = pos.len() / 3;
        let base = self.positions.len() / 3;
        self.positions.extend_from_slice(&pos);
        for (k, tk) in tkeys.iter().enumerate() {
            let d = &mut self.deltas[k];
            match tk {
                Some(ai) => {
                    let (t, nc, _) = doc.accessor(*ai, &format!("{what}.targets[{k}].POSITION"))?;
                    if nc != 3 || t.len() != 3 * count {
                        return Err(doc.cx.err(format!(
                            "{what}.targets[{k}].POSITION: accessor {ai} has {} VEC{nc} elements; expected {count} VEC3 (the POSITION count)",
                            t.len() / nc.max(1)
                        )));
                    }
                    d.extend_from_slice(&t);
                }
                None => d.extend(std::iter::repeat_n(0.0, 3 * count)),
            }
        }
        match texcoords(doc, p, what, count)? {
            Some((uv, usable)) => {
                if !usable {
                    self.all_uv = false;
                }
                self.texcoords.extend(uv);
            }
            None => self.all_uv = false,
        }
        if let Some(sk) = &mut self.skin {
            match read_skin_weights(doc, p, what, count)? {
                Some(w) => sk.extend(w),
                None => self.skin = None,
            }
        }
        Ok((base, count))
    }
}

/// The TEXCOORD_0 of primitive `p` (V flipped) and whether they are usable (quantized UVs
/// need KHR_texture_transform to mean anything); None without TEXCOORD_0.
fn texcoords(
    doc: &mut Doc,
    p: &Value,
    what: &str,
    count: usize,
) -> Result<Option<(Vec<[f32; 2]>, bool)>> {
    let Some(ai) = p.pointer("/attributes/TEXCOORD_0").and_then(Value::as_u64) else {
        return Ok(None);
    };
    let ai = ai as usize;
    let normalized = doc
        .array("accessors")
        .get(ai)
        .and_then(|a| a.get("normalized"))
        .and_then(Value::as_bool)
        .unwrap_or(false);
    let (uv, nc, comp) = doc.accessor(ai, &format!("{what}.attributes.TEXCOORD_0"))?;
    if nc != 2 || uv.len() != 2 * count {
        return Err(doc.cx.err(format!(
            "{what}.attributes.TEXCOORD_0: accessor {ai} is not {count} VEC2 elements"
        )));
    }
    if let Some(k) = uv.iter().position(|x| !x.is_finite()) {
        return Err(doc.cx.err(format!(
            "{what}: TEXCOORD_0 {} is not finite; expected texture coordinates",
            k / 2
        )));
    }
    let usable = !comp.is_integer() || normalized;
    Ok(Some((
        uv.chunks_exact(2)
            .map(|c| [c[0] as f32, 1.0 - c[1] as f32])
            .collect(),
        usable,
    )))
}

/// The triangles of primitive `p` (`count` vertices) in its own vertex numbers, from its
/// mode (TRIANGLES, TRIANGLE_STRIP, TRIANGLE_FAN) and indices; None for POINTS.
fn triangles(doc: &mut Doc, p: &Value, what: &str, count: usize) -> Result<Option<Vec<[u32; 3]>>> {
    let mode = doc.usize_of(p, "mode", what)?.unwrap_or(4);
    if mode == 0 {
        return Ok(None);
    }
    if !(4..=6).contains(&mode) {
        return Err(doc.cx.err(format!(
            "{what} has mode {mode}; expected TRIANGLES (4), TRIANGLE_STRIP (5), TRIANGLE_FAN (6) or POINTS (0)"
        )));
    }
    let idx: Vec<u32> = match doc.usize_of(p, "indices", what)? {
        Some(ai) => {
            let (v, nc, comp) = doc.accessor(ai, &format!("{what}.indices"))?;
            if nc != 1 || !matches!(comp, Component::U8 | Component::U16 | Component::U32) {
                return Err(doc.cx.err(format!(
                    "{what}.indices: accessor {ai} holds {comp:?} VEC{nc}; expected unsigned integer scalars"
                )));
            }
            v.into_iter().map(|x| x as u32).collect()
        }
        None => (0..count as u32).collect(),
    };
    if let Some(&bad) = idx.iter().find(|&&i| i as usize >= count) {
        return Err(doc.cx.err(format!(
            "{what}: index {bad} is out of range ({count} vertices)"
        )));
    }
    let tris: Vec<[u32; 3]> = match mode {
        4 => {
            if idx.len() % 3 != 0 {
                return Err(doc.cx.err(format!(
                    "{what}: {} indices is not a multiple of 3",
                    idx.len()
                )));
            }
            idx.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect()
        }
        5 => (2..idx.len())
            .map(|k| {
                if k % 2 == 0 {
                    [idx[k - 2], idx[k - 1], idx[k]]
                } else {
                    [idx[k - 1], idx[k - 2], idx[k]]
                }
            })
            .collect(),
        _ => (2..idx.len())
            .map(|k| [idx[0], idx[k - 1], idx[k]])
            .collect(),
    };
    Ok(Some(tris))
}

/// The (joint slot, weight) pairs of every vertex of primitive `p` from its `JOINTS_n` /
/// `WEIGHTS_n` attribute sets (None without `JOINTS_0` and `WEIGHTS_0`).
fn read_skin_weights(
    doc: &mut Doc,
    p: &Value,
    what: &str,
    count: usize,
) -> Result<Option<SkinWeights>> {
    let mut out: SkinWeights = vec![Vec::new(); count];
    for set in 0.. {
        let (jk, wk) = (format!("JOINTS_{set}"), format!("WEIGHTS_{set}"));
        let attr = |k: &str| {
            p.get("attributes")
                .and_then(|a| a.get(k))
                .and_then(Value::as_u64)
        };
        let (Some(ja), Some(wa)) = (attr(&jk), attr(&wk)) else {
            if set == 0 {
                return Ok(None);
            }
            break;
        };
        let (j, jn, jc) = doc.accessor(ja as usize, &format!("{what}.attributes.{jk}"))?;
        let (w, wn, _) = doc.accessor(wa as usize, &format!("{what}.attributes.{wk}"))?;
        let unsigned = matches!(jc, Component::U8 | Component::U16);
        if jn != 4 || wn != 4 || j.len() != 4 * count || w.len() != 4 * count || !unsigned {
            return Err(doc.cx.err(format!(
                "{what}.attributes.{jk}/{wk}: expected {count} VEC4 each (joints as unsigned 8- or 16-bit integers)"
            )));
        }
        for v in 0..count {
            for i in 0..4 {
                let x = w[4 * v + i];
                if !x.is_finite() || x < 0.0 {
                    return Err(doc.cx.err(format!(
                        "{what}.attributes.{wk}: vertex {v} has weight {x}; expected a finite weight ≥ 0"
                    )));
                }
                if x > 0.0 {
                    out[v].push((j[4 * v + i] as usize, x));
                }
            }
        }
    }
    Ok(Some(out))
}

fn moved_vertices(d: &MeshData) -> usize {
    let nv = d.positions.len() / 3;
    (0..nv)
        .filter(|&v| {
            d.deltas
                .iter()
                .any(|t| t[3 * v..3 * v + 3].iter().any(|&x| x != 0.0))
        })
        .count()
}

fn looks_like_an_eye(name: &str) -> bool {
    name.to_ascii_lowercase().contains("eye")
}

/// Parses a glTF / GLB asset into a rig and what was read (see the module doc); `path`
/// names the file in errors, external buffers are read relative to `base` (`None`: only the
/// GLB chunk and `data:` URIs).
pub fn parse_gltf(
    path: &Path,
    bytes: &[u8],
    base: Option<&Path>,
    opts: &GltfReadOptions,
) -> Result<(BlendshapeRig, GltfSource)> {
    let cx = Ctx { path };
    let (json, bin) = split_glb(&cx, bytes)?;
    let root = parse_root(&cx, json)?;
    let mut src = GltfSource {
        generator: root
            .pointer("/asset/generator")
            .and_then(Value::as_str)
            .map(str::to_string),
        ..Default::default()
    };
    check_extensions(&cx, &root, &mut src)?;
    let buffers = load_buffers(&cx, &root, bin, base)?;
    let mut doc = Doc {
        cx,
        root,
        buffers,
        decoded: HashMap::new(),
    };
    let meshes = doc.array("meshes").to_vec();
    let (mi, data) = choose_mesh(&mut doc, &meshes, opts, &mut src)?;
    src.mesh = mesh_name(&meshes[mi], mi);
    src.mesh_index = mi;
    src.primitives = data.primitives.clone();
    let mesh = meshes[mi].clone();
    let MeshData {
        mut positions,
        mut deltas,
        mut faces,
        uvs,
        single_primitive,
        skin,
        ..
    } = data;
    let n_targets = deltas.len();
    let (world, skinned) = world_placement(&mut doc, mi, skin.as_ref(), &mut src)?;
    src.world_matrix = (0..16).map(|k| world[k % 4][k / 4]).collect();
    match &skinned {
        Some(per) => place(&mut positions, &mut deltas, &mut faces, &|v| per[v]),
        None if world != IDENTITY => place(&mut positions, &mut deltas, &mut faces, &|_| world),
        None => {}
    }
    check_finite(&doc.cx, mi, &positions, &deltas)?;
    let names = target_names(&doc.cx, &mesh, mi, n_targets)?;
    let uvs = uvs.unwrap_or_default();
    // facecal's own vertex map (rig export).
    let extras = mesh.get("extras").cloned().unwrap_or(Value::Null);
    let fc = extras.get("facecal").cloned().unwrap_or(Value::Null);
    src.facecal_metres = fc.get("lengths").and_then(Value::as_str) == Some("m");
    if single_primitive {
        if let Some(ar) = facecal_u32(&mut doc, &fc, mi, "faceArities")? {
            faces = super::unfan(&faces, &ar).ok_or_else(|| {
                doc.cx
                    .err("extras.facecal.faceArities does not match the triangles")
            })?;
        }
    }
    let map = if single_primitive {
        facecal_u32(&mut doc, &fc, mi, "sourceVertex")?
    } else {
        None
    };
    let (positions, deltas, topology) = match map {
        Some(srcv) => merge_source_vertices(&doc.cx, &fc, &srcv, &positions, &deltas, &faces, uvs)?,
        None => {
            let topo = (!faces.is_empty()).then(|| Topology {
                face_uvs: if uvs.is_empty() {
                    Vec::new()
                } else {
                    faces.clone()
                },
                faces,
                uvs,
            });
            (positions, deltas, topo)
        }
    };
    let shapes = names
        .into_iter()
        .zip(&deltas)
        .map(|(n, d)| Shape::from_dense(n, d, Some(0.0)))
        .collect();
    let mut rig = BlendshapeRig::new(positions, shapes).map_err(|e| doc.cx.err(format!("{e}")))?;
    rig.set_topology(topology);
    Ok((rig, src))
}

/// The JSON root of a glTF file, checked to be an object of `asset.version` 2.x.
fn parse_root(cx: &Ctx, json: &[u8]) -> Result<Value> {
    let root: Value = crate::files::json(json).map_err(|e| {
        Error::parse(
            cx.path,
            Some(e.line()),
            format!("not a valid glTF 2.0 file: {e}"),
        )
    })?;
    if !root.is_object() {
        return Err(cx.err("not a valid glTF 2.0 file: the JSON is not an object"));
    }
    let version = root.pointer("/asset/version").and_then(Value::as_str);
    if !version.is_some_and(|v| v.starts_with("2.")) {
        return Err(cx.err(format!(
            "not a valid glTF 2.0 file: asset.version is {}; expected \"2.0\"",
            version.map_or("missing".into(), |v| format!("\"{v}\""))
        )));
    }
    Ok(root)
}

/// Checks the file's extensions: a required one that changes the geometry and is not
/// supported is an error; unknown required ones and ignored used ones go into `src`.
fn check_extensions(cx: &Ctx, root: &Value, src: &mut GltfSource) -> Result<()> {
    let path = cx.path;
    let names = |key: &str| -> Vec<String> {
        root.get(key)
            .and_then(Value::as_array)
            .map(|a| {
                a.iter()
                    .filter_map(|x| x.as_str().map(str::to_string))
                    .collect()
            })
            .unwrap_or_default()
    };
    let required = names("extensionsRequired");
    for (k, e) in required.iter().enumerate() {
        if UNSUPPORTED_GEOMETRY_EXTENSIONS.contains(&e.as_str()) {
            return Err(cx.err(format!(
                "extensionsRequired[{k}] = \"{e}\": this extension changes the geometry and facecal cannot decode it; re-export the asset without it (facecal reads KHR_mesh_quantization and EXT_meshopt_compression)"
            )));
        }
        if !SUPPORTED_EXTENSIONS.contains(&e.as_str()) && !is_ignorable_extension(e) {
            tracing::warn!(
                "{}: required extension {e} is unknown to facecal and ignored; if it changes positions, indices or morph targets the import is wrong",
                path.display()
            );
            src.notes
                .push(format!("unknown required extension {e} ignored"));
        }
    }
    let mut used = names("extensionsUsed");
    for e in &required {
        if !used.contains(e) {
            used.push(e.clone());
        }
    }
    for e in &used {
        if SUPPORTED_EXTENSIONS.contains(&e.as_str()) {
            continue;
        }
        if !required.contains(e) && UNSUPPORTED_GEOMETRY_EXTENSIONS.contains(&e.as_str()) {
            src.notes.push(format!(
                "{e} is used but not required: the uncompressed fallback geometry is read"
            ));
        }
        tracing::info!(
            "{}: glTF extension {e} ignored (facecal reads geometry and morph targets only)",
            path.display()
        );
        src.ignored_extensions.push(e.clone());
    }
    Ok(())
}

fn node_name(root: &Value, ni: usize) -> Option<String> {
    root.get("nodes")
        .and_then(|n| n.get(ni))
        .and_then(|n| n.get("name"))
        .and_then(Value::as_str)
        .map(str::to_string)
}

/// The mesh to read and its data: `opts.mesh`, else the mesh whose targets move the most
/// vertices (not an eye unless only eyes have targets); every mesh read is a candidate in
/// `src`.
fn choose_mesh(
    doc: &mut Doc,
    meshes: &[Value],
    opts: &GltfReadOptions,
    src: &mut GltfSource,
) -> Result<(usize, MeshData)> {
    if meshes.is_empty() {
        return Err(doc
            .cx
            .err("has no mesh; expected a mesh with morph targets"));
    }
    let with_targets: Vec<usize> = (0..meshes.len())
        .filter(|&i| {
            meshes[i]
                .get("primitives")
                .and_then(Value::as_array)
                .is_some_and(|ps| ps.iter().any(|p| !prim_targets(p).is_empty()))
        })
        .collect();
    if with_targets.is_empty() {
        return Err(doc
            .cx
            .err("has no morph targets; expected a mesh with one morph target per control"));
    }
    let mut notes = Vec::new();
    let chosen = match &opts.mesh {
        Some(want) => named_mesh(doc, meshes, &with_targets, want, &mut notes, src)?,
        None => busiest_mesh(doc, meshes, &with_targets, &mut notes, src)?,
    };
    src.notes.extend(notes);
    Ok(chosen)
}

/// `--mesh want`: the mesh of that name, or the mesh of the node of that name.
fn named_mesh(
    doc: &mut Doc,
    meshes: &[Value],
    with_targets: &[usize],
    want: &str,
    notes: &mut Vec<String>,
    src: &mut GltfSource,
) -> Result<(usize, MeshData)> {
    let offered = || {
        with_targets
            .iter()
            .map(|&i| mesh_name(&meshes[i], i))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let by_node = doc
        .array("nodes")
        .iter()
        .find(|n| n.get("name").and_then(Value::as_str) == Some(want))
        .and_then(|n| n.get("mesh").and_then(Value::as_u64))
        .map(|m| m as usize);
    let mi = (0..meshes.len())
        .find(|&i| mesh_name(&meshes[i], i) == *want)
        .or(by_node)
        .ok_or_else(|| {
            doc.cx.err(format!(
                "--mesh {want}: no mesh or node of that name; meshes with morph targets: {}",
                offered()
            ))
        })?;
    if !with_targets.contains(&mi) {
        return Err(doc.cx.err(format!(
            "--mesh {want}: mesh {mi} has no morph targets; meshes with morph targets: {}",
            offered()
        )));
    }
    let d = read_mesh(doc, mi, notes)?;
    src.candidates.push(MeshCandidate {
        name: mesh_name(&meshes[mi], mi),
        index: mi,
        targets: d.deltas.len(),
        moved_vertices: moved_vertices(&d),
    });
    Ok((mi, d))
}

/// The mesh whose targets move the most vertices, an eye only when nothing else has targets.
fn busiest_mesh(
    doc: &mut Doc,
    meshes: &[Value],
    with_targets: &[usize],
    notes: &mut Vec<String>,
    src: &mut GltfSource,
) -> Result<(usize, MeshData)> {
    let mut best: Option<(usize, MeshData, bool, usize)> = None;
    for &mi in with_targets {
        let d = read_mesh(doc, mi, notes)?;
        let moved = moved_vertices(&d);
        let node = mesh_node(&doc.cx, &doc.root, mi)?.and_then(|(n, _)| node_name(&doc.root, n));
        let eye = looks_like_an_eye(&mesh_name(&meshes[mi], mi))
            || node.as_deref().is_some_and(looks_like_an_eye);
        src.candidates.push(MeshCandidate {
            name: mesh_name(&meshes[mi], mi),
            index: mi,
            targets: d.deltas.len(),
            moved_vertices: moved,
        });
        let better = match &best {
            None => true,
            Some((_, _, beye, bmoved)) => (*beye && !eye) || (*beye == eye && moved > *bmoved),
        };
        if better {
            best = Some((mi, d, eye, moved));
        }
    }
    let (mi, d, _, _) = best.ok_or_else(|| doc.cx.err("has no morph targets"))?;
    if with_targets.len() > 1 {
        notes.push(format!(
            "{} meshes have morph targets; read `{}` (its targets move the most vertices; --mesh NAME picks another)",
            with_targets.len(),
            mesh_name(&meshes[mi], mi)
        ));
    }
    Ok((mi, d))
}

/// World space: the instancing node's world matrix, or the skin's joints for a skinned
/// mesh (whose own node transform glTF ignores): (the matrix, per-vertex matrices of a
/// posed skin). Records the node in `src`.
fn world_placement(
    doc: &mut Doc,
    mi: usize,
    skin: Option<&SkinWeights>,
    src: &mut GltfSource,
) -> Result<(Mat4, Option<Vec<Mat4>>)> {
    Ok(match mesh_node(&doc.cx, &doc.root, mi)? {
        Some((ni, m)) => {
            src.node = node_name(&doc.root, ni);
            src.node_index = Some(ni);
            let mut notes = Vec::new();
            let sk = skinning(doc, ni, skin, &mut notes)?;
            src.notes.extend(notes);
            match sk {
                None => (m, None),
                Some(Skinning::Uniform(u)) => (u, None),
                Some(Skinning::PerVertex(per)) => (m, Some(per)),
            }
        }
        None => {
            src.notes.push(format!(
                "mesh `{}` is instanced by no node; its own coordinates are used",
                src.mesh
            ));
            (IDENTITY, None)
        }
    })
}

fn check_finite(cx: &Ctx, mi: usize, positions: &[f64], deltas: &[Vec<f64>]) -> Result<()> {
    if positions.iter().any(|x| !x.is_finite()) {
        return Err(cx.err(format!("meshes[{mi}]: a POSITION is not finite")));
    }
    for (k, d) in deltas.iter().enumerate() {
        if d.iter().any(|x| !x.is_finite()) {
            return Err(cx.err(format!("meshes[{mi}]: morph target {k} is not finite")));
        }
    }
    Ok(())
}

/// The target names: the mesh's extras.targetNames, else the first primitive's, else
/// `target_<k>`.
fn target_names(cx: &Ctx, mesh: &Value, mi: usize, n_targets: usize) -> Result<Vec<String>> {
    let extras = mesh.get("extras").cloned().unwrap_or(Value::Null);
    let prim0_extras = mesh
        .pointer("/primitives/0/extras")
        .cloned()
        .unwrap_or(Value::Null);
    Ok(
        match names_from(cx, &extras, &format!("meshes[{mi}].extras"), n_targets)? {
            Some(n) => n,
            None => names_from(
                cx,
                &prim0_extras,
                &format!("meshes[{mi}].primitives[0].extras"),
                n_targets,
            )?
            .unwrap_or_else(|| (0..n_targets).map(|k| format!("target_{k}")).collect()),
        },
    )
}

/// `v.targetNames` (`field` names `v` in errors), one per morph target.
fn names_from(cx: &Ctx, v: &Value, field: &str, n_targets: usize) -> Result<Option<Vec<String>>> {
    match v.get("targetNames") {
        None | Some(Value::Null) => Ok(None),
        Some(Value::Array(a)) => {
            if a.len() != n_targets {
                return Err(cx.err(format!(
                    "{field}.targetNames has {} names; expected {n_targets} (one per morph target)",
                    a.len()
                )));
            }
            a.iter()
                .enumerate()
                .map(|(k, v)| {
                    v.as_str()
                        .map(str::to_string)
                        .ok_or_else(|| cx.err(format!("{field}.targetNames[{k}] is not a string")))
                })
                .collect::<Result<Vec<_>>>()
                .map(Some)
        }
        Some(_) => Err(cx.err(format!("{field}.targetNames is not an array of names"))),
    }
}

/// `extras.facecal.<key>` of mesh `mi` (`fc`): a scalar integer accessor, if present.
fn facecal_u32(doc: &mut Doc, fc: &Value, mi: usize, key: &str) -> Result<Option<Vec<u32>>> {
    let Some(ai) = fc.get(key).and_then(Value::as_u64) else {
        return Ok(None);
    };
    let (v, nc, comp) = doc.accessor(ai as usize, &format!("meshes[{mi}].extras.facecal.{key}"))?;
    if nc != 1 || !comp.is_integer() {
        return Err(doc.cx.err(format!(
            "extras.facecal.{key}: accessor {ai} is not a scalar integer accessor"
        )));
    }
    Ok(Some(v.into_iter().map(|x| x as u32).collect()))
}

/// Positions, morph deltas and topology of the rig to build.
type Geometry = (Vec<f64>, Vec<Vec<f64>>, Option<Topology>);

/// Positions, deltas and topology merged back onto the source vertices of a facecal export
/// (`extras.facecal.sourceVertex` = `srcv`, `fc` the `extras.facecal` object).
fn merge_source_vertices(
    cx: &Ctx,
    fc: &Value,
    srcv: &[u32],
    positions: &[f64],
    deltas: &[Vec<f64>],
    faces: &[Vec<u32>],
    uvs: Vec<[f32; 2]>,
) -> Result<Geometry> {
    let nv = fc["nVertices"].as_u64().unwrap_or(0) as usize;
    let ng = positions.len() / 3;
    if srcv.len() != ng || srcv.iter().any(|&v| v as usize >= nv) {
        return Err(cx.err(format!(
            "extras.facecal.sourceVertex: expected {ng} vertex numbers below nVertices = {nv}"
        )));
    }
    let merge = |x: &[f64]| {
        let mut out = vec![0.0; 3 * nv];
        for (g, &v) in srcv.iter().enumerate() {
            out[3 * v as usize..3 * v as usize + 3].copy_from_slice(&x[3 * g..3 * g + 3]);
        }
        out
    };
    let topo = Topology {
        faces: faces
            .iter()
            .map(|f| f.iter().map(|&g| srcv[g as usize]).collect())
            .collect(),
        face_uvs: if uvs.is_empty() {
            Vec::new()
        } else {
            faces.to_vec()
        },
        uvs,
    };
    Ok((
        merge(positions),
        deltas.iter().map(|d| merge(d)).collect::<Vec<_>>(),
        Some(topo),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_decodes_what_the_writer_encodes() {
        for s in [
            &b""[..],
            b"f",
            b"fo",
            b"foo",
            b"foobar",
            &[0, 255, 7, 128, 9],
        ] {
            assert_eq!(base64_decode(&super::super::base64(s)).unwrap(), s);
        }
        assert!(base64_decode("Z").is_none());
        assert!(base64_decode("Zm9v!").is_none());
    }

    #[test]
    fn trs_matches_the_matrix() {
        let cx = Ctx {
            path: Path::new("t.gltf"),
        };
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let n = serde_json::json!({"translation": [1, 2, 3], "rotation": [0, 0, s, s], "scale": [2, 2, 2]});
        let m = local_matrix(&cx, &n, 0).unwrap();
        // 90° about z, scale 2, then translate: x ↦ (1, 2 + 2, 3).
        let p = [1.0, 0.0, 0.0];
        let q: Vec<f64> = (0..3)
            .map(|r| (0..3).map(|c| m[r][c] * p[c]).sum::<f64>() + m[r][3])
            .collect();
        assert!(
            (q[0] - 1.0).abs() < 1e-12 && (q[1] - 4.0).abs() < 1e-12 && (q[2] - 3.0).abs() < 1e-12,
            "{q:?}"
        );
        let mat: Vec<f64> = (0..16).map(|k| m[k % 4][k / 4]).collect();
        let m2 = local_matrix(&cx, &serde_json::json!({ "matrix": mat }), 0).unwrap();
        assert_eq!(m, m2);
    }

    /// The error of reading the glTF JSON `js` as the file `name` (it must fail).
    fn parse_err(name: &str, js: &[u8]) -> String {
        parse_gltf(Path::new(name), js, None, &GltfReadOptions::default())
            .unwrap_err()
            .to_string()
    }

    /// A buffer whose byteLength is not a whole number is refused, not ignored.
    #[test]
    fn byte_lengths_must_be_whole_numbers() {
        for n in ["-1", "647716.5", "\"647716\""] {
            let js = format!(
                r#"{{"asset":{{"version":"2.0"}},"buffers":[{{"byteLength":{n},"uri":"data:application/octet-stream;base64,AAAAAA=="}}]}}"#
            );
            let e = parse_err("b.gltf", js.as_bytes());
            assert!(
                e.contains("buffers[0].byteLength") && e.contains("whole number"),
                "{n}: {e}"
            );
        }
    }

    /// One target accessor named by a thousand targets of a 100,000-vertex mesh: refused
    /// before 2.4 GB of dense deltas are allocated.
    #[test]
    fn targets_times_vertices_are_bounded() {
        let targets = vec![r#"{"POSITION":0}"#; 1000].join(",");
        let js = format!(
            r#"{{"asset":{{"version":"2.0"}},"accessors":[{{"componentType":5126,"count":100000,"type":"VEC3","min":[0,0,0],"max":[0,0,0]}}],
            "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0}},"targets":[{targets}]}}]}}]}}"#
        );
        let e = parse_err("t.gltf", js.as_bytes());
        assert!(
            e.contains("t.gltf") && e.contains("1000 morph targets × 100000 vertices"),
            "{e}"
        );
    }

    #[test]
    fn an_empty_accessor_past_its_view_is_an_error() {
        let js = br#"{"asset":{"version":"2.0"},"buffers":[{"byteLength":4,"uri":"data:application/octet-stream;base64,AAAAAA=="}],
            "bufferViews":[{"buffer":0,"byteLength":4}],
            "accessors":[{"bufferView":0,"byteOffset":64,"componentType":5126,"count":0,"type":"VEC3"}],
            "meshes":[{"primitives":[{"attributes":{"POSITION":0},"targets":[{"POSITION":0}]}]}]}"#;
        let e = parse_gltf(Path::new("e.gltf"), js, None, &GltfReadOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("e.gltf") && e.contains("accessors[0]"), "{e}");
    }

    #[test]
    fn non_finite_texture_coordinates_are_an_error() {
        // POSITION 3 × (0,0,0); TEXCOORD_0 (NaN, 0) then 2 × (0, 0).
        let mut bin: Vec<u8> = vec![0; 36];
        bin.extend(f32::NAN.to_le_bytes());
        bin.extend([0u8; 20]);
        let uri = super::super::base64(&bin);
        let js = format!(
            r#"{{"asset":{{"version":"2.0"}},"buffers":[{{"byteLength":60,"uri":"data:application/octet-stream;base64,{uri}"}}],
            "bufferViews":[{{"buffer":0,"byteLength":36}},{{"buffer":0,"byteOffset":36,"byteLength":24}}],
            "accessors":[{{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3"}},{{"bufferView":1,"componentType":5126,"count":3,"type":"VEC2"}}],
            "meshes":[{{"primitives":[{{"attributes":{{"POSITION":0,"TEXCOORD_0":1}},"targets":[{{"POSITION":0}}]}}]}}]}}"#
        );
        let e = parse_gltf(
            Path::new("uv.gltf"),
            js.as_bytes(),
            None,
            &GltfReadOptions::default(),
        )
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("uv.gltf") && e.contains("TEXCOORD_0 0 is not finite"),
            "{e}"
        );
    }

    #[test]
    fn normalized_components_follow_the_spec() {
        assert_eq!(Component::I16.read(&(-32768i16).to_le_bytes(), true), -1.0);
        assert_eq!(Component::I16.read(&32767i16.to_le_bytes(), true), 1.0);
        assert_eq!(Component::U8.read(&[255], true), 1.0);
        assert_eq!(Component::I8.read(&[0x81], true), -1.0);
        assert_eq!(Component::U16.read(&7u16.to_le_bytes(), false), 7.0);
    }
}
