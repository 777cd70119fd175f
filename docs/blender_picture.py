"""The README's Blender picture: a jaxskel GLB imported by Blender, posed through its armature,
rendered with Cycles on the CPU (headless), the joint tree drawn as thin rods (joint to parent joint) beside the posed mesh.

    jaxskel predict examples/makehuman_body.obj -o /tmp/body.glb
    blender -b --factory-startup --python-exit-code 1 --python docs/blender_picture.py -- \
        /tmp/body.glb docs/blender.png

Run by hand (tests/test_blender.py checks the same import without rendering).  Debian's glTF
add-on needs numpy.bool restored before it loads.
"""

import math
import sys

import numpy

if not hasattr(numpy, "bool"):
  numpy.bool = bool

import bpy  # noqa: E402
from mathutils import Vector  # noqa: E402

src, out = sys.argv[sys.argv.index("--") + 1:][:2]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=src)
arm = next(o for o in bpy.context.scene.objects if o.type == "ARMATURE")
meshes = [o for o in bpy.context.scene.objects if o.type == "MESH"]

# Pose: bend every bone whose name or position says arm/leg a little, the rest stays.
bones = arm.pose.bones
for pb in bones:
  pb.rotation_mode = "XYZ"
depth = {}
for b in arm.data.bones:
  d, p = 0, b.parent
  while p is not None:
    d, p = d + 1, p.parent
  depth[b.name] = d
# The two deepest chains' middle bones get a 35° bend: a visible, armature-driven pose.
for i, name in enumerate(sorted(depth, key=lambda n: -depth[n])[:6]):
  bones[name].rotation_euler = (math.radians(35 if i % 2 else -35), 0, 0)
bpy.context.view_layer.update()

# Bones as rods (Cycles does not render armatures).
deps = bpy.context.evaluated_depsgraph_get()
rods = bpy.data.materials.new("rods")
rods.diffuse_color = (0.9, 0.2, 0.1, 1)
rods.use_nodes = True
rods.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.9, 0.15, 0.05, 1)
lo = Vector((1e9, 1e9, 1e9))
hi = -lo
for m in meshes:
  for c in m.bound_box:
    w = m.matrix_world @ Vector(c)
    lo, hi = Vector(map(min, lo, w)), Vector(map(max, hi, w))
size = max(hi - lo)
for pb in bones:  # joint to parent joint (Blender's bone tails are its own guess)
  if pb.parent is None:
    continue
  a, b = arm.matrix_world @ pb.parent.head, arm.matrix_world @ pb.head
  if (b - a).length < 1e-6:
    continue
  bpy.ops.mesh.primitive_cylinder_add(radius=size * 0.006, depth=(b - a).length,
                                      location=(a + b) / 2)
  rod = bpy.context.active_object
  rod.rotation_mode = "QUATERNION"
  rod.rotation_quaternion = (b - a).to_track_quat("Z", "Y")
  rod.data.materials.append(rods)
  rod.location.y -= size * 0.6  # beside the mesh, not hidden inside it
for m in meshes:
  mat = bpy.data.materials.new("skin")
  mat.use_nodes = True
  mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (0.75, 0.75, 0.8, 1)
  m.data.materials.clear()
  m.data.materials.append(mat)

centre = (lo + hi) / 2
scene = bpy.context.scene
cam = bpy.data.objects.new("cam", bpy.data.cameras.new("cam"))
scene.collection.objects.link(cam)
cam.location = centre + Vector((size * 2.2, -size * 1.6, size * 0.3))
cam.rotation_mode = "QUATERNION"
cam.rotation_quaternion = (centre + Vector((0, -size * 0.3, 0)) - cam.location).to_track_quat(
    "-Z", "Y")
scene.camera = cam
sun = bpy.data.objects.new("sun", bpy.data.lights.new("sun", "SUN"))
sun.data.energy = 3.0
sun.rotation_euler = (math.radians(40), math.radians(20), math.radians(30))
scene.collection.objects.link(sun)
scene.world = bpy.data.worlds.new("w")
scene.world.color = (1, 1, 1)
scene.render.engine = "CYCLES"
scene.cycles.device = "CPU"
scene.cycles.samples = 16
scene.cycles.use_denoising = False  # Debian builds Blender without OpenImageDenoise
scene.render.resolution_x, scene.render.resolution_y = 640, 480
scene.render.film_transparent = False
scene.render.filepath = out
bpy.ops.render.render(write_still=True)
print(f"wrote {out}")
