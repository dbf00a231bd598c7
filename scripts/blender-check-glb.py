# Opens a glTF file in Blender as a user would (File > Import > glTF 2.0) and prints, on one
# line starting with FACECAL_BLENDER, what came in: every object (name, type, vertices, shape
# keys, whether its normals came from the file and its faces are smooth) and, for meshes with shape keys, their action and how far the key values move over
# the action's frames.
#
# Usage: blender -b --factory-startup --python scripts/blender-check-glb.py -- FILE.glb
import json
import sys

import numpy as np

# Debian's Blender 3.4 glTF importer still uses np.bool, gone from recent NumPy.
if not hasattr(np, "bool"):
    np.bool = bool

import bpy

path = sys.argv[sys.argv.index("--") + 1]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=path)
scene = bpy.context.scene
objects = []
for ob in bpy.data.objects:
    entry = {"name": ob.name, "type": ob.type}
    if ob.type == "MESH":
        entry["vertices"] = len(ob.data.vertices)
        keys = ob.data.shape_keys
        entry["shape_keys"] = 0 if keys is None else len(keys.key_blocks) - 1
        # Normals from the file (smooth shading) or none (Blender shades it flat).
        entry["custom_normals"] = bool(ob.data.has_custom_normals)
        # The largest side of the object's bounding box in the scene (metres).
        entry["size"] = float(max(ob.dimensions))
        entry["smooth"] = bool(len(ob.data.polygons) > 0 and all(p.use_smooth for p in ob.data.polygons))
        action = keys.animation_data.action if keys and keys.animation_data else None
        entry["action"] = action.name if action else None
        entry["value_range"] = 0.0
        if action:
            # The keyed values of the shape keys, as Blender imported them (the frames the
            # scene shows depend on its frame rate, the keys do not).
            values = [
                kp.co[1]
                for fc in action.fcurves
                if fc.data_path.startswith("key_blocks")
                for kp in fc.keyframe_points
            ]
            if values:
                entry["value_range"] = float(max(values) - min(values))
            # And the mesh moves: the evaluated shape-key values differ across the action.
            first, last = action.frame_range
            seen = []
            for k in range(9):
                scene.frame_set(int(first), subframe=0.0)
                t = first + (last - first) * k / 8
                scene.frame_set(int(t), subframe=t - int(t))
                seen.append(sum(kb.value for kb in keys.key_blocks[1:]))
            entry["evaluated_range"] = float(np.max(seen) - np.min(seen))
    objects.append(entry)
print("FACECAL_BLENDER " + json.dumps({"objects": objects}))
