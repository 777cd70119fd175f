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
import time
from typing import Callable, Sequence

import numpy as np

import jaxskel
from jaxskel.errors import InputError, JaxskelError
from jaxskel.io.export import OUTPUT_FORMATS

EXIT_USAGE = 2

IMAGE_FORMATS = (".png", ".jpg", ".jpeg", ".pdf", ".svg")
MESH_OUTPUT_FORMATS = (".obj", ".off", ".ply", ".stl")

_CURRENT: list[str | None] = [None]  # the file a command is working on (for out-of-memory lines)


def _working_on(path: str | None) -> None:
  _CURRENT[0] = path


def _check_out(path: str, formats=None, what: str = "output") -> str:
  """Refuses a bad output file before any work: an input of the command, a folder, an unknown
  extension, an unwritable place (`jaxskel.io.atomic.check_output`)."""
  from jaxskel.io import atomic

  return atomic.check_output(path, formats=formats, what=what)


def _distinct_outputs(*paths: str | None) -> None:
  given = [p for p in paths if p]
  for i, a in enumerate(given):
    for b in given[:i]:
      if os.path.abspath(a) == os.path.abspath(b) or (
          os.path.exists(a) and os.path.exists(b) and os.path.samefile(a, b)):
        raise InputError(a, "given as two different outputs of this command")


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


def _load_mesh(path: str, args):
  """`jaxskel.io.meshes.load_mesh` with the command's limits, refusing coordinates whose span
  overflows (1e308 and -1e308 in one mesh) as one line instead of numpy warnings."""
  from jaxskel.io import meshes

  with np.errstate(over="ignore", invalid="ignore"):
    mesh = meshes.load_mesh(path, cfg=_load_cfg(args))
    span = np.ptp(mesh.vertices, axis=0) if len(mesh.vertices) else np.zeros(3)
  if not np.all(np.isfinite(span)):
    raise InputError(path, "the vertex coordinates span more than the floating-point range")
  return mesh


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

  if args.model:
    from jaxskel import config, model

    cfg = config.load_config(args.model, _overrides(args))
    mcfg = getattr(cfg, "model", cfg)
    print(model.describe(cfg=mcfg))
    return 0
  if args.runtime:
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
  if args.mesh is None:
    raise JaxskelError("info: give a MESH, --model CONFIG or --runtime")
  _overrides(args)
  mesh = _load_mesh(args.mesh, args)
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
  if args.mesh_out:
    _check_out(args.mesh_out, MESH_OUTPUT_FORMATS, "mesh output")
  if args.rig_out:
    _check_out(args.rig_out, (".txt",), "rig output")
  _distinct_outputs(args.mesh_out, args.rig_out)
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
  from jaxskel.io import export
  from jaxskel.io.meshes import Mesh

  export.save_skeleton(skeleton, path, mesh=Mesh(vertices, faces), weights=weights)




def cmd_bind(args) -> int:
  from jaxskel.io import export, meshes

  _check_out(args.output, OUTPUT_FORMATS)
  mesh = _load_mesh(args.mesh, args)
  _working_on(args.skeleton)
  skeleton = export.read_skeleton(args.skeleton)
  _working_on(args.mesh)
  write_skeleton_output(args.output, mesh.vertices, mesh.faces, skeleton, weights=args.weights)
  print(f"{args.mesh} + {args.skeleton} ({skeleton.num_joints} joints) -> {args.output}")
  return 0


def _warn_as_lines(fn, category, prefix: str = ""):
  """Runs fn() turning warnings of `category` into 'jaxskel: warning: PREFIXmessage' lines."""
  import warnings

  with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always", category)
    out = fn()
  for w in caught:
    if issubclass(w.category, category):
      print(f"jaxskel: warning: {prefix}{w.message}", file=sys.stderr)
  return out


def _warn_features(fn):
  from jaxskel.features import FeatureWarning

  return _warn_as_lines(fn, FeatureWarning)


def cmd_features(args) -> int:
  from jaxskel import features, plotting
  from jaxskel.io import meshes

  _check_out(args.output, (".npz",), "feature volume")
  cfg = features.FeatureConfig(resolution=args.resolution)
  mesh = _load_mesh(args.mesh, args)
  volume = _warn_features(lambda: features.extract(mesh.vertices, mesh.faces, cfg=cfg,
                                                   path=args.mesh))
  features.save_volume(args.output, volume)
  print(plotting.summary(volume))
  print(f"wrote {args.output}")
  return 0


def cmd_show(args) -> int:
  from jaxskel import features, plotting

  _check_out(args.output, IMAGE_FORMATS, "picture")
  volume = features.load_volume(args.volume)
  plotting.plot_cross_sections(volume, axis=args.axis, index=args.slice, out_path=args.output)
  print(f"wrote {args.output}")
  return 0


def default_model_path() -> str | None:
  from jaxskel.inference import default_model_path as f

  return f()


