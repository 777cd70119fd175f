"""Input features: a normalised mesh on a regular grid (Xu et al. 2019, "Input Shape
Representation").

    volume = extract(mesh.vertices, mesh.faces, cfg=FeatureConfig(resolution=88))
    volume.channels        # (5, N, N, N) float32: sdf, k1, k2, lsd, density
    volume.mask            # (N, N, N) bool: surface or interior voxels
    save_volume("x.npz", volume); volume = load_volume("x.npz")

Each channel is also a function of its own: `signed_distance`, `principal_curvatures`,
`shape_diameter`, `vertex_density` (see their modules for the methods).
"""

from jaxskel.features.density import density_bandwidth, vertex_density
from jaxskel.features.extract import extract, extract_timed, numpy_rng, prepare_mesh
from jaxskel.features.lsd import embree_available, shape_diameter
from jaxskel.features.sdf import DistanceField, signed_distance, winding_vote
from jaxskel.features.surface import (SurfaceSamples, mean_edge_length, principal_curvatures,
                                      sample_surface, surface_voxels)
from jaxskel.features.volume import (CHANNEL_UNITS, CHANNELS, FeatureConfig, FeatureVolume,
                                     FeatureWarning, Grid, grid_for, load_volume, save_volume)

__all__ = [
    "CHANNELS", "CHANNEL_UNITS", "DistanceField", "FeatureConfig", "FeatureVolume",
    "FeatureWarning", "Grid", "SurfaceSamples", "density_bandwidth", "embree_available", "extract",
    "extract_timed", "grid_for", "load_volume", "mean_edge_length", "numpy_rng", "prepare_mesh",
    "principal_curvatures", "sample_surface", "save_volume", "shape_diameter", "signed_distance",
    "surface_voxels", "vertex_density", "winding_vote",
]
