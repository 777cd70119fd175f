"""`jaxskel.io.stats.mesh_stats` (what `jaxskel info` reports) on meshes whose numbers are known
exactly: a 1 × 2 × 3 box, the same box open, wound inwards, twice, with a stray vertex, with a
repeated face and with a fin, two tetrahedra sharing one vertex, a doubled triangle."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from jaxskel.io.stats import mesh_stats


def box():
  """The box [-0.5, 0.5] × [-1, 1] × [-1.5, 1.5], wound outwards; its first two faces are the
  x = -0.5 side (area 2 × 3)."""
  v = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-1.0, 1.0) for z in (-1.5, 1.5)])
  f = np.array([[1, 3, 0], [0, 3, 2], [4, 1, 0], [2, 4, 0], [1, 7, 3], [5, 1, 4], [5, 7, 1],
                [3, 7, 2], [6, 4, 2], [2, 7, 6], [6, 5, 4], [7, 5, 6]])
  return v, f


def tetra_pair():
  v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1]],
               dtype=np.float64)
  f = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2],     # wound inwards: -1/6
                [0, 4, 5], [0, 5, 6], [0, 6, 4], [4, 6, 5]])    # wound outwards: +1/6
  return v, f


V, F = box()
SQRT3 = np.sqrt(3.0)
CASES = {  # name: (vertices, faces, expected values; "volume" None: not watertight, no volume)
    "box": (V, F, dict(components=1, watertight=True, boundary_edges=0, non_manifold_edges=0,
                       unreferenced_vertices=0, surface_area=22.0, volume=6.0)),
    "open box": (V, F[2:], dict(components=1, watertight=False, boundary_edges=4,
                                non_manifold_edges=0, surface_area=22.0 - 6.0,
                                volume=None)),
    "inverted box": (V, F[:, ::-1], dict(watertight=True, surface_area=22.0, volume=-6.0)),
    "two boxes": (np.concatenate([V, V + 5]), np.concatenate([F, F + 8]),
                  dict(vertices=16, faces=24, components=2, watertight=True, surface_area=44.0,
                       volume=12.0, bounds_min=[-0.5, -1.0, -1.5], bounds_max=[5.5, 6.0, 6.5],
                       extent=[6.0, 7.0, 8.0])),
    "stray vertex": (np.concatenate([V, [[9.0, 9.0, 9.0]]]), F,
                     dict(vertices=9, components=1, unreferenced_vertices=1, watertight=True,
                          volume=6.0, bounds_max=[9.0, 9.0, 9.0])),
    "repeated face": (V, np.concatenate([F, F[:1]]),
                      dict(watertight=False, boundary_edges=0, non_manifold_edges=3,
                           volume=None)),
    "fin": (np.concatenate([V, [[V[F[0, 0], 0], V[F[0, 0], 1], 9.0]]]),
            np.concatenate([F, [[F[0, 0], F[0, 1], 8]]]),
            dict(components=1, watertight=False, boundary_edges=2, non_manifold_edges=1,
                 volume=None)),
    "tetrahedra sharing a vertex": (*tetra_pair(), dict(
        components=1, watertight=True, boundary_edges=0, surface_area=2 * (1.5 + SQRT3 / 2),
        volume=0.0)),
    "doubled triangle": (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=np.float64),
                         np.array([[0, 1, 2], [0, 2, 1]]),
                         dict(components=1, watertight=True, surface_area=1.0, volume=0.0)),
}


@pytest.mark.parametrize("name", list(CASES))
def test_mesh_stats_known_values(name):
  vertices, faces, expected = CASES[name]
  with warnings.catch_warnings():
    warnings.simplefilter("error")  # no numpy warnings, even for the zero volumes
    stats = mesh_stats(vertices, faces)
  keys = {"vertices", "faces", "components", "watertight", "boundary_edges",
          "non_manifold_edges", "unreferenced_vertices", "bounds_min", "bounds_max", "extent",
          "surface_area"}
  assert set(stats) == keys | ({"volume"} if stats["watertight"] else set())
  assert stats["vertices"] == len(vertices) and stats["faces"] == len(faces)
  assert stats["bounds_min"] == vertices.min(0).tolist()
  assert stats["extent"] == (vertices.max(0) - vertices.min(0)).tolist()
  for key, value in expected.items():
    if key == "volume" and value is None:
      assert "volume" not in stats
    elif isinstance(value, float):
      assert stats[key] == pytest.approx(value, rel=1e-12, abs=1e-12), key
    else:
      assert stats[key] == value, key
  assert all(type(v) in (int, bool, float, list) for v in stats.values())  # JSON-ready


def test_the_fins_area():
  vertices, faces, _ = CASES["fin"]
  a, b, c = vertices[faces[-1]]
  fin = 0.5 * np.linalg.norm(np.cross(b - a, c - a))
  assert mesh_stats(vertices, faces)["surface_area"] == pytest.approx(22.0 + fin, rel=1e-12)