def cmd_predict(args) -> int:
  from jaxskel import features, plotting
  from jaxskel import inference as predict_lib
  from jaxskel.io import meshes

  model_path = args.checkpoint or default_model_path()
  if model_path is None:
    # No trained model ships yet: report the mesh and its features, say what is missing.
    for path in args.meshes:
      mesh = _load_mesh(path, args)
      stats = _mesh_stats(mesh.vertices, mesh.faces)
      print(f"{path}: {stats['vertices']} vertices, {stats['faces']} faces, "
            f"{stats['components']} components, "
            f"{'watertight' if stats['watertight'] else 'not watertight'}")
      cfg = features.FeatureConfig(resolution=args.resolution or 88)
      volume = _warn_features(lambda: features.extract(mesh.vertices, mesh.faces, cfg=cfg,
                                                       path=path))
      print(plotting.summary(volume))
    print("jaxskel: this installation has no default model (jaxskel/assets/default_model is "
          f"missing), so no skeleton was predicted and {args.output} was not written; pass "
          "--checkpoint WORKDIR to use a model you trained with `jaxskel train`.",
          file=sys.stderr)
    return 0
  many = len(args.meshes) > 1
  ext = "." + args.format.lstrip(".").lower()
  check = ext if many else os.path.splitext(args.output)[1].lower()
  if check not in OUTPUT_FORMATS:  # before any work
    raise InputError(args.output, f"unsupported output format {check or '(none)'!r}; "
                     f"supported: {', '.join(OUTPUT_FORMATS)}")
  from jaxskel.io import atomic

  def out_of(path):
    return os.path.join(args.output, os.path.splitext(os.path.basename(path))[0] + ext)

  def volumes_of(path):
    return os.path.join(args.output, os.path.splitext(os.path.basename(path))[0] +
                        "_volumes.npz")

  if many:  # every output checked before any work
    if os.path.splitext(args.output)[1] and not os.path.isdir(args.output):
      raise JaxskelError(f"{len(args.meshes)} meshes: -o must be a folder (got {args.output})")
    atomic.check_output_dir(args.output)
    outs = [out_of(p) for p in args.meshes]
    if args.save_volumes:
      outs += [volumes_of(p) for p in args.meshes]
    if len(set(map(os.path.abspath, outs))) < len(outs):
      raise JaxskelError(f"-o {args.output}: two meshes have the same name, so their outputs "
                         "would overwrite each other")
    if os.path.isdir(args.output):
      for o in outs:
        _check_out(o)
  else:
    _check_out(args.output, OUTPUT_FORMATS)
    if args.save_volumes:
      _check_out(args.save_volumes, (".npz",), "--save-volumes output")
    _distinct_outputs(args.output, args.save_volumes)
  t0 = time.perf_counter()
  _working_on(model_path)
  model = predict_lib.load_model(model_path)
  t_model = time.perf_counter() - t0
  if many:
    atomic.make_output_dir(args.output)
  from jaxskel.progress import Progress

  bar = Progress(len(args.meshes), "predicting", unit="meshes") if many else None
  for path in args.meshes:
    _working_on(path)
    t0 = time.perf_counter()
    mesh = _load_mesh(path, args)
    t_load = time.perf_counter() - t0
    cfg = features.FeatureConfig(resolution=model.grid)
    t0 = time.perf_counter()
    volume = _warn_features(lambda: features.extract(mesh.vertices, mesh.faces, cfg=cfg,
                                                     path=path))
    t_features = time.perf_counter() - t0
    result = predict_lib.predict(mesh, model=model, control=args.control, volume=volume)
    out = out_of(path) if many else args.output
    t0 = time.perf_counter()
    write_skeleton_output(out, mesh.vertices, mesh.faces, result.skeleton)
    t_write = time.perf_counter() - t0
    if args.timings:
      stages = {"model": t_model, "load": t_load, "features": t_features, **result.timings,
                "bind+write": t_write}
      t_model = 0.0
      print("timings: " + ", ".join(f"{k} {v:.2f}s" for k, v in stages.items()),
            file=sys.stderr)
    if args.save_volumes:
      vol_out = volumes_of(path) if many else args.save_volumes
      save_prediction_volumes(vol_out, result)
    sk = result.skeleton
    line = (f"{path}: {sk.num_joints} joints (granularity {result.control:g}"
            f"{', symmetric' if result.plane is not None else ''}) -> {out}")
    if bar:
      bar.update(extra=os.path.basename(path))
    print(line)
  if bar:
    bar.close()
  return 0


def save_prediction_volumes(path: str, result) -> None:
  from jaxskel.io import atomic

  with atomic.atomic_path(path) as tmp:
    with open(tmp, "wb") as f:
      np.savez_compressed(f, joint_prob=result.joint_prob.astype(np.float32),
                          bone_prob=result.bone_prob.astype(np.float32),
                          mask=result.volume.mask, channels=result.volume.channels,
                          origin=result.volume.origin, voxel_size=result.volume.voxel_size,
                          scale=result.volume.scale, translation=result.volume.translation,
                          joints=result.volume.input_to_index(result.skeleton.joints),
                          parents=result.skeleton.parents)


def cmd_data(args) -> int:
  return args.data_run(args)


def cmd_data_procedural(args) -> int:
  from jaxskel.data import procedural
  from jaxskel.io import atomic

  atomic.check_output_dir(args.output)
  files = procedural.generate_many(args.n, args.seed, category=args.category, out_dir=args.output)
  print(f"{len(files) // 3} characters in {args.output}")
  return 0


def cmd_data_makehuman(args) -> int:
  from jaxskel.data import makehuman
  from jaxskel.io import atomic

  atomic.check_output_dir(args.output)
  files = makehuman.generate_many(args.n, args.seed, rig=args.rig, out_dir=args.output, log=print)
  print(f"{len(files) // 3} characters in {args.output}")
  return 0


