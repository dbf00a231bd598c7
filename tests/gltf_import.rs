//! glTF import of assets as artists ship them, on fixtures built here with gltf-json (no
//! downloads): KHR_mesh_quantization and EXT_meshopt_compression morph targets with texture
//! extensions that must not block the import, an eye-first multi-mesh avatar, a
//! multi-primitive face in metres under a node hierarchy.

mod common;

use facecal::io::gltf::read::{parse_gltf, GltfReadOptions, GltfSource};
use facecal::io::{import_rig, ImportOptions};
use facecal::rig::{BlendshapeRig, RigExt};
use gltf_json as json;
use json::validation::Checked::Valid;
use json::validation::USize64;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use json::accessor::{ComponentType as C, Type as T};

/// A GLB under construction: the JSON model and the binary chunk.
struct Glb {
    root: json::Root,
    bin: Vec<u8>,
}

impl Glb {
    fn new() -> Self {
        Glb {
            root: json::Root {
                asset: json::Asset {
                    version: "2.0".into(),
                    generator: Some("a test exporter".into()),
                    ..Default::default()
                },
                ..Default::default()
            },
            bin: Vec::new(),
        }
    }
    fn view(&mut self, bytes: &[u8], stride: Option<usize>) -> json::Index<json::buffer::View> {
        while self.bin.len() % 4 != 0 {
            self.bin.push(0);
        }
        let off = self.bin.len();
        self.bin.extend_from_slice(bytes);
        self.root.push(json::buffer::View {
            buffer: json::Index::new(0),
            byte_length: USize64::from(bytes.len()),
            byte_offset: Some(USize64::from(off)),
            byte_stride: stride.map(json::buffer::Stride),
            name: None,
            target: None,
            extensions: None,
            extras: Default::default(),
        })
    }
    fn accessor(
        &mut self,
        view: json::Index<json::buffer::View>,
        count: usize,
        ct: C,
        ty: T,
        normalized: bool,
        minmax: Option<([f64; 3], [f64; 3])>,
    ) -> json::Index<json::Accessor> {
        let (min, max) = match minmax {
            Some((a, b)) => (
                Some(json::Value::from(a.to_vec())),
                Some(json::Value::from(b.to_vec())),
            ),
            None => (None, None),
        };
        self.root.push(json::Accessor {
            buffer_view: Some(view),
            byte_offset: Some(USize64(0)),
            count: USize64::from(count),
            component_type: Valid(json::accessor::GenericComponentType(ct)),
            extensions: None,
            extras: Default::default(),
            type_: Valid(ty),
            min,
            max,
            name: None,
            normalized,
            sparse: None,
        })
    }
    fn mesh(
        &mut self,
        name: &str,
        prims: Vec<json::mesh::Primitive>,
        target_names: &[&str],
    ) -> json::Index<json::Mesh> {
        let extras = serde_json::json!({ "targetNames": target_names }).to_string();
        self.root.push(json::Mesh {
            extensions: None,
            extras: Some(serde_json::value::RawValue::from_string(extras).unwrap()),
            name: Some(name.into()),
            primitives: prims,
            weights: None,
        })
    }
    fn node(&mut self, n: json::Node) -> json::Index<json::Node> {
        self.root.push(n)
    }
    /// The document as a JSON value (to add what gltf-json cannot express) and the GLB bytes.
    fn value(&self) -> serde_json::Value {
        serde_json::to_value(&self.root).unwrap()
    }
    fn bytes(&self, mut v: serde_json::Value) -> Vec<u8> {
        let mut bin = self.bin.clone();
        while bin.len() % 4 != 0 {
            bin.push(0);
        }
        if v["buffers"].as_array().is_none_or(|b| b.is_empty()) {
            v["buffers"] = serde_json::json!([{ "byteLength": bin.len() }]);
        } else {
            v["buffers"][0]["byteLength"] = bin.len().into();
        }
        let mut js = serde_json::to_vec(&v).unwrap();
        while js.len() % 4 != 0 {
            js.push(b' ');
        }
        let total = 12 + 8 + js.len() + 8 + bin.len();
        let mut out = Vec::new();
        out.extend_from_slice(b"glTF");
        out.extend_from_slice(&2u32.to_le_bytes());
        out.extend_from_slice(&(total as u32).to_le_bytes());
        out.extend_from_slice(&(js.len() as u32).to_le_bytes());
        out.extend_from_slice(b"JSON");
        out.extend_from_slice(&js);
        out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(&bin);
        out
    }
}

fn prim(
    pos: json::Index<json::Accessor>,
    indices: Option<json::Index<json::Accessor>>,
    targets: &[json::Index<json::Accessor>],
) -> json::mesh::Primitive {
    let mut attributes = BTreeMap::new();
    attributes.insert(Valid(json::mesh::Semantic::Positions), pos);
    json::mesh::Primitive {
        attributes,
        extensions: None,
        extras: Default::default(),
        indices,
        material: None,
        mode: Valid(json::mesh::Mode::Triangles),
        targets: Some(
            targets
                .iter()
                .map(|&t| json::mesh::MorphTarget {
                    positions: Some(t),
                    normals: None,
                    tangents: None,
                })
                .collect(),
        ),
    }
}

/// Per-axis (min, max) of xyz triples, as glTF requires of POSITION accessors.
fn bounds3(x: &[f32]) -> ([f64; 3], [f64; 3]) {
    let lo = [0, 1, 2].map(|k| {
        x.iter()
            .skip(k)
            .step_by(3)
            .fold(f64::INFINITY, |a, &b| a.min(b as f64))
    });
    let hi = [0, 1, 2].map(|k| {
        x.iter()
            .skip(k)
            .step_by(3)
            .fold(f64::NEG_INFINITY, |a, &b| a.max(b as f64))
    });
    (lo, hi)
}

