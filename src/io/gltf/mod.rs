//! glTF 2.0: a blendshape rig as a mesh with morph targets (one per control, names in the
//! mesh's `extras.targetNames`), optionally with an animation of the morph weights; and the
//! reverse, a rig from a glTF mesh with morph targets.
//!
//! Writer details: polygons are fan-triangulated; when the rig has UVs whose indices differ
//! from the vertex indices, vertices are split per (vertex, UV) pair and the mesh's
//! `extras.facecal.sourceVertex` names an accessor (u32, one per glTF vertex) holding the
//! rig vertex of each glTF vertex, so that `rig import` restores the original vertices,
//! quads and UVs exactly. Morph targets are sparse accessors (only moving vertices are
//! stored). Positions are float32 in the rig's own units (glTF viewers assume metres).
//! Texture coordinates are flipped to glTF's convention (t = 1 − v). Combination shapes
//! cannot be expressed as morph targets and are left out (with a warning).

pub mod meshopt;
pub mod original;
pub mod read;

use crate::error::{Error, Result};
use crate::io::{atomic_write, extension};
use crate::rig::{BlendshapeRig, Rig, RigExt, Shape, Topology};
use gltf_json as json;
use json::validation::Checked::Valid;
use json::validation::USize64;
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::Path;

/// Interpolation of an exported animation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Interpolation {
    /// Linear between keyframes.
    Linear,
    /// Held until the next keyframe.
    Step,
}

/// An animation of the rig's controls: one keyframe per frame.
#[derive(Clone, Copy, Debug)]
pub struct GltfAnimation<'a> {
    /// Frames × controls (the rig's control order).
    pub frames: &'a [Vec<f64>],
    /// Frames per second (> 0).
    pub fps: f64,
    /// Keyframe interpolation.
    pub interpolation: Interpolation,
}

impl GltfAnimation<'_> {
    /// Checks the fps (positive) and the frames (at least one, each of `n` controls).
    fn check(&self, n: usize) -> Result<()> {
        if let Some(m) = crate::io::fps_problem(self.fps) {
            return Err(Error::invalid(format!("animation fps: {m}")));
        }
        if self.frames.is_empty() {
            return Err(Error::invalid("the animation has no frame"));
        }
        if let Some(k) = self.frames.iter().position(|f| f.len() != n) {
            return Err(Error::shape(
                format!("animation frame {k}"),
                n,
                self.frames[k].len(),
            ));
        }
        // glTF wants finite, strictly increasing key times (f32 seconds).
        let t = self.times();
        if let Some(k) = (1..t.len()).find(|&k| !(t[k].is_finite() && t[k] > t[k - 1])) {
            return Err(Error::invalid(format!(
                "animation of {} frames at {} fps: the key time of frame {k} ({} s) is not after frame {}'s in f32 seconds; use a lower frame count or another fps",
                self.frames.len(),
                self.fps,
                t[k],
                k - 1
            )));
        }
        Ok(())
    }

    /// The keyframe times in seconds (frame k at k / fps).
    fn times(&self) -> Vec<f32> {
        (0..self.frames.len())
            .map(|k| (k as f64 / self.fps) as f32)
            .collect()
    }
}

/// Writes `rig` as glTF (`.glb` binary, or `.gltf` JSON with the buffer embedded as a data
/// URI), with an optional animation (frames × controls, fps; LINEAR interpolation).
pub fn write_gltf(
    path: &Path,
    rig: &BlendshapeRig,
    animation: Option<(&[Vec<f64>], f64)>,
) -> Result<()> {
    let anim = animation.map(|(frames, fps)| GltfAnimation {
        frames,
        fps,
        interpolation: Interpolation::Linear,
    });
    write_gltf_with(path, rig, anim.as_ref())
}

/// [`write_gltf`] with the full animation options.
pub fn write_gltf_with(
    path: &Path,
    rig: &BlendshapeRig,
    animation: Option<&GltfAnimation>,
) -> Result<()> {
    let binary = match extension(path).as_str() {
        "glb" => true,
        "gltf" => false,
        other => {
            return Err(Error::parse(
                path,
                None,
                format!("unknown glTF extension `{other}`; expected .glb or .gltf"),
            ))
        }
    };
    let bytes = gltf_bytes(rig, animation, binary)?;
    atomic_write(path, |w| {
        w.write_all(&bytes).map_err(|e| Error::io(path, e))
    })
}

