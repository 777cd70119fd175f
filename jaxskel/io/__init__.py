"""Input and output: meshes, rigs (rig_info, glTF skins) and skeleton export."""

from jaxskel.io.meshes import (MESH_FORMATS, LoadConfig, Mesh, Transform, check_mesh, load_mesh,
                               save_mesh,
                               normalize, weld)
from jaxskel.io.rig import (Rig, Skeleton, clean_forest, format_rig_info, parse_rig_info,
                            read_rig_info, write_rig_info)
from jaxskel.io.gltf import read_gltf
from jaxskel.io.rigged import import_rig