fn f32_bytes(x: &[f32]) -> Vec<u8> {
    x.iter().flat_map(|v| v.to_le_bytes()).collect()
}
fn i16_bytes(x: &[i16]) -> Vec<u8> {
    x.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// A 3 × 3 grid, 8 triangles.
fn grid_triangles() -> Vec<u16> {
    let mut t = Vec::new();
    for i in 0..2u16 {
        for j in 0..2u16 {
            let a = 3 * i + j;
            t.extend([a, a + 3, a + 1, a + 1, a + 3, a + 4]);
        }
    }
    t
}

/// Quantized positions (int16, stride 8: xyz + padding, as gltfpack writes them) of the grid.
fn quantized_grid() -> Vec<i16> {
    let mut q = Vec::new();
    for i in 0..3i16 {
        for j in 0..3i16 {
            q.extend([100 * i, 100 * j, 10 * i * j, 0]);
        }
    }
    q
}

/// Two targets, int16 normalized (stride 8): jawOpen moves vertex 4 by 0.5 in z, the other
/// moves vertices 0 and 8 by −1 / +1 in x.
fn quantized_targets() -> [Vec<i16>; 2] {
    let mut a = vec![0i16; 36];
    a[4 * 4 + 2] = 16384;
    let mut b = vec![0i16; 36];
    b[0] = -32767;
    b[8 * 4] = 32767;
    [a, b]
}

/// The dequantizing node: scale 1e-3 (positions in metres), then a translation.
fn quant_node(mesh: json::Index<json::Mesh>) -> json::Node {
    json::Node {
        mesh: Some(mesh),
        name: Some("Head".into()),
        scale: Some([0.001; 3]),
        translation: Some([0.01, 0.02, 0.03]),
        ..Default::default()
    }
}

/// A KHR_mesh_quantization face; `meshopt` compresses its views with EXT_meshopt_compression.
/// Both also carry a KHR_texture_basisu texture (no `source`) and a material extension.
fn quantized_face(meshopt: bool) -> Vec<u8> {
    let mut g = Glb::new();
    let q = quantized_grid();
    let [ta, tb] = quantized_targets();
    let tri = grid_triangles();
    let plain: [Vec<u8>; 4] = [
        i16_bytes(&q),
        i16_bytes(&ta),
        i16_bytes(&tb),
        tri.iter().flat_map(|v| v.to_le_bytes()).collect(),
    ];
    let pv = g.view(&plain[0], Some(8));
    let av = g.view(&plain[1], Some(8));
    let bv = g.view(&plain[2], Some(8));
    let iv = g.view(&plain[3], None);
    let pa = g.accessor(
        pv,
        9,
        C::I16,
        T::Vec3,
        false,
        Some(([0.0; 3], [200.0, 200.0, 40.0])),
    );
    let aa = g.accessor(
        av,
        9,
        C::I16,
        T::Vec3,
        true,
        Some(([0.0; 3], [0.0, 0.0, 0.5])),
    );
    let ba = g.accessor(
        bv,
        9,
        C::I16,
        T::Vec3,
        true,
        Some(([-1.0, 0.0, 0.0], [1.0, 0.0, 0.0])),
    );
    let ia = g.accessor(iv, tri.len(), C::U16, T::Scalar, false, None);
    let mesh = g.mesh(
        "face",
        vec![prim(pa, Some(ia), &[aa, ba])],
        &["jawOpen", "mouthSmileLeft"],
    );
    let node = g.node(quant_node(mesh));
    g.root.push(json::Scene {
        extensions: None,
        extras: Default::default(),
        name: None,
        nodes: vec![node],
    });
    let mut v = g.value();
    v["scene"] = 0.into();
    v["textures"] =
        serde_json::json!([{ "extensions": { "KHR_texture_basisu": { "source": 0 } } }]);
    v["images"] = serde_json::json!([{ "uri": "face.ktx2", "mimeType": "image/ktx2" }]);
    v["materials"] = serde_json::json!([{ "extensions": { "KHR_materials_emissive_strength": { "emissiveStrength": 2.0 } } }]);
    let mut required = vec!["KHR_mesh_quantization", "KHR_texture_basisu"];
    if meshopt {
        // The compressed streams go into buffer 0 (the GLB chunk); the views keep their plain
        // layout over a fallback buffer 1 that has no data.
        let mut bin = Vec::new();
        let mut fallback_len = 0;
        for (k, p) in plain.iter().enumerate() {
            let (enc, stride, count, mode) = if k < 3 {
                let el: Vec<[u8; 8]> = p.chunks_exact(8).map(|c| c.try_into().unwrap()).collect();
                (
                    facecal::io::gltf::meshopt::encode_attributes(&el),
                    8,
                    9,
                    "ATTRIBUTES",
                )
            } else {
                let idx: Vec<u32> = tri.iter().map(|&i| i as u32).collect();
                (
                    facecal::io::gltf::meshopt::encode_triangles(&idx, 9),
                    2,
                    tri.len(),
                    "TRIANGLES",
                )
            };
            while bin.len() % 4 != 0 {
                bin.push(0);
            }
            let off = bin.len();
            bin.extend_from_slice(&enc);
            let view = &mut v["bufferViews"][k];
            view["buffer"] = 1.into();
            view["byteOffset"] = fallback_len.into();
            fallback_len += p.len().div_ceil(4) * 4;
            view["extensions"] = serde_json::json!({ "EXT_meshopt_compression": {
                "buffer": 0, "byteOffset": off, "byteLength": enc.len(),
                "byteStride": stride, "count": count, "mode": mode } });
        }
        let g2 = Glb {
            root: json::Root::default(),
            bin,
        };
        v["buffers"] = serde_json::json!([{ "byteLength": 0 },
            { "byteLength": fallback_len, "extensions": { "EXT_meshopt_compression": { "fallback": true } } }]);
        required.push("EXT_meshopt_compression");
        v["extensionsUsed"] = serde_json::json!(required
            .iter()
            .chain(&["KHR_materials_emissive_strength"])
            .collect::<Vec<_>>());
        v["extensionsRequired"] = serde_json::json!(required);
        return g2.bytes(v);
    }
    v["extensionsUsed"] = serde_json::json!(required
        .iter()
        .chain(&["KHR_materials_emissive_strength"])
        .collect::<Vec<_>>());
    v["extensionsRequired"] = serde_json::json!(required);
    g.bytes(v)
}

fn read(
    bytes: &[u8],
    name: &str,
    mesh: Option<&str>,
) -> facecal::Result<(BlendshapeRig, GltfSource)> {
    parse_gltf(
        Path::new(name),
        bytes,
        None,
        &GltfReadOptions {
            mesh: mesh.map(str::to_string),
        },
    )
}

fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
}