/// [`write_gltf_with`] for any rig whose outputs are mesh vertices. A rig affine in the
/// controls (a blendshape rig without combinations, a linear rig over vertices) is written
/// exactly: the morph targets are the columns of ∂R/∂c at c = 0 under the rig's own θ, the
/// neutral is R(0; θ). Any other vertex rig (skinned joint rig, PCA rig with a jaw, blendshapes
/// with combinations) is written as its per-control poses ([`poses_as_blendshape`]).
pub fn write_gltf_dyn(path: &Path, rig: &dyn Rig, animation: Option<&GltfAnimation>) -> Result<()> {
    let b = if rig.is_affine_in_c() {
        affine_as_blendshape(rig)?
    } else {
        poses_as_blendshape(rig)?
    };
    write_gltf_with(path, &b, animation)
}

/// A vertex rig as the blendshape rig of its per-control poses: neutral R(0; θ) and one shape
/// R(e_j; θ) − R(0; θ) per control (e_j: control j at 1, clamped to its bounds), under the
/// rig's own θ. Exact at the neutral and at each single control at 1; combinations and
/// nonlinear motion (joint rotations, the jaw) are only approximated between them.
pub fn poses_as_blendshape(rig: &dyn Rig) -> Result<BlendshapeRig> {
    use rayon::prelude::*;
    if rig.output_kind() != crate::rig::OutputKind::Vertices || rig.n_outputs() % 3 != 0 {
        return Err(Error::invalid(format!(
            "a {} rig without vertex outputs cannot be written as a mesh",
            rig.framework()
        )));
    }
    let theta = rig.params();
    let n = rig.n_controls();
    let rest = rig.rest(theta);
    let shapes: Vec<Shape> = (0..n)
        .into_par_iter()
        .map(|j| {
            let mut e = vec![0.0; n];
            e[j] = 1.0_f64.clamp(rig.bounds()[j].0, rig.bounds()[j].1);
            let d = crate::linalg::sub(&rig.eval(&e, theta), &rest);
            Shape::from_dense(rig.control_names()[j].clone(), &d, Some(0.0))
        })
        .collect();
    let mut b = BlendshapeRig::new(rest, shapes)?;
    b.set_bounds(rig.bounds().to_vec())?;
    b.set_topology(rig.topology().cloned());
    Ok(b)
}

/// Writes the rig of a rig file as glTF under parameters `theta` (the rig's own θ, or a
/// tracking rig's θ_T), with an optional animation: a blendshape rig directly (combination
/// shapes left out, with a warning), any other affine vertex rig through
/// [`affine_as_blendshape`]. The one writer behind `retarget -o anim.glb` and `track --glb`.
pub fn write_gltf_rig(
    path: &Path,
    rig: &crate::io::AnyRig,
    theta: &[f64],
    animation: Option<&GltfAnimation>,
) -> Result<()> {
    let mut rig = rig.clone();
    if theta != rig.as_rig().params() {
        if theta.len() != rig.as_rig().n_params() {
            return Err(Error::shape("θ", rig.as_rig().n_params(), theta.len()));
        }
        rig.as_rig_mut().set_params(theta);
    }
    match &rig {
        crate::io::AnyRig::Blendshape(b) => write_gltf_with(path, b, animation),
        other => write_gltf_dyn(path, other.as_rig(), animation),
    }
}

/// Writes the animation of `file`'s rig under `theta` as glTF: into a copy of the original
/// asset when the rig was imported from glTF and that file is still there
/// ([`original::write_into_original`]: every mesh, material, node and animation kept, the new
/// animation driving the original node), else the rig alone ([`write_gltf_rig`]). Returns the
/// original asset used, if any. The one writer behind `retarget -o anim.glb` and `track --glb`.
pub fn write_gltf_animation(
    path: &Path,
    file: &crate::io::RigFile,
    theta: &[f64],
    animation: &GltfAnimation,
) -> Result<Option<original::OriginalAsset>> {
    if let Some(asset) = original::OriginalAsset::from_meta(&file.meta) {
        if asset.path.is_file() {
            original::write_into_original(
                &asset,
                file.rig.as_rig().control_names(),
                animation,
                path,
            )?;
            return Ok(Some(asset));
        }
        tracing::warn!(
            "the rig's original asset {} is not there any more; writing the rig's own mesh",
            asset.path.display()
        );
    }
    write_gltf_rig(path, &file.rig, theta, Some(animation))?;
    Ok(None)
}

