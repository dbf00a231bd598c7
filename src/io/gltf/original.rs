//! Exports that drop into the original scene: an animation of a rig imported from glTF is
//! written into a copy of the *original* asset — every mesh, material, texture, skin, node and
//! existing animation kept byte for byte — with one more animation whose channel drives the
//! morph weights of the original node that instances the imported mesh.
//!
//! The rig file records where it came from (`extra.import.gltf`: mesh and node indices;
//! `provenance.source`: the file). The rig's controls are matched to the mesh's morph targets
//! by name (targets the import left out with `--exclude` get weight 0). The new data goes at
//! the end of the GLB's binary chunk (buffer 0), or into a new embedded buffer when the asset
//! has none; existing buffer views are never moved, so compressed (meshopt) or quantized data
//! stays valid.

use super::read::split_glb_bytes;
use super::{GltfAnimation, Interpolation};
use crate::error::{Error, Result};
use crate::io::atomic_write;
use crate::io::rigfile::RigMeta;
use serde_json::{json, Value};
use std::io::Write;
use std::path::{Path, PathBuf};

/// The original asset of a rig imported from glTF.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct OriginalAsset {
    /// The `.glb` / `.gltf` file the rig was imported from.
    pub path: PathBuf,
    /// Index of the imported mesh in `meshes`.
    pub mesh_index: usize,
    /// Index of the node whose morph weights the animation drives.
    pub node_index: usize,
}

impl OriginalAsset {
    /// The original asset recorded by `rig import` in a rig file's metadata, when the rig came
    /// from a glTF mesh that a node instances. (Whether the file is still there is checked by
    /// [`write_into_original`].)
    pub fn from_meta(meta: &RigMeta) -> Option<Self> {
        let g = meta.extra.get("import")?.get("gltf")?;
        let path = match g.get("asset").and_then(Value::as_str) {
            Some(p) => PathBuf::from(p),
            None => PathBuf::from(meta.provenance.source.as_ref()?),
        };
        Some(OriginalAsset {
            path,
            mesh_index: g.get("mesh_index")?.as_u64()? as usize,
            node_index: g.get("node_index")?.as_u64()? as usize,
        })
    }
}

/// Checks, before anything is written, that `out` can take the animation of a rig whose
/// original asset is `asset`: not the asset itself (nor inside it), and of the asset's kind
/// (`.glb` / `.gltf`). A no-op when the asset is not there (the rig's own mesh is written).
pub fn check_output(asset: &OriginalAsset, out: &Path) -> Result<()> {
    if !asset.path.is_file() {
        return Ok(());
    }
    crate::io::OutputPlan::new()
        .input("the rig's original glTF asset", &asset.path)
        .output("the animation", out)
        .check()?;
    let is_glb = crate::files::read(&asset.path)?.starts_with(b"glTF");
    check_kind(&asset.path, is_glb, out)
}

/// `out` has the extension of the original asset `src` (`.glb` when `is_glb`).
fn check_kind(src: &Path, is_glb: bool, out: &Path) -> Result<()> {
    let want = if is_glb { "glb" } else { "gltf" };
    if crate::io::extension(out) != want {
        return Err(Error::invalid(format!(
            "{}: the rig's original asset {} is a .{want}; write the animation into a .{want} (or export the rig alone with `rig export`)",
            out.display(),
            src.display()
        )));
    }
    Ok(())
}

/// Writes `out`: the original asset with `anim` (frames × `control_names`) added as an
/// animation of the original node's morph weights. `out` must have the original's extension
/// (`.glb` stays GLB; a `.gltf` original must embed its buffers).
pub fn write_into_original(
    asset: &OriginalAsset,
    control_names: &[String],
    anim: &GltfAnimation,
    out: &Path,
) -> Result<()> {
    let src = &asset.path;
    let perr = |m: String| Error::parse(src, None, m);
    let bytes = crate::files::read(src)?;
    let (json_bytes, bin) = split_glb_bytes(src, &bytes)?;
    let is_glb = bytes.starts_with(b"glTF");
    check_kind(src, is_glb, out)?;
    let mut root: Value = crate::files::json(json_bytes)
        .map_err(|e| perr(format!("not a valid glTF 2.0 file: {e}")))?;
    let route = target_route(asset, &root, control_names)?;
    anim.check(control_names.len())?;
    // The new binary data: times, then weights (frames × targets, in target order).
    let times = anim.times();
    let weights: Vec<f32> = anim
        .frames
        .iter()
        .flat_map(|f| route.iter().map(move |r| r.map_or(0.0, |j| f[j] as f32)))
        .collect();
    let mut data: Vec<u8> = times.iter().flat_map(|t| t.to_le_bytes()).collect();
    let weights_at = data.len();
    data.extend(weights.iter().flat_map(|w| w.to_le_bytes()));
    // Where it goes: the end of the GLB chunk (buffer 0 without a uri), else a new buffer.
    let buffers = root
        .get("buffers")
        .and_then(Value::as_array)
        .cloned()
        .unwrap_or_default();
    let glb_buffer = is_glb && buffers.first().is_some_and(|b| b.get("uri").is_none());
    let mut new_bin = bin.map(<[u8]>::to_vec).unwrap_or_default();
    let (buffer, base) = if glb_buffer {
        // Buffer 0's declared length may be shorter than the padded chunk.
        let declared = buffers[0]
            .get("byteLength")
            .and_then(Value::as_u64)
            .unwrap_or(0) as usize;
        new_bin.truncate(declared.min(new_bin.len()));
        while new_bin.len() % 4 != 0 {
            new_bin.push(0);
        }
        let base = new_bin.len();
        new_bin.extend_from_slice(&data);
        root["buffers"][0]["byteLength"] = new_bin.len().into();
        (0, base)
    } else {
        let uri = format!(
            "data:application/octet-stream;base64,{}",
            super::base64(&data)
        );
        let b = push(
            src,
            &mut root,
            "buffers",
            json!({ "byteLength": data.len(), "uri": uri }),
        )?;
        (b, 0)
    };
    let tv = push(
        src,
        &mut root,
        "bufferViews",
        json!({ "buffer": buffer, "byteOffset": base, "byteLength": weights_at }),
    )?;
    let wv = push(
        src,
        &mut root,
        "bufferViews",
        json!({ "buffer": buffer, "byteOffset": base + weights_at, "byteLength": data.len() - weights_at }),
    )?;
    let last = *times.last().unwrap_or(&0.0);
    let ta = push(
        src,
        &mut root,
        "accessors",
        json!({ "bufferView": tv, "componentType": 5126, "count": times.len(), "type": "SCALAR",
                "min": [0.0], "max": [last] }),
    )?;
    let wa = push(
        src,
        &mut root,
        "accessors",
        json!({ "bufferView": wv, "componentType": 5126, "count": weights.len(), "type": "SCALAR" }),
    )?;
    push(
        src,
        &mut root,
        "animations",
        json!({
            "name": "facecal",
            "channels": [{ "sampler": 0, "target": { "node": asset.node_index, "path": "weights" } }],
            "samplers": [{ "input": ta, "output": wa, "interpolation": match anim.interpolation {
                Interpolation::Linear => "LINEAR",
                Interpolation::Step => "STEP",
            } }],
        }),
    )?;
    let bytes = file_bytes(src, &root, &buffers, is_glb, new_bin)?;
    atomic_write(out, |w| w.write_all(&bytes).map_err(|e| Error::io(out, e)))
}