/// What the quantized face must decode to, in metres.
fn expected_quantized() -> (Vec<f64>, [Vec<f64>; 2]) {
    let q = quantized_grid();
    let pos: Vec<f64> = q
        .chunks_exact(4)
        .flat_map(|c| {
            [
                0.001 * c[0] as f64 + 0.01,
                0.001 * c[1] as f64 + 0.02,
                0.001 * c[2] as f64 + 0.03,
            ]
        })
        .collect();
    let t = quantized_targets().map(|t| {
        t.chunks_exact(4)
            .flat_map(|c| [0, 1, 2].map(|k| 0.001 * (c[k] as f64 / 32767.0).max(-1.0)))
            .collect::<Vec<f64>>()
    });
    (pos, t)
}

#[test]
fn quantized_and_meshopt_morph_targets_decode_in_world_space() {
    let (pos, t) = expected_quantized();
    for meshopt in [false, true] {
        let bytes = quantized_face(meshopt);
        let (rig, src) =
            read(&bytes, "q.glb", None).unwrap_or_else(|e| panic!("meshopt {meshopt}: {e}"));
        assert_eq!(rig.control_names(), ["jawOpen", "mouthSmileLeft"]);
        assert!(close(rig.neutral(), &pos, 1e-8), "meshopt {meshopt}");
        for (k, tk) in t.iter().enumerate() {
            assert!(
                close(&rig.column_dense(k, rig.params()), tk, 1e-10),
                "meshopt {meshopt} target {k}"
            );
        }
        assert_eq!(rig.topology().unwrap().n_faces(), 8);
        assert!(
            src.ignored_extensions
                .contains(&"KHR_texture_basisu".to_string()),
            "{src:?}"
        );
        assert!(src
            .ignored_extensions
            .contains(&"KHR_materials_emissive_strength".to_string()));
        assert_eq!(src.node.as_deref(), Some("Head"));
    }
}

#[test]
fn import_converts_gltf_metres_to_cm_and_records_it() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("q.glb");
    std::fs::write(&p, quantized_face(true)).unwrap();
    let (rig, rep) = import_rig(&p, &ImportOptions::default()).unwrap();
    let (pos, _) = expected_quantized();
    let cm: Vec<f64> = pos.iter().map(|x| 100.0 * x).collect();
    assert!(close(rig.neutral(), &cm, 1e-6));
    assert_eq!(rep.units, "cm");
    assert_eq!(rep.scale, 100.0);
    // --units overrides the format's unit.
    let (rig_mm, rep) = import_rig(
        &p,
        &ImportOptions {
            units: Some("mm".into()),
            ..Default::default()
        },
    )
    .unwrap();
    assert!(close(
        rig_mm.neutral(),
        &pos.iter().map(|x| 0.1 * x).collect::<Vec<_>>(),
        1e-8
    ));
    assert_eq!(rep.scale, 0.1);
    // Through the binary: the rig records cm, where the lengths came from, what was ignored.
    let rig_path = dir.path().join("q.rig");
    let o = Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(["rig", "import"])
        .arg(&p)
        .arg("-o")
        .arg(&rig_path)
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(
        out.contains("KHR_texture_basisu") && out.contains("×100"),
        "{out}"
    );
    let o = Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(["rig", "info", "--json"])
        .arg(&rig_path)
        .output()
        .unwrap();
    let info: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(info["units"], "cm");
    // The grid spans 0.2 m in x and y, 0.04 m in z: 20 × 20 × 4 cm.
    let size: Vec<f64> = serde_json::from_value(info["size"].clone()).unwrap();
    assert!(close(&size, &[20.0, 20.0, 4.0], 1e-5), "{size:?}");
    assert_eq!(info["extra"]["import"]["scale"], 100.0);
    assert_eq!(info["extra"]["import"]["gltf"]["mesh"], "face");
    assert!(info["extra"]["import"]["gltf"]["ignored_extensions"]
        .as_array()
        .unwrap()
        .iter()
        .any(|e| e == "KHR_texture_basisu"));
}

/// A Ready Player Me–like avatar: `EyeLeft` first (its targets move all its vertices, more
/// than the head's), teeth, then the head; an eye is never the default.
fn avatar() -> Vec<u8> {
    let mut g = Glb::new();
    let mut meshes = Vec::new();
    // (name, vertices, moved vertices)
    for (name, nv, moved) in [
        ("EyeLeft", 10usize, 10usize),
        ("Wolf3D_Teeth", 5, 3),
        ("Wolf3D_Head", 8, 6),
        ("EyeRight", 10, 10),
    ] {
        let pos: Vec<f32> = (0..nv)
            .flat_map(|i| [i as f32 * 0.01, (i % 3) as f32 * 0.01, 0.0])
            .collect();
        let mut d = vec![0f32; 3 * nv];
        for v in 0..moved {
            d[3 * v + 2] = 0.001;
        }
        let pv = g.view(&f32_bytes(&pos), None);
        let dv = g.view(&f32_bytes(&d), None);
        let pa = g.accessor(pv, nv, C::F32, T::Vec3, false, Some(bounds3(&pos)));
        let da = g.accessor(dv, nv, C::F32, T::Vec3, false, Some(bounds3(&d)));
        let mut p = prim(pa, None, &[da]);
        p.mode = Valid(json::mesh::Mode::Points);
        let m = g.mesh(name, vec![p], &["eyeBlinkLeft"]);
        meshes.push(g.node(json::Node {
            mesh: Some(m),
            name: Some(format!("{name}_node")),
            ..Default::default()
        }));
    }
    g.root.push(json::Scene {
        extensions: None,
        extras: Default::default(),
        name: None,
        nodes: meshes,
    });
    let v = g.value();
    g.bytes(v)
}