/// An affine vertex rig as a [`BlendshapeRig`] with the same neutral, shapes (sparse),
/// names, bounds and topology.
pub fn affine_as_blendshape(rig: &dyn Rig) -> Result<BlendshapeRig> {
    if rig.output_kind() != crate::rig::OutputKind::Vertices || rig.n_outputs() % 3 != 0 {
        return Err(Error::invalid(format!(
            "a {} rig without vertex outputs cannot be written as a mesh",
            rig.framework()
        )));
    }
    if !rig.is_affine_in_c() {
        return Err(Error::invalid(format!(
            "the {} rig is not affine in its controls (combination shapes?); glTF morph targets cannot express it",
            rig.framework()
        )));
    }
    let theta = rig.params();
    let n = rig.n_controls();
    let zero = vec![0.0; n];
    let j = rig.jacobian_c(&zero, theta);
    let shapes = (0..n)
        .map(|k| Shape::from_dense(rig.control_names()[k].clone(), j.col_as_slice(k), Some(0.0)))
        .collect();
    let mut b = BlendshapeRig::new(rig.rest(theta), shapes)?;
    b.set_bounds(rig.bounds().to_vec())?;
    b.set_topology(rig.topology().cloned());
    Ok(b)
}

struct Builder {
    root: json::Root,
    bin: Vec<u8>,
}

impl Builder {
    fn view(
        &mut self,
        bytes: &[u8],
        target: Option<json::buffer::Target>,
    ) -> json::Index<json::buffer::View> {
        while self.bin.len() % 4 != 0 {
            self.bin.push(0);
        }
        let offset = self.bin.len();
        self.bin.extend_from_slice(bytes);
        self.root.push(json::buffer::View {
            buffer: json::Index::new(0),
            byte_length: USize64::from(bytes.len()),
            byte_offset: Some(USize64::from(offset)),
            byte_stride: None,
            name: None,
            target: target.map(Valid),
            extensions: None,
            extras: Default::default(),
        })
    }
    #[allow(clippy::too_many_arguments)]
    fn accessor(
        &mut self,
        view: Option<json::Index<json::buffer::View>>,
        count: usize,
        ct: json::accessor::ComponentType,
        ty: json::accessor::Type,
        minmax: Option<(Vec<f32>, Vec<f32>)>,
        sparse: Option<json::accessor::sparse::Sparse>,
    ) -> json::Index<json::Accessor> {
        let (min, max) = match minmax {
            Some((a, b)) => (Some(json::Value::from(a)), Some(json::Value::from(b))),
            None => (None, None),
        };
        self.root.push(json::Accessor {
            buffer_view: view,
            byte_offset: view.map(|_| USize64(0)),
            count: USize64::from(count),
            component_type: Valid(json::accessor::GenericComponentType(ct)),
            extensions: None,
            extras: Default::default(),
            type_: Valid(ty),
            min,
            max,
            name: None,
            normalized: false,
            sparse,
        })
    }
}

/// The parts of [`gltf_bytes`]'s document, each appended to the binary buffer in the order
/// they are called.
impl Builder {
    /// The POSITION accessor: the neutral at glTF vertex `g` (rig vertex `src[g]`).
    fn positions(&mut self, neutral: &[f64], src: &[u32]) -> json::Index<json::Accessor> {
        use json::accessor::{ComponentType as C, Type as T};
        let pos: Vec<[f32; 3]> = src
            .iter()
            .map(|&v| {
                let v = v as usize;
                [
                    neutral[3 * v] as f32,
                    neutral[3 * v + 1] as f32,
                    neutral[3 * v + 2] as f32,
                ]
            })
            .collect();
        let pv = self.view(
            &f32_bytes(pos.iter().flatten().copied()),
            Some(json::buffer::Target::ArrayBuffer),
        );
        self.accessor(
            Some(pv),
            src.len(),
            C::F32,
            T::Vec3,
            Some(min_max3(pos.iter().copied())),
            None,
        )
    }

