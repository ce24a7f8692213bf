"""Run inside Blender: import one glTF file and dump what Blender made of it as JSON.

``blender --background --factory-startup --python probe.py -- IN.glb OUT.json``
"""

import json
import sys

import bpy
import numpy

# Debian bookworm's Blender 3.4 glTF importer still uses numpy's removed ``np.bool`` alias
# (set_poly_smoothing); give it back so the importer runs with Debian's numpy 1.24.
if "bool" not in numpy.__dict__:
    numpy.bool = bool

path, out = sys.argv[sys.argv.index("--") + 1:]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=path)
doc = {"fps": bpy.context.scene.render.fps, "objects": [], "actions": []}
for o in bpy.data.objects:
    d = {"name": o.name, "type": o.type, "parent": o.parent.name if o.parent else None}
    if o.type == "ARMATURE":
        d["bones"] = [b.name for b in o.data.bones]
        d["bone_parents"] = [b.parent.name if b.parent else None for b in o.data.bones]
    if o.type == "MESH":
        d["groups"] = [g.name for g in o.vertex_groups]
        d["co"] = [list(v.co) for v in o.data.vertices]
        d["weights"] = [{o.vertex_groups[g.group].name: g.weight for g in v.groups}
                        for v in o.data.vertices]
        d["modifiers"] = [[m.type, m.object.name if getattr(m, "object", None) else None]
                          for m in o.modifiers]
    doc["objects"].append(d)
for a in bpy.data.actions:
    doc["actions"].append({"name": a.name, "range": list(a.frame_range),
                           "fcurves": [[f.data_path, f.array_index, len(f.keyframe_points)]
                                       for f in a.fcurves]})
with open(out, "w") as fh:
    json.dump(doc, fh)