def cmd_data_build(args) -> int:
  from jaxskel.data import dataset
  from jaxskel.io import atomic

  atomic.check_output_dir(args.out, what="dataset folder")

  items = []
  if args.source in ("procedural", "makehuman") and not args.dirs:
    if args.n is None:
      raise JaxskelError(f"data build --source {args.source}: give -n N (generate in-process) or "
                         "folders of generated characters")
    items = (dataset.procedural_items(args.n, args.seed, args.category)
             if args.source == "procedural" else dataset.makehuman_items(args.n, args.seed,
                                                                         args.rig))
  for d in args.dirs:
    if args.source == "rignet":
      items += dataset.rignet_items(d)
    elif args.source == "gltf":
      items += dataset.gltf_items(d)
    else:
      items += dataset.folder_items(d, args.source, split_by=args.split_by)
  if not items:
    raise JaxskelError("data build: no characters found")
  cfg = dataset.BuildConfig(resolution=args.resolution, seed=args.seed, augment=args.augment,
                            max_joints=args.max_joints, coarse=args.coarse,
                            split_fractions=args.split)
  manifest = dataset.build(items, args.out, cfg=cfg, workers=args.workers, log=print)
  rate = manifest["last_build"]["characters_per_second"]
  if rate:
    print(f"throughput: {rate * 60:.1f} characters/minute with {args.workers} worker(s)")
  return 0


def _fractions(text: str) -> tuple[float, float, float]:
  try:
    parts = tuple(float(x) for x in text.split(","))
  except ValueError:
    parts = ()
  if len(parts) != 3 or any(not (p >= 0) for p in parts) or sum(parts) <= 0:
    raise argparse.ArgumentTypeError(f"{text!r}: expected three fractions TRAIN,VAL,TEST")
  return parts


def cmd_data_stats(args) -> int:
  from jaxskel.data import dataset

  if args.png:
    _check_out(args.png, (".png",), "histogram")
  st = dataset.stats(args.dir)
  print(f"{args.dir} (resolution {st['resolution']})")
  for split, v in st["splits"].items():
    print(f"  {split:<6} {v['characters']:>6} characters {v['records']:>7} records")
  print("  categories: " + ", ".join(f"{k} {v}" for k, v in sorted(st["categories"].items())))
  print("  sources:    " + ", ".join(f"{k} {v}" for k, v in sorted(st["sources"].items())))
  if st["joint_counts"]:
    jc = np.asarray(st["joint_counts"])
    print(f"  joints per character: min {jc.min()}, median {int(np.median(jc))}, max {jc.max()}")
  if st["skipped"]:
    print(f"  skipped {len(st['skipped'])}: " + "; ".join(
        f"{s['name']} ({s['reason'][:60]})" for s in st["skipped"][:5]))
  if args.png:
    dataset.joint_histogram_png(st, args.png)
    print(f"  wrote {args.png}")
  return 0


def cmd_data_gallery(args) -> int:
  from jaxskel import render
  from jaxskel.data import procedural

  _check_out(args.output, IMAGE_FORMATS, "picture")
  chars = [procedural.generate(args.seed + i, category=c)
           for i, c in enumerate(procedural.CATEGORIES)]
  if args.makehuman:
    from jaxskel.data import makehuman

    chars.append(makehuman.generate(args.seed, rig="game_engine"))
  render.gallery(chars, args.output, title="jaxskel training characters: one per category")
  print(f"wrote {args.output} ({len(chars)} characters)")
  return 0


def cmd_data_export(args) -> int:
  from jaxskel.data import dataset
  from jaxskel.io import atomic

  atomic.check_output_dir(args.output)
  if os.path.isdir(args.output) and os.path.isdir(args.dir) and os.path.samefile(args.output,
                                                                                  args.dir):
    raise InputError(args.output, "is the dataset folder itself; export into another folder")
  files = dataset.export_split(args.dir, args.split, args.output, limit=args.limit,
                               log=lambda m: print(f"jaxskel: warning: {m}", file=sys.stderr))
  count = sum(f.endswith(".obj") for f in files)
  print(f"{count} {args.split} characters (NAME.obj + NAME_rig.txt) in {args.output}")
  return 0


def _warn_geometric(name: str, fn):
  from jaxskel.baselines import GeometricWarning

  return _warn_as_lines(fn, GeometricWarning, prefix=f"{name}: ")


def evaluation_pairs(data: str, limit: int | None = None) -> list[tuple[str, str, str]]:
  """(name, NAME.obj, NAME_rig.txt) of every rigged OBJ in `data` (`rig.rigged_obj_pairs`)."""
  from jaxskel.io.rig import rigged_obj_pairs

  if limit is not None and limit < 1:
    raise JaxskelError(f"--limit must be at least 1, got {limit}")
  return rigged_obj_pairs(data, limit)


def evaluation_predictor(args) -> tuple[Callable, str]:
  """(predict(name, mesh) → Skeleton, default table label) for the evaluate command's
  --checkpoint, --pred or --baseline."""
  from jaxskel.io import export

  if args.checkpoint is None and (args.mst_cost is not None or args.no_symmetry):
    raise JaxskelError("evaluate: --mst-cost and --no-symmetry apply to --checkpoint "
                       "predictions only")
  if args.baseline:
    from jaxskel import baselines

    def geometric(name, mesh):
      return _warn_geometric(name, lambda: baselines.geometric_skeleton(mesh))

    return geometric, args.baseline
  if args.checkpoint:
    from jaxskel import inference as predict_lib
    from jaxskel import mst

    path = args.checkpoint
    if path == "default":
      path = predict_lib.default_model_path()
      if path is None:
        raise JaxskelError("evaluate: --checkpoint default: this installation has no default "
                           "model; pass a training workdir or an exported model")
    model = predict_lib.load_model(path)
    import dataclasses

    # the model's tuned post-processing (its card), with the ablation switches on top
    cfg = dataclasses.replace(predict_lib.model_config(model),
                              mst=mst.MSTConfig(cost=args.mst_cost or "bone"),
                              use_symmetry=not args.no_symmetry)

    def network(name, mesh):
      return _warn_features(lambda: predict_lib.predict(mesh, model=model, control=args.control,
                                                        cfg=cfg)).skeleton

    label = args.checkpoint + "".join(
        [" (Euclidean MST)" if args.mst_cost == "euclidean" else "",
         " (no symmetry)" if args.no_symmetry else ""])
    return network, label
  if not os.path.isdir(args.pred):
    raise InputError(args.pred, "not a directory (--pred takes a folder of NAME.json "
                     "predictions)")

  def stored(name, mesh):
    path = os.path.join(args.pred, name + ".json")
    if not os.path.exists(path):
      raise InputError(path, f"no prediction for {name}")
    return export.read_skeleton_json(path)

  return stored, args.pred