    /// The NORMAL accessor: area-weighted vertex normals of the neutral, summed per rig
    /// vertex (so a UV seam stays smooth), unit length ((0, 0, 1) for a vertex on no triangle).
    fn normals(
        &mut self,
        neutral: &[f64],
        src: &[u32],
        tris: &[[u32; 3]],
        n_vertices: usize,
    ) -> json::Index<json::Accessor> {
        use json::accessor::{ComponentType as C, Type as T};
        let p = |g: u32| {
            let v = src[g as usize] as usize;
            [neutral[3 * v], neutral[3 * v + 1], neutral[3 * v + 2]]
        };
        let mut acc = vec![[0.0f64; 3]; n_vertices];
        for t in tris {
            let (a, b, c) = (p(t[0]), p(t[1]), p(t[2]));
            let (u, w) = (
                [b[0] - a[0], b[1] - a[1], b[2] - a[2]],
                [c[0] - a[0], c[1] - a[1], c[2] - a[2]],
            );
            let n = [
                u[1] * w[2] - u[2] * w[1],
                u[2] * w[0] - u[0] * w[2],
                u[0] * w[1] - u[1] * w[0],
            ];
            for &g in t {
                let v = &mut acc[src[g as usize] as usize];
                for k in 0..3 {
                    v[k] += n[k];
                }
            }
        }
        let normals: Vec<f32> = src
            .iter()
            .flat_map(|&v| {
                let n = acc[v as usize];
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                if len > 0.0 && len.is_finite() {
                    [
                        (n[0] / len) as f32,
                        (n[1] / len) as f32,
                        (n[2] / len) as f32,
                    ]
                } else {
                    [0.0, 0.0, 1.0]
                }
            })
            .collect();
        let nv = self.view(
            &f32_bytes(normals.into_iter()),
            Some(json::buffer::Target::ArrayBuffer),
        );
        self.accessor(Some(nv), src.len(), C::F32, T::Vec3, None, None)
    }

    /// The TEXCOORD_0 accessor (V flipped to glTF's convention; (0, 0) without a UV).
    fn texcoords(&mut self, t: &Topology, uv_of: &[Option<u32>]) -> json::Index<json::Accessor> {
        use json::accessor::{ComponentType as C, Type as T};
        let uv: Vec<f32> = uv_of
            .iter()
            .flat_map(|u| match u {
                Some(u) => {
                    let [s, v] = t.uvs[*u as usize];
                    [s, 1.0 - v]
                }
                None => [0.0, 0.0],
            })
            .collect();
        let uvv = self.view(
            &f32_bytes(uv.into_iter()),
            Some(json::buffer::Target::ArrayBuffer),
        );
        self.accessor(Some(uvv), uv_of.len(), C::F32, T::Vec2, None, None)
    }

    /// The triangle index accessor (none without triangles).
    fn indices(&mut self, tris: &[[u32; 3]]) -> Option<json::Index<json::Accessor>> {
        use json::accessor::{ComponentType as C, Type as T};
        if tris.is_empty() {
            return None;
        }
        let iv = self.view(
            &u32_bytes(tris.iter().flatten().copied()),
            Some(json::buffer::Target::ElementArrayBuffer),
        );
        Some(self.accessor(Some(iv), 3 * tris.len(), C::U32, T::Scalar, None, None))
    }

    /// One morph target of dense rig deltas `d`: a sparse accessor over the glTF vertices
    /// whose rig vertex moves.
    fn morph_target(&mut self, d: &[f64], src: &[u32]) -> json::mesh::MorphTarget {
        use json::accessor::{ComponentType as C, Type as T};
        let ng = src.len();
        let mut idx = Vec::new();
        let mut val: Vec<[f32; 3]> = Vec::new();
        for (g, &v) in src.iter().enumerate() {
            let v = v as usize;
            let x = [d[3 * v] as f32, d[3 * v + 1] as f32, d[3 * v + 2] as f32];
            if x != [0.0; 3] {
                idx.push(g as u32);
                val.push(x);
            }
        }
        if idx.is_empty() {
            idx.push(0);
            val.push([0.0; 3]);
        }
        let (mut lo, mut hi) = min_max3(val.iter().copied());
        if idx.len() < ng {
            for k in 0..3 {
                lo[k] = lo[k].min(0.0);
                hi[k] = hi[k].max(0.0);
            }
        }
        let iv = self.view(&u32_bytes(idx.iter().copied()), None);
        let vv = self.view(&f32_bytes(val.iter().flatten().copied()), None);
        let sparse = json::accessor::sparse::Sparse {
            count: USize64::from(idx.len()),
            indices: json::accessor::sparse::Indices {
                buffer_view: iv,
                byte_offset: USize64(0),
                component_type: Valid(json::accessor::IndexComponentType(C::U32)),
                extensions: None,
                extras: Default::default(),
            },
            values: json::accessor::sparse::Values {
                buffer_view: vv,
                byte_offset: USize64(0),
                extensions: None,
                extras: Default::default(),
            },
            extensions: None,
            extras: Default::default(),
        };
        let a = self.accessor(None, ng, C::F32, T::Vec3, Some((lo, hi)), Some(sparse));
        json::mesh::MorphTarget {
            positions: Some(a),
            normals: None,
            tangents: None,
        }
    }

