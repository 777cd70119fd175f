"""The mesh commands of the ``jaxskel`` command line: info, convert, bind, features, show and
render.  Each parses its arguments and calls the library."""

from __future__ import annotations

import json
import os

from jaxskel.cli.common import (IMAGE_FORMATS, MESH_OUTPUT_FORMATS, check_out, distinct_outputs,
                                load_cfg, load_mesh, overrides, warn_features, working_on)
from jaxskel.errors import JaxskelError


def cmd_info(args) -> int:
  if args.model:
    from jaxskel import config, model

    cfg = config.load_config(args.model, overrides(args))
    mcfg = getattr(cfg, "model", cfg)
    print(model.describe(cfg=mcfg))
    return 0
  if args.runtime:
    return _print_runtime(args)
  if args.mesh is None:
    raise JaxskelError("info: give a MESH, --model CONFIG or --runtime")
  from jaxskel.io import meshes
  from jaxskel.io import stats as stats_lib

  overrides(args)
  mesh = load_mesh(args.mesh, args)
  stats = stats_lib.mesh_stats(mesh.vertices, mesh.faces)
  _, transform = meshes.normalize(mesh.vertices)
  stats["normalize"] = {"scale": transform.scale, "translation": transform.translation.tolist()}
  if os.path.splitext(args.mesh)[1].lower() in (".glb", ".gltf"):
    from jaxskel.io import read_gltf

    g = read_gltf(args.mesh)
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


def _print_runtime(args) -> int:
  from jaxskel.runtime import configure_cpu
  configure_cpu()  # report what the other commands run with
  import jax

  from jaxskel import model
  facts = {"jax": jax.__version__, "backend": jax.default_backend(),
           "devices": [str(d) for d in jax.devices()],
           "conv_impl_auto": model.resolve_impl("auto"),
           "xla_flags": os.environ.get("XLA_FLAGS", ""),
           "malloc_tuned": model.cpu_malloc_tuned(),
           "async_dispatch": bool(jax.config.values["jax_cpu_enable_async_dispatch"]),
           "glibc_tunables": os.environ.get("GLIBC_TUNABLES", "")}
  if args.json:
    print(json.dumps(facts, indent=2))
  else:
    for k, v in facts.items():
      print(f"{k:15s} {v}")
  return 0


def cmd_convert(args) -> int:
  from jaxskel.io import meshes, rig, rigged

  if not (args.mesh_out or args.rig_out):
    raise JaxskelError("convert: give --mesh-out and/or --rig-out")
  if args.mesh_out:
    check_out(args.mesh_out, MESH_OUTPUT_FORMATS, "mesh output")
  if args.rig_out:
    check_out(args.rig_out, (".txt",), "rig output")
  distinct_outputs(args.mesh_out, args.rig_out)
  mesh, imported, report = rigged.import_rig(args.input, clean=args.clean, cfg=load_cfg(args))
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


def cmd_bind(args) -> int:
  from jaxskel import rigging
  from jaxskel.io import export

  check_out(args.output, export.OUTPUT_FORMATS)
  mesh = load_mesh(args.mesh, args)
  working_on(args, args.skeleton)
  skeleton = export.read_skeleton(args.skeleton)
  working_on(args, args.mesh)
  rigging.save_skeleton(skeleton, args.output, mesh=mesh, weights=args.weights)
  print(f"{args.mesh} + {args.skeleton} ({skeleton.num_joints} joints) -> {args.output}")
  return 0


def cmd_features(args) -> int:
  from jaxskel import features, plotting

  check_out(args.output, (".npz",), "feature volume")
  cfg = features.FeatureConfig(resolution=args.resolution)
  mesh = load_mesh(args.mesh, args)
  volume = warn_features(lambda: features.extract(mesh.vertices, mesh.faces, cfg=cfg,
                                                  path=args.mesh, welded=True))
  features.save_volume(args.output, volume)
  print(plotting.summary(volume))
  print(f"wrote {args.output}")
  return 0


def cmd_show(args) -> int:
  from jaxskel import features, plotting

  check_out(args.output, IMAGE_FORMATS, "picture")
  volume = features.load_volume(args.volume)
  plotting.plot_cross_sections(volume, axis=args.axis, index=args.slice, out_path=args.output)
  print(f"wrote {args.output}")
  return 0