def cmd_evaluate(args) -> int:
  import csv
  import io

  from jaxskel import metrics
  from jaxskel.io import atomic, export, meshes, rig

  _check_out(args.output, (".csv",), "table")
  if args.save_pred:
    atomic.check_output_dir(args.save_pred, what="--save-pred folder")
  pairs = evaluation_pairs(args.data, args.limit)
  atomic.protect(p for _, obj, rig_path in pairs for p in (obj, rig_path))
  _check_out(args.output, (".csv",), "table")  # again, now that the data files are known
  if args.save_pred:
    for name, _, _ in pairs:
      _check_out(os.path.join(args.save_pred, name + ".json"), what="prediction")
  predict_fn, label = evaluation_predictor(args)
  if args.save_pred:
    atomic.make_output_dir(args.save_pred, what="--save-pred folder")
  rows = []
  from jaxskel.progress import Progress

  bar = Progress(len(pairs), "evaluating", unit="characters")
  for name, obj, rig_path in pairs:
    _working_on(obj)
    mesh = _load_mesh(obj, args)
    ref = rig.read_rig_info(rig_path).skeleton
    pred = predict_fn(name, mesh)
    if args.save_pred:
      export.write_skeleton_json(os.path.join(args.save_pred, name + ".json"), pred)
    m = metrics.evaluate(pred, ref, mesh)
    rows.append({"name": name, **{k: round(v, 4) for k, v in m.items()}})
    bar.update(extra=name)
  bar.close()
  buf = io.StringIO()
  w = csv.DictWriter(buf, fieldnames=["name", *metrics.COLUMNS])
  w.writeheader()
  w.writerows(rows)
  atomic.write_text(args.output, buf.getvalue())
  print(metrics.mean_table(rows, label=args.label or label))
  if args.save_pred:
    print(f"wrote {len(rows)} predictions to {args.save_pred}")
  print(f"wrote {args.output}")
  return 0


def _overrides(args) -> list[str]:
  bad = [a for a in args.unknown if not a.startswith("--cfg.")]
  if bad:
    raise JaxskelError(f"unrecognized arguments: {' '.join(bad)} (config overrides look like "
                       "--cfg.optim.lr=3e-4)")
  return list(args.unknown)


def cmd_train(args) -> int:
  from jaxskel import config, train

  if args.distributed:
    import jax

    jax.distributed.initialize()
  cfg = config.load_config(args.config, _overrides(args))
  from jaxskel.io import atomic

  atomic.check_output_dir(args.workdir, what="workdir")
  summary = train.fit(cfg, args.workdir, log=print)
  print(f"finished at step {summary['final_step']}; best validation loss "
        f"{summary['best_val_loss'] if summary['best_val_loss'] is not None else 'n/a'}; "
        f"metrics in {os.path.join(args.workdir, 'metrics.jsonl')}")
  return 0


def cmd_sweep(args) -> int:
  from jaxskel import sweep

  table = sweep.run_sweep(args.sweep, args.workdir, parallel=args.parallel,
                          extra_overrides=_overrides(args), log=print)
  print(table)
  return 0


def _floats(text: str) -> tuple[float, ...]:
  try:
    return tuple(float(v) for v in text.split(",") if v.strip())
  except ValueError:
    raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}")


def cmd_render(args) -> int:
  """A picture of a rigged GLB (or a mesh + skeleton file): see-through mesh with the skeleton,
  and the mesh coloured by its skin weights, drawn by `jaxskel.render`."""
  import types

  from jaxskel import render
  from jaxskel.io import export, gltf, meshes
  from jaxskel.io.rig import Rig

  _check_out(args.output, IMAGE_FORMATS, "picture")
  if args.skeleton:
    mesh = _load_mesh(args.input, args)
    rig = Rig(export.read_skeleton(args.skeleton), None)
  else:
    mesh, rig, _ = gltf.import_rig(args.input, clean=False, cfg=_load_cfg(args))
  name = args.title or os.path.basename(args.input)
  char = types.SimpleNamespace(mesh=mesh, rig=rig, skeleton=rig.skeleton, name=name,
                               category=name, meta={})
  render.gallery([char], args.output, columns=1, views=tuple(args.views.split(",")),
                 weights_view=rig.weights is not None, dpi=args.dpi)
  print(f"wrote {args.output}")
  return 0