    /// The mesh's extras: the target names and facecal's own vertex map (`sourceVertex`
    /// when the glTF vertices are split, `faceArities` for polygons).
    fn mesh_extras(
        &mut self,
        rig: &BlendshapeRig,
        src: &[u32],
        split: bool,
    ) -> Result<Box<serde_json::value::RawValue>> {
        use json::accessor::{ComponentType as C, Type as T};
        let mut extras = serde_json::json!({ "targetNames": rig.control_names() });
        let mut fc = serde_json::Map::new();
        if metres_per_unit(rig).is_some() {
            // The node scales the positions to metres (glTF's unit).
            fc.insert("lengths".into(), "m".into());
        }
        if split {
            let sv = self.view(&u32_bytes(src.iter().copied()), None);
            let sa = self.accessor(Some(sv), src.len(), C::U32, T::Scalar, None, None);
            fc.insert("sourceVertex".into(), sa.value().into());
            fc.insert("nVertices".into(), rig.n_vertices().into());
        }
        if let Some(t) = rig
            .topology()
            .filter(|t| t.faces.iter().any(|f| f.len() != 3))
        {
            let av = self.view(&u32_bytes(t.faces.iter().map(|f| f.len() as u32)), None);
            let aa = self.accessor(Some(av), t.faces.len(), C::U32, T::Scalar, None, None);
            fc.insert("faceArities".into(), aa.value().into());
        }
        if !fc.is_empty() {
            extras["facecal"] = serde_json::Value::Object(fc);
        }
        serde_json::value::RawValue::from_string(extras.to_string())
            .map_err(|e| Error::invalid(format!("glTF extras: {e}")))
    }

    /// The animation of `node`'s morph weights (checked by [`GltfAnimation::check`]).
    fn animation(&mut self, an: &GltfAnimation, node: json::Index<json::Node>) {
        use json::accessor::{ComponentType as C, Type as T};
        let times = an.times();
        let tv = self.view(&f32_bytes(times.iter().copied()), None);
        let last = *times.last().unwrap_or(&0.0);
        let ta = self.accessor(
            Some(tv),
            times.len(),
            C::F32,
            T::Scalar,
            Some((vec![0.0], vec![last])),
            None,
        );
        let w: Vec<f32> = an.frames.iter().flatten().map(|&x| x as f32).collect();
        let wv = self.view(&f32_bytes(w.iter().copied()), None);
        let wa = self.accessor(Some(wv), w.len(), C::F32, T::Scalar, None, None);
        self.root.push(json::Animation {
            extensions: None,
            extras: Default::default(),
            channels: vec![json::animation::Channel {
                sampler: json::Index::new(0),
                target: json::animation::Target {
                    extensions: None,
                    extras: Default::default(),
                    node,
                    path: Valid(json::animation::Property::MorphTargetWeights),
                },
                extensions: None,
                extras: Default::default(),
            }],
            name: Some("controls".into()),
            samplers: vec![json::animation::Sampler {
                extensions: None,
                extras: Default::default(),
                input: ta,
                interpolation: Valid(match an.interpolation {
                    Interpolation::Linear => json::animation::Interpolation::Linear,
                    Interpolation::Step => json::animation::Interpolation::Step,
                }),
                output: wa,
            }],
        });
    }

