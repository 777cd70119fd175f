"""Grid search of the post-processing on held-out characters, as the paper tuned it.

The paper chose the soft-NMS σ (4.5 voxels) and threshold (0.013) and the default granularity
(0.02) on its hold-out validation set; `tune` does the same for any model, and measures the
effect of the vertex-density bandwidth (the paper's 10 × mean edge length) on the result.

Work is shared across the grid: per character and bandwidth the features, the symmetry plane,
the encoder activations and the reference shape diameters are computed once; per granularity
the probability maps (symmetrised as `predict` does, `postprocess.symmetrize_maps`) once;
only soft-NMS (compiled once for the whole grid: σ, the depth scale and the threshold are
traced), the MST and the metrics run per (σ, threshold, depth scale), through
`postprocess.skeleton_from_maps` as in `predict`.

    rows = tune(characters, model=model, grid=TuneGrid())
    best = best_row(rows, metric="cd_joint")

`tune_characters` keeps the per-character rows (`summarize` averages them, as `tune` does;
`jaxskel tune --per-character CSV` writes them, `read_per_character` reads them back);
`paired(per_character, {"sigma": 1.25}, {"sigma": 1.5})` is the mean paired difference of two
points with its standard error, what a decision between them needs (docs/LOG.md's rules).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import itertools
import os
import warnings
from typing import Callable, Iterable

import numpy as np

from jaxskel import inference as predict, metrics, postprocess, symmetry
from jaxskel.errors import InputError, JaxskelError
from jaxskel.io.meshes import Mesh
from jaxskel.io.rig import Skeleton


@dataclasses.dataclass(frozen=True)
class TuneGrid:
  """The values tried.  bandwidths: vertex-density bandwidths in mean edge lengths (each value
  recomputes the features; the model was trained with one, normally 10)."""

  sigmas: tuple[float, ...] = (2.5, 3.5, 4.5, 6.0)
  thresholds: tuple[float, ...] = (0.005, 0.013, 0.03, 0.06)
  controls: tuple[float | str, ...] = (0.0, 0.02, 0.05, 0.1)  # "auto" too (model.control_auto)
  bandwidths: tuple[float, ...] = (10.0,)
  depth_scales: tuple[float, ...] = (0.0,)  # `nms.NMSConfig.depth_scale`; 0: constant σ
  refines: tuple[bool, ...] = (False,)  # `nms.NMSConfig.refine`: sub-voxel peaks

  def __post_init__(self):
    for name in ("sigmas", "thresholds", "controls", "bandwidths", "depth_scales", "refines"):
      if not getattr(self, name):
        raise JaxskelError(f"tune: no {name} to try")
    for name in ("sigmas", "thresholds", "bandwidths", "depth_scales"):
      values = getattr(self, name)
      if any(not np.isfinite(v) or v < 0 for v in values):
        raise JaxskelError(f"tune: {name} must be finite and ≥ 0, got {values}")
    try:
      object.__setattr__(self, "controls",
                         tuple(postprocess.check_control(c) for c in self.controls))
    except JaxskelError as e:
      raise JaxskelError(f"tune: {e} (granularities: numbers in [0, 1] or 'auto')") from None
    if any(not isinstance(r, (bool, np.bool_)) for r in self.refines):
      raise JaxskelError(f"tune: refines must be true or false, got {self.refines}")
    object.__setattr__(self, "refines", tuple(bool(r) for r in self.refines))
    if any(s <= 0 for s in self.sigmas) or any(b <= 0 for b in self.bandwidths):
      raise JaxskelError("tune: σ and bandwidths must be > 0")

  @property
  def size(self) -> int:
    return (len(self.sigmas) * len(self.thresholds) * len(self.controls)
            * len(self.bandwidths) * len(self.depth_scales) * len(self.refines))


KEYS = ("bandwidth", "control", "sigma", "threshold", "depth_scale", "refine")


def tune_characters(characters: Iterable[tuple[str, Mesh, Skeleton]], *,
                    model: predict.LoadedModel, grid: TuneGrid = TuneGrid(),
                    base: postprocess.PredictConfig = postprocess.PredictConfig(),
                    log: Callable[[str], None] | None = None) -> list[dict]:
  """Per-character metrics at every grid point: rows {name, bandwidth, control, sigma,
  threshold, depth_scale, refine, joints, ref_joints, *metrics.COLUMNS}, characters in the
  given order, each character's points in grid order.  What `tune` averages, and what a
  paired comparison of two points (`paired`) needs."""
  from jaxskel import features

  log = log or (lambda m: None)
  out: list[dict] = []
  count = 0
  for name, mesh, ref in characters:
    count += 1
    diam = metrics.local_shape_diameter(mesh, ref)
    plane = None
    for bw in grid.bandwidths:
      fcfg = features.FeatureConfig(resolution=model.grid, density_bandwidth_edges=bw)
      volume = features.extract(mesh.vertices, mesh.faces, cfg=fcfg)
      if base.use_symmetry and plane is None:
        normalised = volume.transform.apply(mesh.vertices)
        plane = symmetry.detect(normalised, mesh.faces, cfg=base.symmetry_cfg)
      encoded = predict.encode(model, volume)
      for c in grid.controls:
        jp, bp = predict.probability_maps(model, volume, c, encoded=encoded)
        jp, bp = postprocess.symmetrize_maps(jp, bp, plane=plane, volume=volume)
        for s, t, k, r in itertools.product(grid.sigmas, grid.thresholds, grid.depth_scales,
                                            grid.refines):
          cfg = dataclasses.replace(base, nms=dataclasses.replace(
              base.nms, sigma=s, threshold=t, depth_scale=k, refine=r))
          with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # an empty map: one joint, counted
            sk = postprocess.skeleton_from_maps(jp, bp, volume, plane=plane, cfg=cfg,
                                                centroid_input=mesh.vertices.mean(0))
          m = metrics.evaluate(sk, ref, mesh, ref_diameter=diam)
          out.append({"name": name, "bandwidth": bw, "control": c, "sigma": s, "threshold": t,
                      "depth_scale": k, "refine": r, "joints": sk.num_joints,
                      "ref_joints": ref.num_joints, **{key: m[key] for key in metrics.COLUMNS}})
    log(f"{name}: done ({count})")
  return out


def tune(characters: Iterable[tuple[str, Mesh, Skeleton]], *, model: predict.LoadedModel,
         grid: TuneGrid = TuneGrid(),
         base: postprocess.PredictConfig = postprocess.PredictConfig(),
         log: Callable[[str], None] | None = None) -> list[dict]:
  """Mean metrics over `characters` ((name, mesh, reference skeleton) triples) for every grid
  point.  Returns rows {bandwidth, control, sigma, threshold, depth_scale, refine, joints (mean
  predicted count), *metrics.COLUMNS, ref_joints (the references' mean count), characters},
  in grid order."""
  return summarize(tune_characters(characters, model=model, grid=grid, base=base, log=log),
                   grid=grid)


def summarize(per_character: list[dict], *, grid: TuneGrid) -> list[dict]:
  """`tune`'s rows from `tune_characters`' rows: the mean of each grid point."""
  per_point: dict[tuple, list[dict]] = {}
  for row in per_character:
    per_point.setdefault(tuple(row[k] for k in KEYS), []).append(row)
  if not per_point:
    raise JaxskelError("tune: no characters")
  rows = []
  for bw, c, s, t, k, r in itertools.product(grid.bandwidths, grid.controls, grid.sigmas,
                                             grid.thresholds, grid.depth_scales, grid.refines):
    rs = per_point[(bw, c, s, t, k, r)]
    rows.append({"bandwidth": bw, "control": c, "sigma": s, "threshold": t, "depth_scale": k,
                 "refine": r,
                 "joints": float(np.mean([x["joints"] for x in rs])),
                 **{key: float(np.mean([x[key] for x in rs])) for key in metrics.COLUMNS},
                 "ref_joints": float(np.mean([x["ref_joints"] for x in rs])),
                 "characters": len(rs)})
  return rows


def paired(per_character: list[dict], a: dict, b: dict, *, metric: str = "cd_joint",
           other: list[dict] | None = None) -> dict:
  """Point `a` against point `b` (each a dict of grid values, e.g. {"sigma": 1.25}; keys it
  leaves out must have one value in the rows) over the same characters: {mean_a, mean_b,
  diff (a − b, mean over characters), se (its standard error), better (characters where `a`
  is better: lower for distances, higher for rates), n}.  `other`: `b` is taken from these
  rows instead (another model's `tune_characters` on the same characters)."""
  if metric not in metrics.COLUMNS + ("joints",):
    raise JaxskelError(f"tune: unknown metric {metric!r}; one of {', '.join(metrics.COLUMNS)}")

  def pick(point, rows):
    unknown = set(point) - set(KEYS)
    if unknown:
      raise JaxskelError(f"tune: no grid key {sorted(unknown)[0]!r}; keys: {', '.join(KEYS)}")
    got: dict[str, float] = {}
    for row in rows:
      if all(row[k] == v for k, v in point.items()):
        if row["name"] in got:
          raise JaxskelError(f"tune: point {point} matches several grid points of "
                             f"{row['name']}: name every key that varies")
        got[row["name"]] = float(row[metric])
    return got

  va, vb = pick(a, per_character), pick(b, per_character if other is None else other)
  names = [n for n in va if n in vb]
  if len(names) < 2:
    raise JaxskelError(f"tune: {len(names)} characters at both points; need 2")
  xa, xb = np.array([va[n] for n in names]), np.array([vb[n] for n in names])
  d = xa - xb
  lower = _lower_is_better(metric)
  return {"mean_a": float(xa.mean()), "mean_b": float(xb.mean()), "diff": float(d.mean()),
          "se": float(d.std(ddof=1) / np.sqrt(len(d))),
          "better": int(np.sum(d < 0) if lower else np.sum(d > 0)), "n": len(names)}


def best_row(rows: list[dict], *, metric: str = "cd_joint",
             max_joints_ratio: float | None = None) -> dict:
  """The row with the lowest `metric` (distances) or the highest (match rates, IoU...).
  `max_joints_ratio`: only rows predicting at most that many times the references' mean joint
  count are eligible (a small σ lowers CD-joint by flooding every limb with joints)."""
  if metric not in metrics.COLUMNS:
    raise JaxskelError(f"tune: unknown metric {metric!r}; one of {', '.join(metrics.COLUMNS)}")
  if max_joints_ratio is not None:
    if not max_joints_ratio > 0:
      raise JaxskelError(f"tune: max_joints_ratio must be > 0, got {max_joints_ratio}")
    rows = [r for r in rows if r["joints"] <= max_joints_ratio * r["ref_joints"]]
    if not rows:
      raise JaxskelError(f"tune: no grid point predicts at most {max_joints_ratio:g}× the "
                         "references' joints")
  return (min if _lower_is_better(metric) else max)(rows, key=lambda r: r[metric])


def _lower_is_better(metric: str) -> bool:
  """Distances (``cd_*``) and joint counts are better lower; match rates, IoU... higher."""
  return metric.startswith("cd_") or metric == "joints"


def write_csv(rows: list[dict], path: str | os.PathLike) -> None:
  """The rows as CSV at `path` (floats to 5 decimals), written atomically."""
  from jaxskel.io import atomic

  buf = io.StringIO()
  w = csv.DictWriter(buf, fieldnames=list(rows[0]))
  w.writeheader()
  w.writerows([{k: (round(v, 5) if isinstance(v, float) else v) for k, v in r.items()}
               for r in rows])
  atomic.write_text(os.fspath(path), buf.getvalue())


def read_per_character(path: str | os.PathLike) -> list[dict]:
  """`tune_characters` rows back from the CSV `jaxskel tune --per-character` wrote: numbers
  as floats (granularity ``auto`` kept), ``refine`` as a bool, ``name`` as text."""
  path = os.fspath(path)
  try:
    with open(path, newline="", encoding="utf-8") as f:
      raw = list(csv.DictReader(f))
  except (OSError, UnicodeDecodeError, csv.Error) as e:
    raise InputError(path, f"unreadable ({type(e).__name__})") from None
  need = ("name",) + KEYS + metrics.COLUMNS
  out = []
  for i, r in enumerate(raw, 2):
    if any(r.get(k) in (None, "") for k in need):
      raise InputError(path, f"line {i}: not a per-character row (needs {', '.join(need)})")
    try:
      row = {k: (v if k == "name" else v == "True" if k == "refine" else
                 postprocess.check_control(v) if k == "control" else float(v))
             for k, v in r.items()}
    except (ValueError, JaxskelError):
      raise InputError(path, f"line {i}: a value is not a number") from None
    out.append(row)
  return out


def write_table(rows: list[dict], path: str | os.PathLike) -> str:
  """CSV at `path` and the Markdown table beside it (``.md``); returns the Markdown."""
  from jaxskel.io import atomic

  path = os.fspath(path)
  head = list(rows[0])
  write_csv(rows, path)
  md = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
  md += ["| " + " | ".join(f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k]) for k in head)
         + " |" for r in rows]
  text = "\n".join(md) + "\n"
  atomic.write_text(os.path.splitext(path)[0] + ".md", text)
  return text


def characters_in(folder: str | os.PathLike, *, limit: int | None = None, load_cfg=None
                  ) -> list[tuple[str, Mesh, Skeleton]]:
  """Every ``NAME.obj`` with ``NAME_rig.txt`` beside it in `folder` (sorted by name; the
  first `limit`), loaded: (name, mesh, reference skeleton)."""
  from jaxskel.io import meshes, rig

  out = []
  for name, obj, rig_path in rig.rigged_obj_pairs(folder, limit):
    kw = {} if load_cfg is None else {"cfg": load_cfg}
    out.append((name, meshes.load_mesh(obj, **kw), rig.read_rig_info(rig_path).skeleton))
  return out