def cmd_export_model(args) -> int:
  """A trained model's parameters and batch statistics (no optimizer state) as a model folder
  (model.json with the config and a data card, params/), as shipped in the package."""
  import json

  from jaxskel import inference
  from jaxskel.io import atomic

  atomic.check_output_dir(args.output)
  out_real = os.path.realpath(args.output)
  src_real = os.path.realpath(args.checkpoint)
  if out_real == src_real or src_real.startswith(out_real + os.sep) or out_real.startswith(
      src_real + os.sep):
    raise InputError(args.output, f"overlaps the model being exported ({args.checkpoint}); "
                     "export into another folder")
  if args.state:
    from jaxskel import checkpoint

    ck = os.path.join(args.checkpoint, "checkpoints") if os.path.isdir(
        os.path.join(args.checkpoint, "checkpoints")) else args.checkpoint
    try:
      s = checkpoint.carry_state(ck, args.output, step=args.step)
    except ValueError as e:
      raise InputError(args.checkpoint, str(e)) from None
    size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(args.output)
               for f in fs)
    print(f"wrote the train state of step {s} to {args.output} ({size / 2**20:.2f} MiB); "
          f"resume it anywhere with --cfg.train.resume_from={args.output}")
    return 0
  model = inference.load_model(args.checkpoint, step=args.step)
  card = {}
  if args.card:
    try:
      card = json.loads(open(args.card).read())
    except (OSError, json.JSONDecodeError) as e:
      raise InputError(args.card, f"not a readable JSON data card ({e})")
  card.setdefault("source", model.source)
  inference.export_model(model, args.output, card=card)
  size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(args.output)
             for f in fs)
  print(f"wrote {args.output} ({size / 2**20:.2f} MiB) from {model.source}")
  return 0


