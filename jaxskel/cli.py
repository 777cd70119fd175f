"""The ``jaxskel`` command line.

Every user error ends in one line on stderr (``jaxskel: error: FILE: problem``) and exit code 2;
outputs are written to a temporary name and renamed, so a failure never leaves a half-written
file.  Set ``JAXSKEL_DEBUG=1`` to see tracebacks.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Callable, Sequence

import numpy as np

import jaxskel
from jaxskel.errors import InputError, JaxskelError

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
  """argparse, but usage errors follow the same one-line convention and exit code."""

  def error(self, message):  # noqa: D401 - argparse API
    self.print_usage(sys.stderr)
    raise SystemExit(_fail(f"{self.prog}: {message}"))


def _fail(message: str) -> int:
  print(f"jaxskel: error: {' '.join(str(message).split())}", file=sys.stderr)
  return EXIT_USAGE


def _load_cfg(args):
  from jaxskel.io.meshes import LoadConfig

  return LoadConfig(max_faces=args.max_faces, max_vertices=args.max_faces,
                    max_bytes=int(args.max_bytes * 2**20))


def _mesh_stats(vertices: np.ndarray, faces: np.ndarray) -> dict:
  import scipy.sparse as sp
  from scipy.sparse.csgraph import connected_components

  n = len(vertices)
  rows = np.repeat(np.arange(len(faces)), 3)
  graph = sp.coo_matrix((np.ones(len(rows)), (faces.reshape(-1), rows + n)),
                        shape=(n + len(faces),) * 2)
  _, labels = connected_components(graph, directed=False)
  used = np.unique(faces)
  components = len(np.unique(labels[used]))
  edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
  _, counts = np.unique(edges, axis=0, return_counts=True)
  directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
  _, dcounts = np.unique(directed, axis=0, return_counts=True)
  watertight = bool(np.all(counts == 2) and np.all(dcounts == 1))
  e1, e2 = vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]]
  area = float(0.5 * np.linalg.norm(np.cross(e1, e2), axis=1).sum())
  lo, hi = vertices.min(0), vertices.max(0)
  stats = {
      "vertices": int(n), "faces": int(len(faces)), "components": int(components),
      "watertight": watertight, "boundary_edges": int(np.sum(counts == 1)),
      "non_manifold_edges": int(np.sum(counts > 2)), "unreferenced_vertices": int(n - len(used)),
      "bounds_min": lo.tolist(), "bounds_max": hi.tolist(), "extent": (hi - lo).tolist(),
      "surface_area": area,
  }
  if watertight:
    stats["volume"] = float(np.einsum("ij,ij->i", vertices[faces[:, 0]],
                                      np.cross(vertices[faces[:, 1]], vertices[faces[:, 2]])).sum() / 6)
  return stats


def cmd_info(args) -> int:
  from jaxskel.io import meshes

  mesh = meshes.load_mesh(args.mesh, cfg=_load_cfg(args))
  stats = _mesh_stats(mesh.vertices, mesh.faces)
  _, transform = meshes.normalize(mesh.vertices)
  stats["normalize"] = {"scale": transform.scale, "translation": transform.translation.tolist()}
  if os.path.splitext(args.mesh)[1].lower() in (".glb", ".gltf"):
    from jaxskel.io import gltf

    g = gltf.read_gltf(args.mesh)
    stats["skins"] = g.num_skins
    stats["skin_joints"] = len(g.joint_names)
  if args.json:
    print(json.dumps({"path": args.mesh, **stats}, indent=2))
    return 0
  fmt = lambda a: "(" + ", ".join(f"{x:.4g}" for x in a) + ")"
  print(f"{args.mesh}")
  print(f"  vertices     {stats['vertices']}")
  print(f"  faces        {stats['faces']}")
  print(f"  components   {stats['components']}")
  print(f"  watertight   {'yes' if stats['watertight'] else 'no'} "
        f"({stats['boundary_edges']} boundary edges, {stats['non_manifold_edges']} non-manifold)")
  print(f"  bounds       {fmt(stats['bounds_min'])} .. {fmt(stats['bounds_max'])}")
  print(f"  extent       {fmt(stats['extent'])}")
  print(f"  area         {stats['surface_area']:.6g}" +
        (f"   volume {stats['volume']:.6g}" if "volume" in stats else ""))
  print(f"  normalise    x * {transform.scale:.6g} + {fmt(transform.translation)}")
  if "skins" in stats:
    print(f"  skins        {stats['skins']} ({stats['skin_joints']} joints)")
  return 0


def cmd_convert(args) -> int:
  from jaxskel.io import gltf, meshes, rig

  if not (args.mesh_out or args.rig_out):
    raise JaxskelError("convert: give --mesh-out and/or --rig-out")
  mesh, imported, report = gltf.import_rig(args.input, clean=args.clean, cfg=_load_cfg(args))
  if args.mesh_out:
    meshes.save_mesh(args.mesh_out, mesh)
  if args.rig_out:
    rig.write_rig_info(args.rig_out, imported)
  sk = imported.skeleton
  print(f"{args.input}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, "
        f"{sk.num_joints} joints (root {sk.names[sk.root]})")
  if report["dropped"]:
    print(f"  dropped helpers: {', '.join(report['dropped'])}")
  if report["reparented"]:
    print("  re-parented roots: " + ", ".join(f"{c}->{p}" for c, p in report["reparented"]))
  for out in (args.mesh_out, args.rig_out):
    if out:
      print(f"  wrote {out}")
  return 0


def write_skeleton_output(path: str, vertices: np.ndarray, faces: np.ndarray, skeleton,
                          *, weights: str = "heat") -> None:
  """Writes a skeleton bound to a mesh, in the format named by `path`'s extension."""
  from jaxskel.io import export, rig

  ext = os.path.splitext(path)[1].lower()
  if ext not in OUTPUT_FORMATS:
    raise InputError(path, f"unsupported output format {ext or '(none)'!r}; supported: "
                     f"{', '.join(OUTPUT_FORMATS)}")
  if ext == ".json":
    export.write_skeleton_json(path, skeleton)
  elif ext == ".bvh":
    export.write_bvh(path, skeleton)
  else:
    from jaxskel import binding

    w = (binding.nearest_bone_weights(vertices, skeleton) if weights == "nearest"
         else binding.bind_skin(vertices, faces, skeleton))
    if ext == ".txt":
      rig.write_rig_info(path, rig.Rig(skeleton, w))
    else:
      export.write_glb(path, vertices, faces, skeleton, w)