    /// The file: the asset header and the one buffer (embedded as a `data:` URI, or the GLB
    /// binary chunk).
    fn finish(mut self, binary: bool) -> Result<Vec<u8>> {
        while self.bin.len() % 4 != 0 {
            self.bin.push(0);
        }
        self.root.asset = json::Asset {
            generator: Some(format!("facecal {}", env!("CARGO_PKG_VERSION"))),
            version: "2.0".into(),
            ..Default::default()
        };
        let uri = (!binary)
            .then(|| format!("data:application/octet-stream;base64,{}", base64(&self.bin)));
        self.root.push(json::Buffer {
            byte_length: USize64::from(self.bin.len()),
            name: None,
            uri,
            extensions: None,
            extras: Default::default(),
        });
        let js = self
            .root
            .to_vec()
            .map_err(|e| Error::invalid(format!("glTF JSON: {e}")))?;
        if !binary {
            return Ok(js);
        }
        Ok(glb(js, Some(&self.bin)))
    }
}

/// A GLB container: the JSON chunk (padded with spaces) and, when given, the binary chunk
/// (already padded to 4 bytes).
fn glb(mut js: Vec<u8>, bin: Option<&[u8]>) -> Vec<u8> {
    while js.len() % 4 != 0 {
        js.push(b' ');
    }
    let total = 12 + 8 + js.len() + bin.map_or(0, |b| 8 + b.len());
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(js.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&js);
    if let Some(bin) = bin {
        out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(bin);
    }
    out
}