def cmd_tune(args) -> int:
  from jaxskel import inference, tune

  path = inference.default_model_path() if args.checkpoint == "default" else args.checkpoint
  if path is None:
    raise JaxskelError("tune: no model ships with this installation; pass --checkpoint DIR")
  from jaxskel.io import atomic
  from jaxskel.io import rig as rig_lib

  md = os.path.splitext(args.output)[0] + ".md"
  try:
    atomic.protect(p for _, obj, r in rig_lib.rigged_obj_pairs(args.data, args.limit)
                   for p in (obj, r))
  except JaxskelError:
    pass  # reported below, by tune.characters_in
  _check_out(args.output, (".csv",), "table")
  _check_out(md, what="table (.md beside the .csv)")
  _distinct_outputs(args.output, md)
  _working_on(path)
  model = inference.load_model(path)
  given = {k: getattr(args, k) for k in ("sigmas", "thresholds", "controls", "bandwidths")
           if getattr(args, k) is not None}
  grid = tune.TuneGrid(**given)  # the rest: TuneGrid's defaults
  if args.limit is not None and args.limit < 1:
    raise JaxskelError(f"--limit must be at least 1, got {args.limit}")
  _working_on(args.data)
  chars = tune.characters_in(args.data, limit=args.limit, load_cfg=_load_cfg(args))
  print(f"tuning on {len(chars)} characters, {grid.size} grid points")
  from jaxskel.progress import Progress

  bar = Progress(len(chars), "tuning", unit="characters")
  rows = _warn_features(lambda: tune.tune(chars, model=model, grid=grid,
                                          log=lambda m: bar.update(extra=m.split(":")[0])))
  bar.close()
  print(tune.write_table(rows, args.output), end="")
  best = tune.best_row(rows, metric=args.metric)
  print(f"best {args.metric}: {best[args.metric]:.3f} at "
        + ", ".join(f"{k} {best[k]:g}" for k in tune.KEYS)
        + f" ({best['joints']:.1f} joints on average); wrote {args.output}")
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
  p.add_argument("mesh", nargs="?", help="OBJ, PLY, STL, OFF, GLB or glTF file")
  p.add_argument("--json", action="store_true", help="print the report as JSON")
  p.add_argument("--model", metavar="CONFIG", help="instead of a mesh: print the network of a "
                 "config file (FILE[:ARG]) with per-layer parameter shapes and the total")
  p.add_argument("--runtime", action="store_true", help="instead of a mesh: print the runtime "
                 "(jax version and devices, XLA_FLAGS, whether malloc is tuned for the CPU)")
  p.set_defaults(run=cmd_info, allow_unknown=True)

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

  p = sub.add_parser("features", parents=[common], help="compute the network's input volume",
                     description="Compute the five feature channels (sdf, k1, k2, lsd, density) "
                     "and the mask on an N³ grid and write them as .npz.")
  p.add_argument("mesh")
  p.add_argument("-o", "--output", required=True, help="output .npz")
  p.add_argument("--resolution", type=int, default=88, help="grid size N (default 88)")
  p.set_defaults(run=cmd_features)

  p = sub.add_parser("show", help="draw the cross-sections of a feature volume",
                     description="Draw every channel of a feature volume (.npz) side by side.")
  p.add_argument("volume", help=".npz written by `jaxskel features`")
  p.add_argument("--axis", choices=("x", "y", "z"), default="z")
  p.add_argument("--slice", type=int, default=None, help="slice index (default: the middle of "
                 "the shape)")
  p.add_argument("-o", "--output", required=True, help="output .png")
  p.set_defaults(run=cmd_show)

  p = sub.add_parser("predict", parents=[common], help="predict a skeleton for meshes",
                     description="Predict an animation skeleton for each mesh.")
  p.add_argument("meshes", nargs="+", metavar="MESH")
  p.add_argument("-o", "--output", required=True, help="output .glb, .json, .txt or .bvh "
                 "(or a folder for several meshes)")
  p.add_argument("--checkpoint", default=None, help="a training workdir, its checkpoints folder "
                 "or an exported model (default: the model shipped with jaxskel)")
  p.add_argument("--control", type=float, default=None, help="granularity in [0, 1] (default "
                 "0.02): larger values give coarser skeletons")
  p.add_argument("--format", default="glb", help="output format for several meshes "
                 "(glb, json, txt, bvh)")
  p.add_argument("--save-volumes", default=None, metavar="X.npz", help="also keep the joint "
                 "and bone probability maps and the input channels")
  p.add_argument("--resolution", type=int, default=None, help=argparse.SUPPRESS)
  p.add_argument("--timings", action="store_true", help="print the seconds of each stage")
  p.set_defaults(run=cmd_predict)

  p = sub.add_parser("data", help="make and build training data",
                     description="Generate characters, build datasets, print their statistics.")
  dsub = p.add_subparsers(dest="data_command", metavar="SUBCOMMAND", parser_class=_Parser)
  dsub.required = True
  q = dsub.add_parser("procedural", help="procedural rigged creatures")
  q.add_argument("-n", type=int, required=True, help="number of characters")
  q.add_argument("--seed", type=int, default=0)
  q.add_argument("--category", default=None)
  q.add_argument("-o", "--output", required=True, help="output folder")
  q.set_defaults(run=cmd_data_procedural)
  q = dsub.add_parser("makehuman", help="MakeHuman bodies with artist rigs (MPFB2, CC0)")
  q.add_argument("-n", type=int, required=True, help="number of bodies")
  q.add_argument("--seed", type=int, default=0)
  q.add_argument("--rig", default=None, help="one rig (default: all)")
  q.add_argument("-o", "--output", required=True, help="output folder")
  q.set_defaults(run=cmd_data_makehuman)
  q = dsub.add_parser("build", help="compute features and skeleton records into shards")
  q.add_argument("--source", required=True, choices=("procedural", "makehuman", "rignet", "gltf",
                                                     "folder"))
  q.add_argument("dirs", nargs="*", metavar="DIR", help="input folders (procedural/makehuman: "
                 "generated files; rignet: RigNet layout; gltf: skinned .glb/.gltf files, "
                 "searched recursively, split by skeleton template)")
  q.add_argument("-n", type=int, default=None, help="procedural/makehuman: generate N in-process")
  q.add_argument("--seed", type=int, default=0)
  q.add_argument("--category", default=None)
  q.add_argument("--rig", default=None)
  q.add_argument("--out", required=True, help="dataset folder (resumes when it exists)")
  q.add_argument("--resolution", type=int, default=88)
  q.add_argument("--workers", type=int, default=1)
  q.add_argument("--augment", type=int, default=5, help="variants per training character")
  q.add_argument("--max-joints", type=int, default=192)
  q.add_argument("--split", type=_fractions, default=(0.8, 0.1, 0.1), metavar="TR,VA,TE",
                 help="train/val/test fractions by identity (default 0.8,0.1,0.1)")
  q.add_argument("--split-by", choices=("identity", "template"), default="identity",
                 help="folder sources: split by character identity or by skeleton template "
                 "(gltf sources always split by template)")
  q.add_argument("--coarse", type=int, default=0, help="coarsened-rig copies per training record "
                 "(same shape, joints of the thinnest parts removed: teaches the granularity)")
  q.set_defaults(run=cmd_data_build)
  q = dsub.add_parser("gallery", help="a PNG with one procedural character per category")
  q.add_argument("-o", "--output", required=True, help="output .png")
  q.add_argument("--seed", type=int, default=0)
  q.add_argument("--makehuman", action="store_true", help="add a MakeHuman body (downloads the "
                 "anny wheel once)")
  q.set_defaults(run=cmd_data_gallery)
  q = dsub.add_parser("stats", help="counts per split, category and source; joint histogram")
  q.add_argument("dir")
  q.add_argument("--png", default=None, help="write the joint-count histogram here")
  q.set_defaults(run=cmd_data_stats)
  q = dsub.add_parser("export", help="write a split's characters as NAME.obj + NAME_rig.txt "
                      "(for `jaxskel evaluate --data`)",
                      description="Regenerate the original characters of one split of a built "
                      "dataset (procedural, MakeHuman; folder sources are copied from their "
                      "recorded path) as NAME.obj + NAME_rig.txt.")
  q.add_argument("dir", metavar="DATASET_DIR")
  q.add_argument("--split", default="test", choices=("train", "val", "test"))
  q.add_argument("-o", "--output", required=True, help="output folder")
  q.add_argument("--limit", type=int, default=None, metavar="N",
                 help="only the first N characters (by name)")
  q.set_defaults(run=cmd_data_export)

  p = sub.add_parser("evaluate", parents=[common], help="compare predicted and reference "
                     "skeletons (the paper's metrics)", description="Evaluate every NAME.obj + "
                     "NAME_rig.txt in --data against predictions (a model, NAME.json files or "
                     "a learning-free baseline).")
  p.add_argument("--data", required=True, help="folder of NAME.obj + NAME_rig.txt")
  g = p.add_mutually_exclusive_group(required=True)
  g.add_argument("--checkpoint", help="predict with this model: a training workdir, its "
                 "checkpoints folder or an exported model ('default': the shipped model)")
  g.add_argument("--pred", help="folder of NAME.json predictions")
  g.add_argument("--baseline", choices=("geometric",), help="a learning-free baseline: "
                 "'geometric' (mesh-contraction curve skeleton made a tree, jaxskel.baselines)")
  p.add_argument("--control", type=float, default=None)
  p.add_argument("--mst-cost", choices=("bone", "euclidean"), default=None,
                 help="with --checkpoint: the MST edge cost, bone (-sum log P_bone, the paper; "
                 "default) or euclidean (the supplementary ablation)")
  p.add_argument("--no-symmetry", action="store_true", help="with --checkpoint: no symmetry "
                 "averaging of the probability maps")
  p.add_argument("--limit", type=int, default=None, metavar="N",
                 help="only the first N characters (sorted by name)")
  p.add_argument("--save-pred", default=None, metavar="DIR", help="also write each predicted "
                 "skeleton as DIR/NAME.json (reusable with --pred)")
  p.add_argument("--label", default=None, help="row label of the printed table")
  p.add_argument("-o", "--output", required=True, help="per-model CSV")
  p.set_defaults(run=cmd_evaluate)

  p = sub.add_parser("train", help="train a model", description="Train (or resume) a model. "
                     "Override any config field with --cfg.KEY=VALUE.")
  p.add_argument("--config", required=True, help="config file, FILE[:ARG]")
  p.add_argument("--workdir", required=True)
  p.add_argument("--host-devices", type=int, default=None, metavar="N",
                 help="split the CPU into N XLA devices and train data-parallel over them "
                 "(2 on a 2-core machine trained 1.1-1.3x faster; the batch must divide by N)")
  p.add_argument("--distributed", action="store_true", help="call jax.distributed.initialize() "
                 "first (multi-host)")
  p.set_defaults(run=cmd_train, allow_unknown=True)

  p = sub.add_parser("sweep", help="run a sweep of configs", description="Run every point of a "
                     "sweep (FILE:SWEEP[@ARG]) under WORKDIR/NAME, resumably, then write a table.")
  p.add_argument("sweep")
  p.add_argument("--workdir", required=True)
  p.add_argument("--parallel", type=int, default=1)
  p.set_defaults(run=cmd_sweep, allow_unknown=True)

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

  p = sub.add_parser("export-model", help="write a trained model as a self-contained folder",
                     description="Parameters + batch statistics of a checkpoint (the best by "
                     "validation loss unless --step) with its config and a data card, in the "
                     "form `--checkpoint` and the shipped default model use.")
  p.add_argument("checkpoint", help="a training workdir or its checkpoints folder")
  p.add_argument("-o", "--output", required=True, help="output folder")
  p.add_argument("--card", default=None, help="JSON file with the data card")
  p.add_argument("--step", type=int, default=None)
  p.add_argument("--state", action="store_true", help="write the whole train state (params, "
                 "batch statistics, optimizer state; the latest checkpoint unless --step) as a "
                 "checkpoints folder that --cfg.train.resume_from continues from, e.g. on "
                 "another machine (commit it to carry a run)")
  p.set_defaults(run=cmd_export_model)

  p = sub.add_parser("tune", parents=[common], help="grid-search soft-NMS σ and threshold, the "
                     "granularity and the density bandwidth on held-out characters",
                     description="Tune the post-processing on every NAME.obj + NAME_rig.txt in "
                     "--data (e.g. a validation split exported with `jaxskel data export`); "
                     "writes OUT.csv and OUT.md with the mean metrics of every grid point.")
  p.add_argument("--data", required=True, help="folder of NAME.obj + NAME_rig.txt")
  p.add_argument("--checkpoint", default="default",
                 help="a training workdir or exported model (default: the shipped model)")
  p.add_argument("-o", "--output", required=True, help="output .csv (a .md is written beside)")
  p.add_argument("--sigmas", type=_floats, default=None,
                 help="soft-NMS σ values in voxels, comma-separated (default 2.5,3.5,4.5,6)")
  p.add_argument("--thresholds", type=_floats, default=None,
                 help="soft-NMS stop thresholds (default 0.005,0.013,0.03,0.06)")
  p.add_argument("--controls", type=_floats, default=None,
                 help="granularities in [0, 1] (default 0,0.02,0.05,0.1)")
  p.add_argument("--bandwidths", type=_floats, default=None,
                 help="vertex-density bandwidths in mean edge lengths; each recomputes the "
                 "features (default 10, the paper's)")
  p.add_argument("--metric", default="cd_joint", help="the metric that picks the best point")
  p.add_argument("--limit", type=int, default=None, help="the first N characters only")
  p.set_defaults(run=cmd_tune)
  return parser




