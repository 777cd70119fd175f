"""Mesh statistics for reports (`jaxskel info`): size, connectivity, watertightness, bounds, area
and volume, computed by trimesh on the mesh exactly as given (no merging, no repairs)."""

from __future__ import annotations

import numpy as np


def mesh_stats(vertices: np.ndarray, faces: np.ndarray) -> dict:
  """The report of a triangle mesh (vertices N × 3, faces M × 3 indices), as plain Python values.

  vertices, faces: the counts.  components: connected pieces of the referenced vertices (faces
  sharing a vertex are connected).  watertight: every edge is shared by exactly two faces that
  traverse it in opposite directions (closed and consistently wound; trimesh's `is_watertight`
  and `is_winding_consistent`).  boundary_edges / non_manifold_edges: edges of one face / of more
  than two.  unreferenced_vertices: vertices no face uses.  bounds_min, bounds_max, extent: the
  axis-aligned box of every vertex, referenced or not.  surface_area: the sum of the triangle
  areas.  volume (watertight meshes only): the enclosed signed volume (negative when the faces
  wind inwards)."""
  import trimesh

  vertices = np.asarray(vertices, dtype=np.float64)
  faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
  mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False, validate=False)
  referenced = mesh.referenced_vertices
  components = trimesh.graph.connected_components(mesh.edges, nodes=np.flatnonzero(referenced),
                                                  engine="scipy")
  counts = np.bincount(mesh.edges_unique_inverse, minlength=len(mesh.edges_unique))
  watertight = bool(mesh.is_watertight and mesh.is_winding_consistent)
  # trimesh's `bounds` leaves unreferenced vertices out; the report covers every vertex
  lo, hi = vertices.min(0), vertices.max(0)
  stats = {
      "vertices": len(vertices), "faces": len(faces), "components": len(components),
      "watertight": watertight, "boundary_edges": int(np.sum(counts == 1)),
      "non_manifold_edges": int(np.sum(counts > 2)),
      "unreferenced_vertices": int(len(vertices) - referenced.sum()),
      "bounds_min": lo.tolist(), "bounds_max": hi.tolist(), "extent": (hi - lo).tolist(),
      "surface_area": float(mesh.area),
  }
  if watertight:
    with np.errstate(divide="ignore", invalid="ignore"):  # (its centre of mass, unused, divides
      stats["volume"] = float(mesh.volume)                # by the volume: 0 for a flat mesh)
  return stats