def cmd_render(args) -> int:
  """A picture of a rigged GLB (or a mesh + skeleton file): see-through mesh with the skeleton,
  and the mesh coloured by its skin weights, drawn by `jaxskel.render`."""
  import types

  from jaxskel import render
  from jaxskel.io import export, rigged
  from jaxskel.io.rig import Rig

  check_out(args.output, IMAGE_FORMATS, "picture")
  if args.skeleton:
    mesh = load_mesh(args.input, args)
    rig = Rig(export.read_skeleton(args.skeleton), None)
  else:
    mesh, rig, _ = rigged.import_rig(args.input, clean=False, cfg=load_cfg(args))
  name = args.title or os.path.basename(args.input)
  char = types.SimpleNamespace(mesh=mesh, rig=rig, skeleton=rig.skeleton, name=name,
                               category=name, meta={})
  render.gallery([char], args.output, columns=1, views=tuple(args.views.split(",")),
                 weights_view=rig.weights is not None, dpi=args.dpi)
  print(f"wrote {args.output}")
  return 0


def add_info(sub, common) -> None:
  p = sub.add_parser("info", parents=[common], help="report a mesh: size, components, "
                     "watertightness, bounds", description="Report a mesh file.")
  p.add_argument("mesh", nargs="?", help="OBJ, PLY, STL, OFF, GLB or glTF file")
  p.add_argument("--json", action="store_true", help="print the report as JSON")
  p.add_argument("--model", metavar="CONFIG", help="instead of a mesh: print the network of a "
                 "config file (FILE[:ARG]) with per-layer parameter shapes and the total")
  p.add_argument("--runtime", action="store_true", help="instead of a mesh: print the runtime "
                 "(jax version and devices, XLA_FLAGS, whether malloc is tuned for the CPU)")
  p.set_defaults(run=cmd_info, allow_unknown=True)


def add_convert(sub, common) -> None:
  p = sub.add_parser("convert", parents=[common], help="import an artist rig from a skinned "
                     "glTF/GLB", description="Import the mesh and rig of a skinned glTF/GLB.")
  p.add_argument("input", help="skinned .glb or .gltf")
  p.add_argument("--mesh-out", help="write the welded bind-pose mesh (.obj, .off, .ply, .stl)")
  p.add_argument("--rig-out", help="write the rig with skin weights (rig_info .txt)")
  p.add_argument("--clean", action="store_true", help="drop unweighted helper leaves (IK and "
                 "pole targets); extra roots are always re-parented to the main tree")
  p.set_defaults(run=cmd_convert)


def add_bind(sub, common) -> None:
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


def add_features(sub, common) -> None:
  p = sub.add_parser("features", parents=[common], help="compute the network's input volume",
                     description="Compute the five feature channels (sdf, k1, k2, lsd, density) "
                     "and the mask on an N³ grid and write them as .npz.")
  p.add_argument("mesh")
  p.add_argument("-o", "--output", required=True, help="output .npz")
  p.add_argument("--resolution", type=int, default=88, help="grid size N (default 88)")
  p.set_defaults(run=cmd_features)


def add_show(sub, common) -> None:
  p = sub.add_parser("show", help="draw the cross-sections of a feature volume",
                     description="Draw every channel of a feature volume (.npz) side by side.")
  p.add_argument("volume", help=".npz written by `jaxskel features`")
  p.add_argument("--axis", choices=("x", "y", "z"), default="z")
  p.add_argument("--slice", type=int, default=None, help="slice index (default: the middle of "
                 "the shape)")
  p.add_argument("-o", "--output", required=True, help="output .png")
  p.set_defaults(run=cmd_show)


def add_render(sub, common) -> None:
  p = sub.add_parser("render", parents=[common], help="draw a rigged GLB (mesh, skeleton, "
                     "skin weights) to a PNG", description="Draws a rigged GLB (or a mesh with "
                     "--skeleton FILE) with the project's own renderer.")
  p.add_argument("input", help="a rigged .glb/.gltf, or a mesh with --skeleton")
  p.add_argument("-o", "--output", required=True, help="output .png")
  p.add_argument("--skeleton", default=None, help="skeleton file (.json, .txt, .glb) for a mesh")
  p.add_argument("--views", default="three_quarter,auto",
                 help="comma-separated views (front, side, three_quarter, top, auto)")
  p.add_argument("--title", default=None)
  p.add_argument("--dpi", type=int, default=130)
  p.set_defaults(run=cmd_render)


PARSERS = {"info": add_info, "convert": add_convert, "bind": add_bind, "features": add_features,
           "show": add_show, "render": add_render}
