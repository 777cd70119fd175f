"""The Blender side of tests/test_blender.py: import a rigged GLB in headless Blender, report what
Blender made of it, pose every bone, and export it back to GLB.

Run as ``blender -b --factory-startup --python tests/blender_roundtrip.py -- IN.glb OUT.glb
RESULT.json``.  This runs inside Blender's own Python, which has bpy and numpy but not jaxskel or
jax, so it imports neither: it only measures and writes its findings as JSON, and the pytest side
compares them with the skeleton jaxskel wrote (why the checks live there: one place that knows
what the GLB should contain).

Findings (RESULT.json):
  armatures: names of the armature objects (the GLB has one skin, so one is expected);
  bones: [{name, parent}] of that armature, parent None at the root;
  meshes: [{name, vertices, modifier_armatures, groups, weighted_groups, rest_max}] per mesh
    object: the armatures its Armature modifiers point at, its vertex group names, the groups
    some vertex has a positive weight in, and the largest distance between the undeformed mesh
    and the mesh evaluated in the rest pose (0 when the imported bind pose is the rest pose);
  size: the bounding-box diagonal of all meshes (world space), the scale of every tolerance;
  poses: [{bone, heavy, moved_median, still, still_max}] per bone: rotated 40 degrees about its
    own x axis (perpendicular to the bone), `heavy` vertices weighted > 0.5 to it, the median
    displacement of those, `still` vertices with no weight in the bone or any descendant, and the
    largest displacement among those;
  exported: the path Blender's glTF exporter wrote.
"""

import json
import math
import sys

import numpy

# Debian's Blender 3.4 glTF add-on still uses numpy.bool, which numpy 1.24 removed: restore it
# before the add-on is imported (a packaging issue, harmless where numpy still has it).
if not hasattr(numpy, "bool"):
  numpy.bool = bool

import bpy  # noqa: E402
from mathutils import Quaternion  # noqa: E402

ANGLE = math.radians(40.0)


def world_coords(obj, depsgraph) -> numpy.ndarray:
  """Vertex positions of `obj` after its modifiers (the armature deformation), world space."""
  evaluated = obj.evaluated_get(depsgraph)
  mesh = evaluated.to_mesh()
  co = numpy.empty(len(mesh.vertices) * 3, numpy.float64)
  mesh.vertices.foreach_get("co", co)
  evaluated.to_mesh_clear()
  m = numpy.array(obj.matrix_world, numpy.float64)
  co = co.reshape(-1, 3)
  return co @ m[:3, :3].T + m[:3, 3]


def group_weights(obj) -> tuple[list[str], numpy.ndarray]:
  """The vertex groups of `obj` as names and a dense (V, G) weight array."""
  names = [g.name for g in obj.vertex_groups]
  w = numpy.zeros((len(obj.data.vertices), len(names)), numpy.float64)
  for v in obj.data.vertices:
    for g in v.groups:
      w[v.index, g.group] = g.weight
  return names, w


def evaluate(meshes) -> list[numpy.ndarray]:
  bpy.context.view_layer.update()
  depsgraph = bpy.context.evaluated_depsgraph_get()
  return [world_coords(obj, depsgraph) for obj in meshes]


def main(argv: list[str]) -> None:
  src, dst, result_path = argv
  bpy.ops.wm.read_factory_settings(use_empty=True)
  bpy.ops.import_scene.gltf(filepath=src)
  armatures = [o for o in bpy.data.objects if o.type == "ARMATURE"]
  meshes = [o for o in bpy.data.objects if o.type == "MESH"]
  result = {"armatures": [a.name for a in armatures], "bones": [], "meshes": [], "poses": []}
  if len(armatures) != 1 or not meshes:
    json.dump(result, open(result_path, "w"))
    return
  arm = armatures[0]
  bones = arm.data.bones
  result["bones"] = [{"name": b.name, "parent": b.parent.name if b.parent else None}
                     for b in bones]

  for pb in arm.pose.bones:
    pb.rotation_mode = "QUATERNION"
    pb.rotation_quaternion = Quaternion()
    pb.location = (0.0, 0.0, 0.0)
    pb.scale = (1.0, 1.0, 1.0)
  rest = evaluate(meshes)
  weights = []
  for obj, r in zip(meshes, rest):
    names, w = group_weights(obj)
    weights.append((names, w))
    undeformed = numpy.array([tuple(obj.matrix_world @ v.co) for v in obj.data.vertices])
    result["meshes"].append({
        "name": obj.name,
        "vertices": len(obj.data.vertices),
        "modifier_armatures": [m.object.name if m.object else None
                               for m in obj.modifiers if m.type == "ARMATURE"],
        "groups": names,
        "weighted_groups": [n for n, s in zip(names, w.sum(0)) if s > 0],
        "rest_max": float(numpy.abs(undeformed - r).max()) if len(r) else 0.0,
    })
  allrest = numpy.concatenate(rest)
  result["size"] = float(numpy.linalg.norm(allrest.max(0) - allrest.min(0)))

  for pb in arm.pose.bones:
    family = {pb.name} | {c.name for c in pb.children_recursive}
    pb.rotation_quaternion = Quaternion((1.0, 0.0, 0.0), ANGLE)
    posed = evaluate(meshes)
    pb.rotation_quaternion = Quaternion()
    moved, still = [], []
    for (names, w), r, p in zip(weights, rest, posed):
      d = numpy.linalg.norm(p - r, axis=1)
      cols = [i for i, n in enumerate(names) if n in family]
      own = [i for i, n in enumerate(names) if n == pb.name]
      if own:
        moved.append(d[w[:, own[0]] > 0.5])
      still.append(d[w[:, cols].sum(1) == 0] if cols else d)
    moved = numpy.concatenate(moved) if moved else numpy.zeros(0)
    still = numpy.concatenate(still)
    result["poses"].append({
        "bone": pb.name,
        "heavy": int(len(moved)),
        "moved_median": float(numpy.median(moved)) if len(moved) else 0.0,
        "still": int(len(still)),
        "still_max": float(still.max()) if len(still) else 0.0,
    })
  evaluate(meshes)

  bpy.ops.export_scene.gltf(filepath=dst, export_format="GLB", export_skins=True,
                            export_animations=False, export_yup=True, export_apply=False)
  result["exported"] = dst
  with open(result_path, "w") as f:
    json.dump(result, f, indent=1)


if __name__ == "__main__":
  main(sys.argv[sys.argv.index("--") + 1:])
