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
from jaxskel.errors import JaxskelError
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


def tune(characters: Iterable[tuple[str, Mesh, Skeleton]], *, model: predict.LoadedModel,
         grid: TuneGrid = TuneGrid(),
         base: postprocess.PredictConfig = postprocess.PredictConfig(),
         log: Callable[[str], None] | None = None) -> list[dict]:
  """Mean metrics over `characters` ((name, mesh, reference skeleton) triples) for every grid
  point.  Returns rows {bandwidth, control, sigma, threshold, depth_scale, refine, joints (mean
  predicted count), *metrics.COLUMNS}, in grid order."""
  from jaxskel import features

  log = log or (lambda m: None)
  per_point: dict[tuple, list[dict]] = {}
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
          per_point.setdefault((bw, c, s, t, k, r), []).append({**m, "joints": sk.num_joints})
    log(f"{name}: done ({count})")
  if not per_point:
    raise JaxskelError("tune: no characters")
  rows = []
  for bw, c, s, t, k, r in itertools.product(grid.bandwidths, grid.controls, grid.sigmas,
                                             grid.thresholds, grid.depth_scales, grid.refines):
    rs = per_point[(bw, c, s, t, k, r)]
    rows.append({"bandwidth": bw, "control": c, "sigma": s, "threshold": t, "depth_scale": k,
                 "refine": r,
                 "joints": float(np.mean([r["joints"] for r in rs])),
                 **{k: float(np.mean([r[k] for r in rs])) for k in metrics.COLUMNS},
                 "characters": len(rs)})
  return rows


def best_row(rows: list[dict], *, metric: str = "cd_joint") -> dict:
  """The row with the lowest `metric` (distances) or the highest (match rates, IoU...)."""
  if metric not in metrics.COLUMNS:
    raise JaxskelError(f"tune: unknown metric {metric!r}; one of {', '.join(metrics.COLUMNS)}")
  lower = metric.startswith("cd_")
  return (min if lower else max)(rows, key=lambda r: r[metric])


def write_table(rows: list[dict], path: str | os.PathLike) -> str:
  """CSV at `path` and the Markdown table beside it (``.md``); returns the Markdown."""
  from jaxskel.io import atomic

  path = os.fspath(path)
  head = list(rows[0])
  buf = io.StringIO()
  w = csv.DictWriter(buf, fieldnames=head)
  w.writeheader()
  w.writerows([{k: (round(v, 5) if isinstance(v, float) else v) for k, v in r.items()}
               for r in rows])
  atomic.write_text(path, buf.getvalue())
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