fn f32_bytes(x: impl Iterator<Item = f32>) -> Vec<u8> {
    x.flat_map(|v| v.to_le_bytes()).collect()
}
fn u32_bytes(x: impl Iterator<Item = u32>) -> Vec<u8> {
    x.flat_map(|v| v.to_le_bytes()).collect()
}
fn min_max3(points: impl Iterator<Item = [f32; 3]>) -> (Vec<f32>, Vec<f32>) {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for p in points {
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    (lo.to_vec(), hi.to_vec())
}

/// The glTF vertices of a rig: (rig vertex, UV index or none) per glTF vertex, and the
/// triangles in glTF vertex indices.
fn split_vertices(
    nv: usize,
    topo: Option<&Topology>,
) -> (Vec<u32>, Vec<Option<u32>>, Vec<[u32; 3]>) {
    match topo {
        // UV indices equal to vertex indices: no splitting, the vertex order is kept.
        Some(t) if !t.face_uvs.is_empty() && t.face_uvs == t.faces && t.uvs.len() == nv => (
            (0..nv as u32).collect(),
            (0..nv as u32).map(Some).collect(),
            t.triangles(),
        ),
        Some(t) if !t.face_uvs.is_empty() => {
            let mut map: HashMap<(u32, u32), u32> = HashMap::new();
            let mut src = Vec::new();
            let mut uv = Vec::new();
            let mut corner_ids: Vec<Vec<u32>> = Vec::with_capacity(t.faces.len());
            for (f, fu) in t.faces.iter().zip(&t.face_uvs) {
                let ids = f
                    .iter()
                    .zip(fu)
                    .map(|(&v, &u)| {
                        *map.entry((v, u)).or_insert_with(|| {
                            src.push(v);
                            uv.push(Some(u));
                            (src.len() - 1) as u32
                        })
                    })
                    .collect();
                corner_ids.push(ids);
            }
            // Vertices used by no face keep a glTF vertex too (no UV), so nothing is lost.
            let mut used = vec![false; nv];
            for &v in &src {
                used[v as usize] = true;
            }
            for (v, u) in used.iter().enumerate() {
                if !u {
                    src.push(v as u32);
                    uv.push(None);
                }
            }
            let tris = Topology {
                faces: corner_ids,
                uvs: Vec::new(),
                face_uvs: Vec::new(),
            }
            .triangles();
            (src, uv, tris)
        }
        Some(t) => ((0..nv as u32).collect(), Vec::new(), t.triangles()),
        None => ((0..nv as u32).collect(), Vec::new(), Vec::new()),
    }
}

fn gltf_bytes(
    rig: &BlendshapeRig,
    animation: Option<&GltfAnimation>,
    binary: bool,
) -> Result<Vec<u8>> {
    let n = rig.n_controls();
    if n == 0 {
        return Err(Error::invalid(
            "the rig has no control: glTF needs at least one morph target",
        ));
    }
    if rig.n_combinations() > 0 {
        tracing::warn!(
            "{} combination shapes cannot be written as glTF morph targets; left out",
            rig.n_combinations()
        );
    }
    let nv = rig.n_vertices();
    let topo = rig.topology();
    let (src, uv_of, tris) = split_vertices(nv, topo);
    let split = src.len() != nv || src.iter().enumerate().any(|(g, &v)| g as u32 != v);
    let mut b = Builder {
        root: json::Root::default(),
        bin: Vec::new(),
    };
    let mut attributes = BTreeMap::new();
    attributes.insert(
        Valid(json::mesh::Semantic::Positions),
        b.positions(rig.neutral(), &src),
    );
    if !tris.is_empty() {
        // Smooth shading: without normals viewers shade every triangle flat.
        attributes.insert(
            Valid(json::mesh::Semantic::Normals),
            b.normals(rig.neutral(), &src, &tris, nv),
        );
    }
    if let Some(t) = topo.filter(|t| !t.face_uvs.is_empty()) {
        attributes.insert(
            Valid(json::mesh::Semantic::TexCoords(0)),
            b.texcoords(t, &uv_of),
        );
    }
    let indices = b.indices(&tris);
    // Morph targets: sparse accessors over the glTF vertices whose rig vertex moves.
    let theta = rig.params();
    let mut targets = Vec::with_capacity(n);
    for j in 0..n {
        targets.push(b.morph_target(&rig.column_dense(j, theta), &src));
    }
    let extras = b.mesh_extras(rig, &src, split)?;
    let mesh = b.root.push(json::Mesh {
        extensions: None,
        extras: Some(extras),
        name: Some("facecal_rig".into()),
        primitives: vec![json::mesh::Primitive {
            attributes,
            extensions: None,
            extras: Default::default(),
            indices,
            material: None,
            mode: Valid(if tris.is_empty() {
                json::mesh::Mode::Points
            } else {
                json::mesh::Mode::Triangles
            }),
            targets: Some(targets),
        }],
        weights: Some(vec![0.0; n]),
    });
    // glTF lengths are metres: a rig of known unit is placed at metre scale by its node (the
    // positions stay the rig's, so nothing is lost to rounding).
    let k = metres_per_unit(rig).unwrap_or(1.0) as f32;
    let node = b.root.push(json::Node {
        mesh: Some(mesh),
        name: Some("facecal_rig".into()),
        scale: (k != 1.0).then_some([k, k, k]),
        ..Default::default()
    });
    let scene = b.root.push(json::Scene {
        extensions: None,
        extras: Default::default(),
        name: None,
        nodes: vec![node],
    });
    b.root.scene = Some(scene);
    if let Some(an) = animation {
        an.check(n)?;
        b.animation(an, node);
    }
    b.finish(binary)
}

/// Metres per unit of the rig's lengths, when its unit is known (its length scale was set
/// from a unit: `m`, `cm`, `mm`; [`crate::rig::units`]); None for a rig of unknown unit.
pub fn metres_per_unit(rig: &BlendshapeRig) -> Option<f64> {
    rig.inputs()
        .length_scale()
        .filter(|s| s.is_finite() && *s > 0.0)
        .map(|s| 0.01 / s)
}

/// Standard base64 with padding (the `base64` crate the `gltf` crate already brings).
fn base64(data: &[u8]) -> String {
    ::base64::encode(data)
}

/// Reads a blendshape rig from a glTF 2.0 file (the mesh [`read::parse_gltf`] picks by
/// default, in the file's coordinates and units).
pub fn read_gltf_rig(path: &Path) -> Result<BlendshapeRig> {
    let bytes = crate::files::read(path)?;
    parse_gltf_rig(path, &bytes, path.parent())
}

/// Parses a `.gltf` / `.glb` rig from memory, as [`read_gltf_rig`] does; `path` names the file
/// in errors, external buffers are read relative to `base` (`None`: only embedded buffers and
/// `data:` URIs are allowed).
pub fn parse_gltf_rig(path: &Path, bytes: &[u8], base: Option<&Path>) -> Result<BlendshapeRig> {
    read::parse_gltf(path, bytes, base, &read::GltfReadOptions::default()).map(|(r, _)| r)
}

/// Re-forms the polygons of a fan triangulation: a polygon of arity a became the a − 2
/// consecutive triangles (p0, pk, pk+1). None when the arities do not match the triangles.
fn unfan(tris: &[Vec<u32>], arities: &[u32]) -> Option<Vec<Vec<u32>>> {
    let mut out = Vec::with_capacity(arities.len());
    let mut t = 0usize;
    for &a in arities {
        if a < 3 {
            return None;
        }
        let k = a as usize - 2;
        let group = tris.get(t..t + k)?;
        let mut poly = vec![group[0][0], group[0][1], group[0][2]];
        for tri in &group[1..] {
            if tri[0] != poly[0] || tri[1] != *poly.last()? {
                return None;
            }
            poly.push(tri[2]);
        }
        out.push(poly);
        t += k;
    }
    (t == tris.len()).then_some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc4648() {
        assert_eq!(base64(b""), "");
        assert_eq!(base64(b"f"), "Zg==");
        assert_eq!(base64(b"fo"), "Zm8=");
        assert_eq!(base64(b"foobar"), "Zm9vYmFy");
    }

    #[test]
    fn glb_and_gltf_round_trip() {
        let rig = crate::io::rigfile::tests::small_rig();
        let dir = tempfile::tempdir().unwrap();
        for ext in ["glb", "gltf"] {
            let p = dir.path().join(format!("r.{ext}"));
            let frames = vec![vec![0.0, 0.0], vec![1.0, 0.5]];
            write_gltf(&p, &rig, Some((&frames, 30.0))).unwrap();
            let back = read_gltf_rig(&p).unwrap();
            assert_eq!(back.control_names(), rig.control_names());
            assert_eq!(back.n_vertices(), rig.n_vertices());
            for c in [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]] {
                let a = back.eval(&c, back.params());
                let b = rig.eval(&c, rig.params());
                assert!(
                    a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-6),
                    "{ext} {c:?}"
                );
            }
            let t = back.topology().unwrap();
            assert_eq!(t.faces, rig.topology().unwrap().faces);
            assert_eq!(t.uvs.len(), 4);
        }
    }

    #[test]
    fn dyn_rig_export_matches_the_blendshape_export() {
        let mut rig = crate::io::rigfile::tests::small_rig();
        assert!(
            affine_as_blendshape(&rig).is_err(),
            "combinations are not affine"
        );
        rig = BlendshapeRig::new(
            rig.neutral().to_vec(),
            (0..2)
                .map(|k| {
                    Shape::from_dense(
                        rig.control_names()[k].clone(),
                        &rig.column_dense(k, rig.params()),
                        Some(0.0),
                    )
                })
                .collect(),
        )
        .unwrap();
        let b = affine_as_blendshape(&rig).unwrap();
        assert_eq!(
            b.eval(&[0.3, 0.9], b.params()),
            rig.eval(&[0.3, 0.9], rig.params())
        );
        let dir = tempfile::tempdir().unwrap();
        write_gltf_dyn(&dir.path().join("d.glb"), &rig, None).unwrap();
        let lin = crate::rig::LinearRig::new(3, 1, &[1.0, 2.0, 3.0]);
        assert!(affine_as_blendshape(&lin).is_err());
    }

    #[test]
    fn duplicate_target_names_are_an_error() {
        let rig = crate::io::rigfile::tests::small_rig();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("dup.gltf");
        write_gltf(&p, &rig, None).unwrap();
        let text = std::fs::read_to_string(&p)
            .unwrap()
            .replace(r#"["a","b"]"#, r#"["a","a"]"#);
        std::fs::write(&p, text).unwrap();
        let e = read_gltf_rig(&p).unwrap_err().to_string();
        assert!(
            e.contains("dup.gltf") && e.contains("duplicate control name"),
            "{e}"
        );
    }

    #[test]
    fn gltf_without_targets_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("plain.gltf");
        let js = r#"{"asset":{"version":"2.0"},"buffers":[{"byteLength":36,"uri":"data:application/octet-stream;base64,AAAAAAAAAAAAAAAAAACAPwAAAAAAAAAAAAAAAAAAgD8AAAAA"}],
            "bufferViews":[{"buffer":0,"byteLength":36}],
            "accessors":[{"bufferView":0,"componentType":5126,"count":3,"type":"VEC3","min":[0,0,0],"max":[1,1,0]}],
            "meshes":[{"primitives":[{"attributes":{"POSITION":0}}]}]}"#;
        std::fs::write(&p, js).unwrap();
        let e = read_gltf_rig(&p).unwrap_err().to_string();
        assert!(
            e.contains("plain.gltf") && e.contains("no morph targets"),
            "{e}"
        );
        std::fs::write(&p, "{not json").unwrap();
        assert!(read_gltf_rig(&p)
            .unwrap_err()
            .to_string()
            .contains("not a valid glTF"));
    }
}