/// For each morph target of the asset's mesh (named by its `targetNames`), the rig control
/// that drives it; an error when the node no longer instances the mesh or no name matches.
fn target_route(
    asset: &OriginalAsset,
    root: &Value,
    control_names: &[String],
) -> Result<Vec<Option<usize>>> {
    let perr = |m: String| Error::parse(&asset.path, None, m);
    let mesh = root
        .get("meshes")
        .and_then(|m| m.get(asset.mesh_index))
        .ok_or_else(|| perr(format!("has no mesh {} (the rig's mesh)", asset.mesh_index)))?;
    if root
        .get("nodes")
        .and_then(|n| n.get(asset.node_index))
        .and_then(|n| n.get("mesh"))
        .and_then(Value::as_u64)
        != Some(asset.mesh_index as u64)
    {
        return Err(perr(format!(
            "node {} does not instance mesh {} any more: the asset changed since the import",
            asset.node_index, asset.mesh_index
        )));
    }
    let n_targets = mesh
        .pointer("/primitives/0/targets")
        .and_then(Value::as_array)
        .map_or(0, Vec::len);
    let names: Vec<String> = mesh
        .pointer("/extras/targetNames")
        .or_else(|| mesh.pointer("/primitives/0/extras/targetNames"))
        .and_then(Value::as_array)
        .filter(|a| a.len() == n_targets)
        .map(|a| {
            a.iter()
                .map(|v| v.as_str().unwrap_or_default().to_string())
                .collect()
        })
        .unwrap_or_else(|| (0..n_targets).map(|k| format!("target_{k}")).collect());
    let route: Vec<Option<usize>> = names
        .iter()
        .map(|n| control_names.iter().position(|c| c == n))
        .collect();
    if route.iter().all(Option::is_none) {
        return Err(perr(format!(
            "mesh {}'s morph targets ({}) name none of the rig's controls",
            asset.mesh_index,
            names.join(", ")
        )));
    }
    Ok(route)
}

/// Appends `v` to the top-level array `key` of `root` (created when missing); its index.
fn push(src: &Path, root: &mut Value, key: &str, v: Value) -> Result<usize> {
    let perr = |m: String| Error::parse(src, None, m);
    let list = root
        .as_object_mut()
        .ok_or_else(|| perr("the JSON is not an object".into()))?
        .entry(key)
        .or_insert_with(|| json!([]));
    let arr = list
        .as_array_mut()
        .ok_or_else(|| perr(format!("`{key}` is not an array")))?;
    arr.push(v);
    Ok(arr.len() - 1)
}

/// The written file: a GLB with the new binary chunk, or the `.gltf` JSON (whose buffers must
/// all be embedded).
fn file_bytes(
    src: &Path,
    root: &Value,
    buffers: &[Value],
    is_glb: bool,
    mut new_bin: Vec<u8>,
) -> Result<Vec<u8>> {
    let js = serde_json::to_vec(root).map_err(|e| Error::invalid(format!("glTF JSON: {e}")))?;
    if is_glb {
        while new_bin.len() % 4 != 0 {
            new_bin.push(0);
        }
        let with_bin = !new_bin.is_empty();
        return Ok(super::glb(js, with_bin.then_some(&new_bin[..])));
    }
    if let Some(u) = buffers
        .iter()
        .filter_map(|b| b.get("uri").and_then(Value::as_str))
        .find(|u| !u.starts_with("data:"))
    {
        return Err(Error::parse(
            src,
            None,
            format!(
                "a buffer lives in the external file `{u}`: write into a .gltf only from an asset whose buffers are embedded (or convert it to .glb)"
            ),
        ));
    }
    Ok(js)
}
