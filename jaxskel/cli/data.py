"""The ``jaxskel data`` commands: generate procedural and MakeHuman characters, build datasets,
print their statistics, draw a gallery, export a split.  Each parses its arguments and calls
`jaxskel.data`."""

from __future__ import annotations

import os
import sys

import numpy as np

from jaxskel.cli.common import IMAGE_FORMATS, Parser, check_out, fractions
from jaxskel.errors import InputError, JaxskelError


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


def cmd_data_stats(args) -> int:
  from jaxskel.data import dataset

  if args.png:
    check_out(args.png, (".png",), "histogram")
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

  check_out(args.output, IMAGE_FORMATS, "picture")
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


def add_data(sub, common) -> None:
  p = sub.add_parser("data", help="make and build training data",
                     description="Generate characters, build datasets, print their statistics.")
  dsub = p.add_subparsers(dest="data_command", metavar="SUBCOMMAND", parser_class=Parser)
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
  q.add_argument("--split", type=fractions, default=(0.8, 0.1, 0.1), metavar="TR,VA,TE",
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


PARSERS = {"data": add_data}
