"""Experiment configs, one file each (``jaxskel train --config experiments/configs/cpu.py``):
``get_config(arg)`` returns a `jaxskel.experiment.ExperimentConfig`; sweeps sit beside it.
`jaxskel.config` loads a config by its path, so a file here needs nothing but
`jaxskel.experiment` (no jax), and ``import experiments.configs.cpu`` works from the repository
root too."""