OUTPUT_FORMATS = (".glb", ".json", ".txt", ".bvh")


def cmd_bind(args) -> int:
  from jaxskel.io import export, meshes

  mesh = meshes.load_mesh(args.mesh, cfg=_load_cfg(args))
  skeleton = export.read_skeleton(args.skeleton)
  write_skeleton_output(args.output, mesh.vertices, mesh.faces, skeleton, weights=args.weights)
  print(f"{args.mesh} + {args.skeleton} ({skeleton.num_joints} joints) -> {args.output}")
  return 0


def build_parser() -> argparse.ArgumentParser:
  parser = _Parser(prog="jaxskel", description=(
      "Predict and handle animation skeletons for 3D character meshes. "
      "Errors print one line and exit with code 2."))
  parser.add_argument("--version", action="version", version=f"jaxskel {jaxskel.__version__}")
  common = argparse.ArgumentParser(add_help=False)
  common.add_argument("--max-faces", type=int, default=2_000_000,
                      help="refuse meshes with more faces or vertices (default 2,000,000)")
  common.add_argument("--max-bytes", type=float, default=1024,
                      help="refuse files larger than this many MiB (default 1024)")
  sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
  sub.required = True

  p = sub.add_parser("info", parents=[common], help="report a mesh: size, components, "
                     "watertightness, bounds", description="Report a mesh file.")
  p.add_argument("mesh", help="OBJ, PLY, STL, OFF, GLB or glTF file")
  p.add_argument("--json", action="store_true", help="print the report as JSON")
  p.set_defaults(run=cmd_info)

  p = sub.add_parser("convert", parents=[common], help="import an artist rig from a skinned "
                     "glTF/GLB", description="Import the mesh and rig of a skinned glTF/GLB.")
  p.add_argument("input", help="skinned .glb or .gltf")
  p.add_argument("--mesh-out", help="write the welded bind-pose mesh (.obj, .off, .ply, .stl)")
  p.add_argument("--rig-out", help="write the rig with skin weights (rig_info .txt)")
  p.add_argument("--clean", action="store_true", help="drop unweighted helper leaves (IK and "
                 "pole targets); extra roots are always re-parented to the main tree")
  p.set_defaults(run=cmd_convert)

  p = sub.add_parser("bind", parents=[common], help="attach a skeleton to a mesh and write it "
                     "out", description="Attach a skeleton (JSON, rig_info or GLB) to a mesh; "
                     "GLB and rig_info outputs get skin weights by bone heat diffusion.")
  p.add_argument("mesh")
  p.add_argument("skeleton", help="skeleton in the mesh's frame: .json (jaxskel-skeleton/1), "
                 ".txt (rig_info) or .glb/.gltf (its skin)")
  p.add_argument("-o", "--output", required=True, help="output .glb, .bvh, .txt or .json")
  p.add_argument("--weights", choices=("heat", "nearest"), default="heat",
                 help="skin weights: bone heat diffusion (default) or nearest bone")
  p.set_defaults(run=cmd_bind)
  return parser


def main(argv: Sequence[str] | None = None) -> int:
  parser = build_parser()
  try:
    args = parser.parse_args(argv)
    return int(args.run(args) or 0)
  except SystemExit as e:
    return int(e.code or 0) if not isinstance(e.code, str) else _fail(e.code)
  except JaxskelError as e:
    return _fail(str(e))
  except KeyboardInterrupt:
    print("jaxskel: interrupted", file=sys.stderr)
    return 130
  except MemoryError:
    return _fail("out of memory (try a lower --resolution or a smaller mesh)")
  except Exception as e:  # the last line of defence: no traceback unless asked for
    if os.environ.get("JAXSKEL_DEBUG"):
      raise
    first = str(e).splitlines()[0] if str(e) else ""
    print(f"jaxskel: internal error: {type(e).__name__}: {first} "
          "(set JAXSKEL_DEBUG=1 for the traceback; please report it)", file=sys.stderr)
    return 1


def entry() -> None:
  sys.exit(main())


if __name__ == "__main__":
  entry()
