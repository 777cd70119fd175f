"""jaxskel: animation skeletons for 3D character meshes from volumetric hourglass networks.

The public API, for scripts and notebooks (``import jaxskel as jsk``)::

    mesh = jsk.load_mesh("character.glb")                  # Mesh(vertices, faces)
    model = jsk.load_model(jsk.default_model_path())       # the shipped model (or a workdir)
    pred = jsk.predict(mesh, model=model)                  # skeleton in the mesh's coordinates,
                                                           # at the model's granularity ("auto")
    pred2 = jsk.predict(mesh, model=model, control=0.1, reuse=pred)   # reruns only what the
                                                           # granularity changes
    jsk.save_skeleton(pred.skeleton, "out.glb", mesh=mesh) # .glb / .json / .bvh / .txt
    jsk.plot_cross_sections(pred.volume, axis="z", out_path="channels.png")
    row = jsk.evaluate(pred.skeleton, reference, mesh)     # the paper's metrics, in %

Every module (numpy and the I/O too, jax, the network, matplotlib) loads on first use of a name
that needs it, so ``import jaxskel`` stays fast: the ``jaxskel`` command imports this package
before it re-executes itself with the tuned malloc (`jaxskel.runtime`), and everything imported
before that would be imported twice.
"""

__version__ = "0.1.0"

from jaxskel.errors import InputError, JaxskelError

# name → (module, attribute): resolved lazily by __getattr__ (PEP 562).
_LAZY = {
    **{name: ("jaxskel.io", name) for name in (
        "LoadConfig", "Mesh", "Rig", "Skeleton", "Transform", "load_mesh", "normalize",
        "import_rig", "read_rig_info", "save_mesh", "write_rig_info")},
    "FeatureConfig": ("jaxskel.features", "FeatureConfig"),
    "FeatureVolume": ("jaxskel.features", "FeatureVolume"),
    "extract_features": ("jaxskel.features", "extract"),
    "load_volume": ("jaxskel.features", "load_volume"),
    "save_volume": ("jaxskel.features", "save_volume"),
    "ModelConfig": ("jaxskel.experiment", "ModelConfig"),
    "configure_cpu": ("jaxskel.runtime", "configure_cpu"),
    "PredictConfig": ("jaxskel.postprocess", "PredictConfig"),
    "Prediction": ("jaxskel.inference", "Prediction"),
    "LoadedModel": ("jaxskel.inference", "LoadedModel"),
    "load_model": ("jaxskel.inference", "load_model"),
    "default_model_path": ("jaxskel.inference", "default_model_path"),
    "predict": ("jaxskel.inference", "predict"),
    "model_config": ("jaxskel.inference", "model_config"),
    "encode": ("jaxskel.inference", "encode"),
    "probability_maps": ("jaxskel.inference", "probability_maps"),
    "skeleton_from_maps": ("jaxskel.postprocess", "skeleton_from_maps"),
    "NMSConfig": ("jaxskel.nms", "NMSConfig"),
    "soft_nms": ("jaxskel.nms", "soft_nms_jit"),
    "MSTConfig": ("jaxskel.mst", "MSTConfig"),
    "evaluate": ("jaxskel.metrics", "evaluate"),
    "mean_table": ("jaxskel.metrics", "mean_table"),
    "read_per_character": ("jaxskel.tune", "read_per_character"),
    "paired_difference": ("jaxskel.tune", "paired"),
    "METRIC_COLUMNS": ("jaxskel.metrics", "COLUMNS"),
    "plot_cross_sections": ("jaxskel.plotting", "plot_cross_sections"),
    "plot_probability_sections": ("jaxskel.plotting", "plot_probability_sections"),
    "draw_rig": ("jaxskel.render", "draw_rig"),
    "save_skeleton": ("jaxskel.rigging", "save_skeleton"),
    "read_skeleton": ("jaxskel.io.export", "read_skeleton"),
    "read_metrics": ("jaxskel.train.metrics_log", "read_metrics"),
    "read_sweep_results": ("jaxskel.sweep", "read_results"),
    "capsule_humanoid": ("jaxskel.examples", "capsule_humanoid"),
    "procedural_character": ("jaxskel.data.procedural", "generate"),
}

__all__ = ["InputError", "JaxskelError", *_LAZY]


def __getattr__(name):
  if name in _LAZY:
    import importlib

    module, attr = _LAZY[name]
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value
  raise AttributeError(f"module 'jaxskel' has no attribute {name!r}")


def __dir__():
  return sorted(set(globals()) | set(_LAZY))
