"""The paper's supplementary ablations as sweeps over the paper config.

    jaxskel sweep experiments/configs/ablations.py:modules --workdir W --cfg.data.dir=DATA
    jaxskel sweep experiments/configs/ablations.py:channels --workdir W --cfg.data.dir=DATA
    jaxskel sweep experiments/configs/ablations.py:control --workdir W --cfg.data.dir=DATA

Append ``@runlocal`` to the sweep name (``ablations.py:modules@runlocal``) for the quick form
the test suite runs.  Channel order: 0 sdf, 1 k1, 2 k2, 3 lsd, 4 density (curvature = k1 + k2,
as in the paper's table).
"""

import importlib.util
import os

_spec = importlib.util.spec_from_file_location(
    "jaxskel_config_paper", os.path.join(os.path.dirname(__file__), "paper.py"))
_paper = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_paper)


def get_config(arg=None):
  return _paper.get_config(arg)


def sweep_modules(arg=None):
  """1–4 stacked hourglass modules (supplementary: effect of the number of modules)."""
  for n in (1, 2, 3, 4):
    yield {"model.num_modules": n}


def sweep_channels(arg=None):
  """SDF only; SDF + each other feature; all channels (supplementary: input features).  The
  network's input width (model.in_channels) is set with the channels."""
  for channels in ((0,),
                   (0, 1, 2),         # + curvatures
                   (0, 3),            # + local shape diameter
                   (0, 4),            # + vertex density
                   (0, 1, 2, 3, 4)):
    yield {"data.channels": channels, "model.in_channels": len(channels)}


def sweep_control(arg=None):
  """With and without the granularity input (supplementary: 'no control')."""
  yield {"model.use_control": True}
  yield {"model.use_control": False}