def enable_compilation_cache() -> None:
  """XLA programs (the feature kernels, the network) are compiled once per machine, not once per
  process: a persistent cache under ``$JAXSKEL_CACHE/jax`` (default ``~/.cache/jaxskel/jax``)."""
  import jax

  if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    return
  base = os.environ.get("JAXSKEL_CACHE") or os.path.join(os.path.expanduser("~"), ".cache",
                                                          "jaxskel")
  try:
    os.makedirs(os.path.join(base, "jax"), exist_ok=True)
  except OSError:
    return  # a read-only home: run without the cache
  jax.config.update("jax_compilation_cache_dir", os.path.join(base, "jax"))
  jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
  jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


def set_host_devices(n: int) -> None:
  """Split the CPU into `n` XLA devices (data parallel over them).  On a small CPU one XLA
  device keeps about one core busy in the training step; 2 devices on 2 cores trained the
  default model 1.1-1.3x faster (BUILD_NOTES.md).  Must run before jax initialises its backend."""
  if n < 1:
    raise JaxskelError(f"--host-devices {n}: must be at least 1")
  flag = f"--xla_force_host_platform_device_count={n}"
  flags = [f for f in os.environ.get("XLA_FLAGS", "").split()
           if not f.startswith("--xla_force_host_platform_device_count")]
  os.environ["XLA_FLAGS"] = " ".join(flags + [flag])
  if "jax" in sys.modules:
    import jax

    if jax.device_count() != n and jax.devices()[0].platform == "cpu":
      raise JaxskelError("--host-devices must be given before jax starts (use the CLI, or set "
                         f"XLA_FLAGS={flag})")


def reexec_command(environ=None, orig_argv=None, executable=None, platform=None, libc=None):
  """(executable, argv, env) to re-execute this `jaxskel` process with the glibc malloc settings
  of `jaxskel.runtime.CPU_GLIBC_TUNABLES` (they only take effect at process start), or None when
  they are already set, JAXSKEL_MALLOC=system opts out, or this is not Linux with glibc."""
  import platform as _platform

  from jaxskel.runtime import cpu_malloc_tuned, cpu_process_env
  environ = os.environ if environ is None else environ
  orig_argv = getattr(sys, "orig_argv", None) if orig_argv is None else orig_argv
  platform = sys.platform if platform is None else platform
  libc = _platform.libc_ver()[0] if libc is None else libc
  if (platform != "linux" or libc != "glibc" or not orig_argv
      or environ.get("JAXSKEL_MALLOC", "tuned") == "system" or cpu_malloc_tuned(environ)):
    return None
  return (executable or sys.executable), list(orig_argv), cpu_process_env(environ)