#[test]
fn the_default_mesh_is_the_face_never_an_eye() {
    let bytes = avatar();
    let (rig, src) = read(&bytes, "avatar.glb", None).unwrap();
    assert_eq!(src.mesh, "Wolf3D_Head");
    assert_eq!(rig.n_vertices(), 8);
    assert_eq!(src.candidates.len(), 4);
    // --mesh picks by mesh or node name.
    let (rig, src) = read(&bytes, "avatar.glb", Some("EyeLeft")).unwrap();
    assert_eq!((src.mesh.as_str(), rig.n_vertices()), ("EyeLeft", 10));
    let (_, src) = read(&bytes, "avatar.glb", Some("Wolf3D_Teeth_node")).unwrap();
    assert_eq!(src.mesh, "Wolf3D_Teeth");
    let e = read(&bytes, "avatar.glb", Some("Nope"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("avatar.glb") && e.contains("Nope") && e.contains("Wolf3D_Head"),
        "{e}"
    );
}

/// A face in metres under a hierarchy (root: 90° about x and scale 0.5; child: a
/// translation), one mesh of three primitives: two with their own vertices, a third sharing
/// the first's POSITION accessor (as VRoid writes its face).
#[test]
fn multi_primitive_face_under_node_transforms() {
    let mut g = Glb::new();
    let pa: Vec<f32> = vec![0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.1, 0.0];
    let da: Vec<f32> = vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.02, 0.0];
    let pb: Vec<f32> = vec![0.0, 0.0, 0.1, 0.1, 0.0, 0.1, 0.0, 0.1, 0.1, 0.1, 0.1, 0.1];
    let db: Vec<f32> = vec![0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    let acc = |g: &mut Glb, x: &[f32], n: usize| {
        let v = g.view(&f32_bytes(x), None);
        let lo = [0, 1, 2].map(|k| {
            x.iter()
                .skip(k)
                .step_by(3)
                .fold(f64::INFINITY, |a, &b| a.min(b as f64))
        });
        let hi = [0, 1, 2].map(|k| {
            x.iter()
                .skip(k)
                .step_by(3)
                .fold(f64::NEG_INFINITY, |a, &b| a.max(b as f64))
        });
        g.accessor(v, n, C::F32, T::Vec3, false, Some((lo, hi)))
    };
    let (a_p, a_d) = (acc(&mut g, &pa, 3), acc(&mut g, &da, 3));
    let (b_p, b_d) = (acc(&mut g, &pb, 4), acc(&mut g, &db, 4));
    let ia = g.view(
        &[0u16, 1, 2, 0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<u8>>()[..6],
        None,
    );
    let ia = g.accessor(ia, 3, C::U16, T::Scalar, false, None);
    let ib = g.view(
        &[0u16, 1, 2, 1, 3, 2]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect::<Vec<u8>>(),
        None,
    );
    let ib = g.accessor(ib, 6, C::U16, T::Scalar, false, None);
    let mesh = g.mesh(
        "Face",
        vec![
            prim(a_p, Some(ia), &[a_d]),
            prim(b_p, Some(ib), &[b_d]),
            prim(a_p, Some(ia), &[a_d]),
        ],
        &["jawOpen"],
    );
    let child = g.node(json::Node {
        mesh: Some(mesh),
        name: Some("face_node".into()),
        translation: Some([1.0, 2.0, 3.0]),
        ..Default::default()
    });
    let s = std::f32::consts::FRAC_1_SQRT_2;
    let root = g.node(json::Node {
        children: Some(vec![child]),
        name: Some("Armature".into()),
        rotation: Some(json::scene::UnitQuaternion([s, 0.0, 0.0, s])),
        scale: Some([0.5; 3]),
        ..Default::default()
    });
    g.root.push(json::Scene {
        extensions: None,
        extras: Default::default(),
        name: None,
        nodes: vec![root],
    });
    let v = g.value();
    let bytes = g.bytes(v);
    let (rig, src) = read(&bytes, "face.glb", None).unwrap();
    // Shared vertices are not duplicated: 3 + 4.
    assert_eq!(rig.n_vertices(), 7);
    assert_eq!(
        src.primitives
            .iter()
            .map(|p| (p.first_vertex, p.vertices))
            .collect::<Vec<_>>(),
        [(0, 3), (3, 4), (0, 3)]
    );
    assert_eq!(rig.topology().unwrap().n_faces(), 1 + 2 + 1);
    // World: p ↦ 0.5 · Rx(90°) · (p + (1, 2, 3)); Rx(90°)(x, y, z) = (x, −z, y).
    let world = |p: [f64; 3]| [0.5 * p[0], -0.5 * p[2], 0.5 * p[1]];
    let n = rig.neutral();
    let all: Vec<f32> = pa.iter().chain(&pb).copied().collect();
    for v in 0..7 {
        let p = [0, 1, 2].map(|k| all[3 * v + k] as f64 + [1.0, 2.0, 3.0][k]);
        let w = world(p);
        assert!(
            close(&n[3 * v..3 * v + 3], &w, 1e-6),
            "vertex {v}: {:?} vs {w:?}",
            &n[3 * v..3 * v + 3]
        );
    }
    // Deltas rotate and scale, never translate.
    let d = rig.column_dense(0, rig.params());
    assert!(
        close(&d[6..9], &world([0.0, 0.02, 0.0]), 1e-7),
        "{:?}",
        &d[6..9]
    );
    assert!(
        close(&d[9..12], &world([0.01, 0.0, 0.0]), 1e-7),
        "{:?}",
        &d[9..12]
    );
    assert!(close(&d[0..6], &[0.0; 6], 0.0));
}

/// Required extensions: geometry ones facecal cannot decode are an error naming them;
/// appearance ones are not.
#[test]
fn unsupported_geometry_extensions_are_errors_naming_them() {
    let bytes = avatar();
    let json_len = u32::from_le_bytes(bytes[12..16].try_into().unwrap()) as usize;
    let mut v: serde_json::Value = serde_json::from_slice(&bytes[20..20 + json_len]).unwrap();
    let bin = bytes[20 + json_len + 8..].to_vec();
    v["extensionsUsed"] = serde_json::json!(["KHR_draco_mesh_compression"]);
    v["extensionsRequired"] = serde_json::json!(["KHR_draco_mesh_compression"]);
    let g = Glb {
        root: json::Root::default(),
        bin,
    };
    let e = read(&g.bytes(v.clone()), "draco.glb", None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("draco.glb") && e.contains("KHR_draco_mesh_compression"),
        "{e}"
    );
    // Used but not required: the fallback geometry is read, with a note.
    v["extensionsRequired"] = serde_json::json!([]);
    let (_, src) = read(&g.bytes(v.clone()), "draco.glb", None).unwrap();
    assert!(
        src.notes.iter().any(|n| n.contains("fallback")),
        "{:?}",
        src.notes
    );
    v["extensionsRequired"] = serde_json::json!(["EXT_texture_webp", "VRMC_vrm"]);
    v["extensionsUsed"] = serde_json::json!(["EXT_texture_webp", "VRMC_vrm"]);
    let (_, src) = read(&g.bytes(v), "webp.glb", None).unwrap();
    assert_eq!(src.ignored_extensions, ["EXT_texture_webp", "VRMC_vrm"]);
}

/// Corrupting the fixtures (every byte of the meshopt GLB changed in turn, every truncation)
/// gives a rig or an error naming the file, never a panic.
#[test]
fn corrupted_assets_are_errors_never_panics() {
    for bytes in [quantized_face(true), quantized_face(false), avatar()] {
        for k in 0..bytes.len() {
            for x in [0x00u8, 0xff, bytes[k] ^ 0x5a] {
                let mut b = bytes.clone();
                b[k] = x;
                if let Err(e) = read(&b, "bad.glb", None) {
                    assert!(e.to_string().contains("bad.glb"), "{e}");
                }
            }
        }
        for n in (0..bytes.len()).step_by(7) {
            assert!(read(&bytes[..n], "cut.glb", None).is_err());
        }
    }
}

fn facecal(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_facecal"))
        .args(args)
        .output()
        .unwrap()
}

/// `retarget --controls d/c.csv --rig d/RIG -o d/anim.glb`, the CSV written from `csv`.
fn retarget_csv(d: &Path, csv: &str, rig: &str) -> std::process::Output {
    let p = |f: &str| d.join(f).to_str().unwrap().to_string();
    std::fs::write(p("c.csv"), csv).unwrap();
    facecal(&[
        "retarget",
        "--controls",
        &p("c.csv"),
        "--rig",
        &p(rig),
        "-o",
        &p("anim.glb"),
    ])
}

fn glb_json(bytes: &[u8]) -> (serde_json::Value, Vec<u8>) {
    let n = u32::from_le_bytes(bytes[12..16].try_into().unwrap()) as usize;
    let v = serde_json::from_slice(&bytes[20..20 + n]).unwrap();
    let bin = bytes.get(20 + n + 8..).unwrap_or_default().to_vec();
    (v, bin)
}

/// `retarget` and `track --glb` onto a rig imported from glTF write the original asset (every
/// mesh, material, texture and node, the binary chunk's old bytes unchanged) plus one animation
/// of the original node's morph weights; an output that is the asset, or of another kind, is
/// refused before anything is written.
#[test]
fn animations_drop_into_the_original_asset() {
    let dir = tempfile::tempdir().unwrap();
    let p = |f: &str| dir.path().join(f).to_str().unwrap().to_string();
    let original = quantized_face(true);
    std::fs::write(p("q.glb"), &original).unwrap();
    let o = facecal(&["rig", "import", &p("q.glb"), "-o", &p("q.rig")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = retarget_csv(
        dir.path(),
        "frame,jawOpen,mouthSmileLeft\n0,0,0\n1,0.5,0.25\n2,1,0\n",
        "q.rig",
    );
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.contains("original asset"), "{out}");
    let (before, bin0) = glb_json(&original);
    let (after, bin1) = glb_json(&std::fs::read(p("anim.glb")).unwrap());
    for key in [
        "meshes",
        "materials",
        "textures",
        "images",
        "nodes",
        "scenes",
        "extensionsRequired",
    ] {
        assert_eq!(before[key], after[key], "{key}");
    }
    assert_eq!(&bin1[..bin0.len()], &bin0[..]);
    let anim = after["animations"]
        .as_array()
        .unwrap()
        .last()
        .unwrap()
        .clone();
    assert_eq!(
        anim["channels"][0]["target"],
        serde_json::json!({"node": 0, "path": "weights"})
    );
    let wa = &after["accessors"][anim["samplers"][0]["output"].as_u64().unwrap() as usize];
    let view = &after["bufferViews"][wa["bufferView"].as_u64().unwrap() as usize];
    let off = view["byteOffset"].as_u64().unwrap() as usize;
    let w: Vec<f32> = bin1[off..off + 24]
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    assert_eq!(w, [0.0, 0.0, 0.5, 0.25, 1.0, 0.0]);
    // The written asset imports again to the same rig.
    let (a, _) = read(&std::fs::read(p("anim.glb")).unwrap(), "anim.glb", None).unwrap();
    let (b, _) = read(&original, "q.glb", None).unwrap();
    assert_eq!(a.neutral(), b.neutral());
    // track --glb writes into it too.
    let o = facecal(&[
        "rig",
        "eval",
        &p("q.rig"),
        "--controls",
        &p("c.csv"),
        "-o",
        &p("f.npy"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = facecal(&[
        "track",
        "--rig",
        &p("q.rig"),
        "--frames",
        &p("f.npy"),
        "-o",
        &p("t.csv"),
        "--glb",
        &p("t.glb"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (t, _) = glb_json(&std::fs::read(p("t.glb")).unwrap());
    assert_eq!(t["materials"], before["materials"]);
    assert_eq!(t["animations"].as_array().unwrap().len(), 1);
    // Refused before writing: the asset itself, another kind of file.
    for (bad, needle) in [(p("q.glb"), "q.glb"), (p("anim.gltf"), ".glb")] {
        let o = facecal(&[
            "retarget",
            "--controls",
            &p("c.csv"),
            "--rig",
            &p("q.rig"),
            "-o",
            &bad,
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(needle), "{err}");
        let o = facecal(&[
            "track",
            "--rig",
            &p("q.rig"),
            "--frames",
            &p("f.npy"),
            "-o",
            &p("t2.csv"),
            "--glb",
            &bad,
        ]);
        assert!(!o.status.success());
        assert!(!dir.path().join("t2.csv").exists());
    }
    assert_eq!(std::fs::read(p("q.glb")).unwrap(), original);
    assert!(!dir.path().join("anim.gltf").exists());
    if let Ok(script) = std::env::var("FACECAL_GLTF_VALIDATOR") {
        // The avatar (no texture files to resolve) through the same path, validated.
        std::fs::write(p("avatar.glb"), avatar()).unwrap();
        let o = facecal(&["rig", "import", &p("avatar.glb"), "-o", &p("avatar.rig")]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        std::fs::write(p("b.csv"), "frame,eyeBlinkLeft\n0,0\n1,1\n").unwrap();
        let o = facecal(&[
            "retarget",
            "--controls",
            &p("b.csv"),
            "--rig",
            &p("avatar.rig"),
            "-o",
            &p("avatar_anim.glb"),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let v = Command::new("node")
            .arg(&script)
            .arg(p("avatar_anim.glb"))
            .output()
            .unwrap();
        assert!(
            v.status.success(),
            "{}{}",
            String::from_utf8_lossy(&v.stdout),
            String::from_utf8_lossy(&v.stderr)
        );
    }
}

/// Every number of the fixtures' JSON (indices, offsets, counts, strides, component types,
/// modes) replaced in turn by other values: a rig or an error naming the file, never a panic.
#[test]
fn forged_json_numbers_are_errors_never_panics() {
    fn paths(v: &serde_json::Value, at: String, out: &mut Vec<String>) {
        match v {
            serde_json::Value::Number(_) => out.push(at),
            serde_json::Value::Array(a) => {
                for (k, x) in a.iter().enumerate() {
                    paths(x, format!("{at}/{k}"), out);
                }
            }
            serde_json::Value::Object(o) => {
                for (k, x) in o {
                    paths(x, format!("{at}/{k}"), out);
                }
            }
            _ => {}
        }
    }
    for bytes in [quantized_face(true), quantized_face(false), avatar()] {
        let (v, bin) = glb_json(&bytes);
        let mut all = Vec::new();
        paths(&v, String::new(), &mut all);
        for p in &all {
            for x in [
                serde_json::json!(0),
                serde_json::json!(1),
                serde_json::json!(-1),
                serde_json::json!(3),
                serde_json::json!(5126),
                serde_json::json!(4_294_967_295u64),
                serde_json::json!(16_000_000),
                serde_json::json!(1e300),
            ] {
                let mut w = v.clone();
                *w.pointer_mut(p).unwrap() = x;
                let g = Glb {
                    root: json::Root::default(),
                    bin: bin.clone(),
                };
                if let Err(e) = read(&g.bytes(w), "forged.glb", None) {
                    assert!(e.to_string().contains("forged.glb"), "{p}: {e}");
                }
            }
        }
    }
}

/// A three-vertex face skinned to two joints of an armature (rotated 90° about x, scale 0.5),
/// its own node translated by (1, 2, 3) (which glTF ignores for a skinned mesh). Joint 1 sits
/// `lift` above joint 0; with `ibm` its inverse bind matrix takes that lift back (the bind
/// pose), without it the skin is posed. Vertex 0 follows joint 0, vertex 1 joint 1, vertex 2
/// both by halves.
fn skinned_face(lift: f32, ibm: bool) -> Vec<u8> {
    let mut g = Glb::new();
    let p: Vec<f32> = vec![0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.1, 0.0];
    let d: Vec<f32> = vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.02, 0.0];
    let pv = g.view(&f32_bytes(&p), None);
    let pa = g.accessor(pv, 3, C::F32, T::Vec3, false, Some(bounds3(&p)));
    let dv = g.view(&f32_bytes(&d), None);
    let da = g.accessor(dv, 3, C::F32, T::Vec3, false, Some(bounds3(&d)));
    let jv = g.view(&[0u8, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0], None);
    let ja = g.accessor(jv, 3, C::U8, T::Vec4, false, None);
    let w: Vec<f32> = vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.5, 0.5, 0.0, 0.0];
    let wv = g.view(&f32_bytes(&w), None);
    let wa = g.accessor(wv, 3, C::F32, T::Vec4, false, None);
    #[rustfmt::skip]
    let m: Vec<f32> = [
        1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, -lift, 0.0, 1.0,
    ]
    .to_vec();
    let mv = g.view(&f32_bytes(&m), None);
    let ma = g.accessor(mv, 2, C::F32, T::Mat4, false, None);
    let mesh = g.mesh("Head", vec![prim(pa, None, &[da])], &["jawOpen"]);
    let face = g.node(json::Node {
        mesh: Some(mesh),
        name: Some("Head".into()),
        translation: Some([1.0, 2.0, 3.0]),
        ..Default::default()
    });
    let j0 = g.node(json::Node {
        name: Some("root_joint".into()),
        ..Default::default()
    });
    let j1 = g.node(json::Node {
        name: Some("jaw_joint".into()),
        translation: Some([0.0, lift, 0.0]),
        ..Default::default()
    });
    let s = std::f32::consts::FRAC_1_SQRT_2;
    let arm = g.node(json::Node {
        children: Some(vec![j0, j1]),
        name: Some("Armature".into()),
        rotation: Some(json::scene::UnitQuaternion([s, 0.0, 0.0, s])),
        scale: Some([0.5; 3]),
        ..Default::default()
    });
    g.root.push(json::Scene {
        extensions: None,
        extras: Default::default(),
        name: None,
        nodes: vec![face, arm],
    });
    let mut v = g.value();
    let (face, j0, j1) = (face.value(), j0.value(), j1.value());
    v["nodes"][face]["skin"] = 0.into();
    let attrs = &mut v["meshes"][0]["primitives"][0]["attributes"];
    attrs["JOINTS_0"] = ja.value().into();
    attrs["WEIGHTS_0"] = wa.value().into();
    v["skins"] = serde_json::json!([{ "joints": [j0, j1] }]);
    if ibm {
        v["skins"][0]["inverseBindMatrices"] = ma.value().into();
    }
    g.bytes(v)
}

/// A skinned face is placed by its joints, never by its own node's transform: at the bind
/// pose by the joints' common matrix, in a posed file vertex by vertex.
#[test]
fn skinned_faces_are_placed_by_their_joints() {
    // Armature: p ↦ 0.5 · Rx(90°) p; Rx(90°)(x, y, z) = (x, −z, y).
    let arm = |p: [f64; 3]| [0.5 * p[0], -0.5 * p[2], 0.5 * p[1]];
    let p = [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]];
    let lift = 0.2f64;
    for (ibm, shift) in [(true, [0.0, 0.0, 0.0]), (false, [0.0, lift, 0.5 * lift])] {
        let (rig, src) = read(&skinned_face(lift as f32, ibm), "head.glb", None).unwrap();
        let n = rig.neutral();
        for v in 0..3 {
            let want = arm([p[v][0], p[v][1] + shift[v], p[v][2]]);
            assert!(
                close(&n[3 * v..3 * v + 3], &want, 1e-6),
                "bind pose {ibm}, vertex {v}: {:?} vs {want:?}",
                &n[3 * v..3 * v + 3]
            );
        }
        let d = rig.column_dense(0, rig.params());
        assert!(close(&d[6..9], &arm([0.0, 0.02, 0.0]), 1e-7), "{d:?}");
        let said = if ibm { "bind pose" } else { "posed" };
        assert!(
            src.notes.iter().any(|m| m.contains(said)),
            "{:?}",
            src.notes
        );
    }
    // A joint slot past the skin's joints is an error naming it, not a panic.
    let bytes = skinned_face(0.2, true);
    let (mut v, bin) = glb_json(&bytes);
    v["skins"][0]["joints"] = serde_json::json!([v["skins"][0]["joints"][0]]);
    let mut g = Glb::new();
    g.bin = bin;
    let e = read(&g.bytes(v), "head.glb", None).unwrap_err().to_string();
    assert!(e.contains("skins[0]") && e.contains("joint 1"), "{e}");
}

/// The Blender to check exports with: `FACECAL_BLENDER`, else `blender` on the PATH; None when
/// neither runs (the check then skips visibly, unless `FACECAL_REQUIRE_BLENDER` is set).
fn blender() -> Option<String> {
    let bin = std::env::var("FACECAL_BLENDER").unwrap_or_else(|_| "blender".into());
    let ok = Command::new(&bin)
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok && std::env::var_os("FACECAL_REQUIRE_BLENDER").is_some() {
        panic!("FACECAL_REQUIRE_BLENDER is set but `{bin} --version` does not run");
    }
    ok.then_some(bin)
}

/// [`blender`], or None after saying the check is skipped.
fn blender_or_skip() -> Option<String> {
    let bin = blender();
    if bin.is_none() {
        use std::io::Write;
        let _ = writeln!(
            std::io::stderr(),
            "SKIPPED: Blender not found (set FACECAL_BLENDER or put `blender` on the PATH)"
        );
    }
    bin
}

/// The objects Blender imports from the glTF file `path` (`scripts/blender-check-glb.py`:
/// name, type, vertices, shape keys, normals, size, animation).
fn blender_objects(bin: &str, path: &str) -> Vec<serde_json::Value> {
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/blender-check-glb.py");
    let b = Command::new(bin)
        .args(["-b", "--factory-startup", "--python", script, "--", path])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&b.stdout);
    let line = text
        .lines()
        .find_map(|l| l.strip_prefix("FACECAL_BLENDER "))
        .unwrap_or_else(|| {
            panic!(
                "{path}: Blender printed no result:\n{text}{}",
                String::from_utf8_lossy(&b.stderr)
            )
        });
    let v: serde_json::Value = serde_json::from_str(line).unwrap();
    v["objects"].as_array().unwrap().clone()
}

/// `retarget` onto rigs imported from an eye-first avatar and from a skinned face writes
/// assets that Blender opens with every object of the original (meshes by their node names,
/// the armature) and the face's shape keys animated.
#[test]
#[cfg_attr(
    facecal_no_blender,
    ignore = "needs Blender (FACECAL_BLENDER or `blender` on the PATH)"
)]
fn retargeted_assets_open_in_blender_with_their_shape_keys_animated() {
    let Some(bin) = blender_or_skip() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let p = |f: &str| dir.path().join(f).to_str().unwrap().to_string();
    // (name, asset, control, face node, other objects)
    type Case<'a> = (&'a str, Vec<u8>, &'a str, &'a str, &'a [&'a str]);
    let cases: [Case; 2] = [
        (
            "avatar",
            avatar(),
            "eyeBlinkLeft",
            "Wolf3D_Head_node",
            &["EyeLeft_node", "Wolf3D_Teeth_node", "EyeRight_node"],
        ),
        (
            "head",
            skinned_face(0.2, true),
            "jawOpen",
            "Head",
            &["Armature"],
        ),
    ];
    for (name, bytes, control, face, others) in cases {
        std::fs::write(p(&format!("{name}.glb")), bytes).unwrap();
        let rig = p(&format!("{name}.rig"));
        let o = facecal(&["rig", "import", &p(&format!("{name}.glb")), "-o", &rig]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let csv = p(&format!("{name}.csv"));
        std::fs::write(&csv, format!("frame,{control}\n0,0\n1,1\n2,0.5\n3,0\n")).unwrap();
        let out = p(&format!("{name}_anim.glb"));
        let o = facecal(&["retarget", "--controls", &csv, "--rig", &rig, "-o", &out]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let objects = blender_objects(&bin, &out);
        let by_name = |n: &str| objects.iter().find(|o| o["name"] == n);
        for n in others {
            assert!(by_name(n).is_some(), "{name}: no object {n} in {objects:?}");
        }
        // Blender names a skinned mesh's object `Head.001` when its node `Head` stays an empty.
        let f = objects
            .iter()
            .find(|o| {
                let n = o["name"].as_str().unwrap_or("");
                o["type"] == "MESH" && (n == face || n.starts_with(&format!("{face}.")))
            })
            .unwrap_or_else(|| panic!("{name}: no mesh object {face} in {objects:?}"));
        assert_eq!(f["shape_keys"], 1, "{name}: {f}");
        assert!(f["action"].is_string(), "{name}: {f}");
        let range = f["value_range"].as_f64().unwrap();
        assert!(
            (range - 1.0).abs() < 1e-6,
            "{name}: keyed values span {range}: {f}"
        );
        assert!(f["evaluated_range"].as_f64().unwrap() > 0.1, "{name}: {f}");
    }
}

/// A standalone export (`rig export`) opens in Blender at its size in metres (glTF's unit; the
/// node scales the rig's cm) and smooth-shaded: the file carries vertex normals, which the
/// importer takes as the mesh's custom normals.
#[test]
#[cfg_attr(
    facecal_no_blender,
    ignore = "needs Blender (FACECAL_BLENDER or `blender` on the PATH)"
)]
fn exports_open_in_blender_in_metres_with_their_normals() {
    let Some(bin) = blender_or_skip() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let p = |f: &str| dir.path().join(f).to_str().unwrap().to_string();
    let o = facecal(&["rig", "demo", "-o", &p("demo.rig")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = facecal(&["rig", "export", &p("demo.rig"), "-o", &p("demo.glb")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let objects = blender_objects(&bin, &p("demo.glb"));
    let mesh = objects
        .iter()
        .find(|o| o["type"] == "MESH")
        .unwrap_or_else(|| panic!("no mesh in {objects:?}"))
        .clone();
    assert_eq!(mesh["custom_normals"], true, "{mesh}");
    assert_eq!(mesh["smooth"], true, "{mesh}");
    assert_eq!(mesh["shape_keys"], 41, "{mesh}");
    // The demo face is 16 cm tall: 0.16 in Blender's metres, not 16.
    let size = mesh["size"].as_f64().unwrap();
    assert!((size - 0.16).abs() < 0.01, "{mesh}");
}

/// The demo face as an artist ships it: Apple's ARKit names (`browDownLeft`, `jawOpen`, …),
/// metres, its one mesh under a node rotated 90° about x and scaled by 0.01 (the positions are
/// stored in the node's frame, so the world-space face is the demo rig ×0.01), and two eye
/// meshes first, each with targets that move every one of its vertices.
fn artist_demo_face() -> Vec<u8> {
    let rig = facecal::rig::demo::demo_rig();
    let rest = rig.rest(rig.params());
    let n = rig.n_controls();
    // R_x(90°) maps (x, y, z) to (x, −z, y); the node frame holds R⁻¹p = (x, z, −y).
    let local = |p: &[f64]| -> Vec<f32> {
        p.chunks(3)
            .flat_map(|q| [q[0] as f32, q[2] as f32, -q[1] as f32])
            .collect()
    };
    let mut g = Glb::new();
    let mut nodes = Vec::new();
    for eye in ["EyeLeft", "EyeRight"] {
        let nv = 300;
        let pos: Vec<f32> = (0..nv)
            .flat_map(|i| {
                let a = i as f32 * 0.1;
                [a.cos(), a.sin(), (i as f32 * 0.01).sin()]
            })
            .collect();
        let d: Vec<f32> = pos.iter().map(|x| 0.05 * x).collect();
        let pv = g.view(&f32_bytes(&pos), None);
        let dv = g.view(&f32_bytes(&d), None);
        let pa = g.accessor(pv, nv, C::F32, T::Vec3, false, Some(bounds3(&pos)));
        let da = g.accessor(dv, nv, C::F32, T::Vec3, false, Some(bounds3(&d)));
        let mut p = prim(pa, None, &[da, da]);
        p.mode = Valid(json::mesh::Mode::Points);
        let m = g.mesh(eye, vec![p], &["eyeBlinkLeft", "eyeLookUpLeft"]);
        nodes.push(g.node(json::Node {
            mesh: Some(m),
            name: Some(eye.into()),
            ..Default::default()
        }));
    }
    let pos = local(&rest);
    let tris: Vec<u32> = rig
        .topology()
        .unwrap()
        .faces
        .iter()
        .flat_map(|f| (1..f.len() - 1).flat_map(move |k| [f[0], f[k], f[k + 1]]))
        .collect();
    let nv = pos.len() / 3;
    let pv = g.view(&f32_bytes(&pos), None);
    let pa = g.accessor(pv, nv, C::F32, T::Vec3, false, Some(bounds3(&pos)));
    let iv = g.view(
        &tris
            .iter()
            .flat_map(|i| i.to_le_bytes())
            .collect::<Vec<_>>(),
        None,
    );
    let ia = g.accessor(iv, tris.len(), C::U32, T::Scalar, false, None);
    let mut targets = Vec::new();
    let mut names = Vec::new();
    for j in 0..n {
        let mut e = vec![0.0; n];
        e[j] = 1.0;
        let v = rig.eval(&e, rig.params());
        let d: Vec<f64> = v.iter().zip(&rest).map(|(a, b)| a - b).collect();
        let d = local(&d);
        let dv = g.view(&f32_bytes(&d), None);
        targets.push(g.accessor(dv, nv, C::F32, T::Vec3, false, Some(bounds3(&d))));
        let name = &rig.control_names()[j];
        names.push(facecal::arkit::key(name).map_or(name.clone(), facecal::arkit::apple_name));
    }
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    let m = g.mesh("Face", vec![prim(pa, Some(ia), &targets)], &names);
    let h = std::f32::consts::FRAC_1_SQRT_2;
    nodes.push(g.node(json::Node {
        mesh: Some(m),
        name: Some("Head".into()),
        rotation: Some(json::scene::UnitQuaternion([h, 0.0, 0.0, h])),
        scale: Some([0.01; 3]),
        ..Default::default()
    }));
    g.root.push(json::Scene {
        extensions: None,
        extras: Default::default(),
        name: None,
        nodes,
    });
    let v = g.value();
    g.bytes(v)
}

/// Issue 17's goal on an asset as artists ship it (`artist_demo_face`): the import finds the
/// face (not an eye), in cm and upright, with every target under Apple's names; `demo --rig`
/// on it resolves the `arkit` set through those names and its calibrated rig beats the fitted
/// rig on both takes; `retarget` onto it writes the original asset with one more animation,
/// on the Head node.
#[test]
fn demo_on_an_artist_asset_calibrates_better_than_the_fitted_rig() {
    let dir = tempfile::tempdir().unwrap();
    let p = |f: &str| dir.path().join(f).to_str().unwrap().to_string();
    let original = artist_demo_face();
    std::fs::write(p("face.glb"), &original).unwrap();
    let o = facecal(&["rig", "import", &p("face.glb"), "-o", &p("face.rig")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let f = facecal::io::RigFile::load(Path::new(&p("face.rig"))).unwrap();
    let demo = facecal::rig::demo::demo_rig();
    let rig = f.rig.as_rig();
    assert_eq!(rig.n_controls(), demo.n_controls());
    assert_eq!(rig.n_outputs(), demo.n_outputs(), "the face, not an eye");
    assert!(rig.control_names().iter().any(|c| c == "browDownLeft"));
    // Upright, in cm: the demo rig's rest up to the f32 storage of the asset.
    let (a, b) = (rig.rest(rig.params()), demo.rest(demo.params()));
    let worst = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max);
    assert!(
        worst < 1e-4,
        "imported rest off the demo rig's by {worst} cm"
    );
    let o = facecal(&[
        "demo",
        "--rig",
        &p("face.rig"),
        "--iterations",
        "3",
        "-o",
        &p("out"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(p("out/demo.json")).unwrap()).unwrap();
    for take in ["rom", "speech"] {
        let (cal, fit) = (
            common::demo_mae(&j, "calibrated", take),
            common::demo_mae(&j, "fitted", take),
        );
        eprintln!("{take}: calibrated {cal:.4}, fitted {fit:.4}");
        assert!(cal < fit, "{take}: calibrated {cal} ≥ fitted {fit}");
    }
    // Controls in ICT's spellings retarget onto the asset itself (its Apple names mapped).
    let o = retarget_csv(
        dir.path(),
        "frame,jawOpen,mouthSmile_L\n0,0,0\n1,0.5,0.25\n",
        "face.rig",
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (before, _) = glb_json(&original);
    let (after, _) = glb_json(&std::fs::read(p("anim.glb")).unwrap());
    for key in ["meshes", "nodes", "scenes"] {
        assert_eq!(before[key], after[key], "{key}");
    }
    let anim = &after["animations"][0];
    assert_eq!(anim["channels"][0]["target"]["node"], 2, "the Head node");
}
