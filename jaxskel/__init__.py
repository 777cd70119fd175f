"""jaxskel: animation skeletons for 3D character meshes from volumetric hourglass networks.

The public API, for scripts and notebooks (``import jaxskel as jsk``)::

    mesh = jsk.load_mesh("character.glb")          # Mesh(vertices, faces)
    normalised, transform = jsk.normalize(mesh.vertices)
    rig = jsk.import_rig("character.glb", clean=True)
"""

__version__ = "0.1.0"

from jaxskel.errors import InputError, JaxskelError
from jaxskel.io import (LoadConfig, Mesh, Rig, Skeleton, Transform, load_mesh, normalize,
                        import_rig, read_rig_info, save_mesh, write_rig_info)