_INPUT_ARGS = ("mesh", "meshes", "input", "skeleton", "volume", "card", "config", "model",
               "sweep", "checkpoint", "data", "dir", "pred")


def _input_files(args) -> list[str]:
  """Every file the parsed command reads directly (for `jaxskel.io.atomic.protect`): the
  positional inputs, config files (FILE[:ARG]) and the model.json of a model folder."""
  out = []
  for name in _INPUT_ARGS:
    value = getattr(args, name, None)
    for v in value if isinstance(value, (list, tuple)) else [value]:
      if not isinstance(v, str) or not v:
        continue
      if os.path.isdir(v):
        out.append(os.path.join(v, "model.json"))
      elif os.path.isfile(v):
        out.append(v)
      elif ":" in v:
        out.append(v.rsplit(":", 1)[0].split("@")[0])
  return [p for p in out if os.path.isfile(p)]


def _primary_input(args) -> str | None:
  for name in _INPUT_ARGS:
    value = getattr(args, name, None)
    if isinstance(value, (list, tuple)):
      value = value[0] if value else None
    if isinstance(value, str) and value:
      return value
  return None


class _Warnings:
  """Collects Python warnings (numpy's RuntimeWarnings, library UserWarnings) during a command
  instead of letting Python print them with file names and source lines: each distinct one
  becomes a single ``jaxskel: warning: ...`` line when the command succeeds (a failing command
  prints its one error line only)."""

  def __init__(self):
    self.seen: dict[tuple[str, str], int] = {}

  def __enter__(self):
    import warnings

    self._ctx = warnings.catch_warnings()  # the filters stay as they are (libraries' own too)
    self._ctx.__enter__()
    warnings.showwarning = self._show
    return self

  def _show(self, message, category, filename, lineno, file=None, line=None):
    text = " ".join(str(message).split())
    if issubclass(category, RuntimeWarning) and "encountered" in text:
      text = f"numerical problem: {text} (extreme or degenerate input values)"
    elif not (category.__module__ or "").startswith("jaxskel"):
      text = f"{category.__name__}: {text}"
    key = (category.__name__, text)
    self.seen[key] = self.seen.get(key, 0) + 1

  def __exit__(self, *exc):
    self._ctx.__exit__(*exc)
    return False

  def print(self, where: str | None) -> None:
    prefix = f"{where}: " if where else ""
    for (_, text), n in self.seen.items():
      print(f"jaxskel: warning: {prefix}{text}" + (f" ({n} times)" if n > 1 else ""),
            file=sys.stderr)


def _quiet_absl() -> None:
  """absl (orbax's logging) prints nothing below ERROR on stderr."""
  import logging

  logging.getLogger("absl").setLevel(logging.ERROR)
  try:
    from absl import logging as absl_logging

    absl_logging.set_verbosity(absl_logging.ERROR)
    absl_logging.set_stderrthreshold("error")
  except ImportError:
    pass


def _out_of_memory(e: BaseException) -> bool:
  return isinstance(e, MemoryError) or (
      type(e).__name__ in ("XlaRuntimeError", "JaxRuntimeError") and "RESOURCE_EXHAUSTED" in
      str(e))


def main(argv: Sequence[str] | None = None) -> int:
  if argv is None:  # the `jaxskel` program itself (not a call from Python): tune malloc first
    cmd = reexec_command()
    if cmd is not None:
      try:
        os.execve(*cmd)
      except OSError:
        pass  # run with the system settings
  from jaxskel.io import atomic

  parser = build_parser()
  args = None
  caught = _Warnings()
  _working_on(None)
  try:
    args, unknown = parser.parse_known_args(argv)
    if unknown and not getattr(args, "allow_unknown", False):
      parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    args.unknown = unknown
    _quiet_absl()
    if getattr(args, "host_devices", None):
      set_host_devices(args.host_devices)  # before jax creates its CPU client
    if args.command not in ("info", "convert", "bind"):
      from jaxskel.runtime import configure_cpu
      configure_cpu()  # before jax starts its CPU client
      enable_compilation_cache()
    with caught, atomic.protected_inputs(_input_files(args)):
      rc = int(args.run(args) or 0)
    caught.print(_CURRENT[0] or _primary_input(args))
    return rc
  except SystemExit as e:
    return int(e.code or 0) if not isinstance(e.code, str) else _fail(e.code)
  except JaxskelError as e:
    return _fail(str(e))
  except KeyboardInterrupt:
    print("jaxskel: interrupted", file=sys.stderr)
    return 130
  except Exception as e:  # the last line of defence: no traceback unless asked for
    # (MemoryError is an Exception too)
    if _out_of_memory(e):
      where = _CURRENT[0] or (_primary_input(args) if args is not None else None)
      return _fail(f"{where + ': ' if where else ''}out of memory (try a lower --resolution, "
                   "a smaller mesh or a smaller --max-faces)")
    if os.environ.get("JAXSKEL_DEBUG"):
      raise
    first = str(e).splitlines()[0] if str(e) else ""
    print(f"jaxskel: internal error: {type(e).__name__}: {first} "
          "(set JAXSKEL_DEBUG=1 for the traceback; please report it)", file=sys.stderr)
    return 1
  finally:
    _working_on(None)


def entry() -> None:
  sys.exit(main())


if __name__ == "__main__":
  entry()
