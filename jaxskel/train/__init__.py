"""Training: the jitted step, the grain pipeline, validation, the metrics log and the loop.

    train.prepare_data(cfg)                        # builds a missing procedural dataset, if asked
    summary = train.fit(cfg, workdir)              # trains, or resumes the run in workdir

The parts, one module each: `step` (the `TrainState`, optimizer, loss, the jitted train and
eval steps, sharding), `pipeline` (dataset sources, sampling weights, the grain pipeline,
validation batches, `prepare_data`), `validation` (losses and skeleton metrics of the
validation set), `metrics_log` (``metrics.jsonl`` and TensorBoard) and `loop` (`fit`, warm
start, resume).  The config classes live in `jaxskel.experiment` (no jax) and are re-exported
here.

Data parallelism: the batch is sharded over every device along a ``data`` mesh axis and the
state is replicated (`jax.sharding`); gradients are all-reduced by XLA's partitioner.  On
several hosts, call `jax.distributed.initialize()` first (``jaxskel train --distributed``): each
process reads its own slice of every global batch.
"""

from __future__ import annotations

from jaxskel.experiment import DataConfig, ExperimentConfig, OptimConfig, TrainConfig
from jaxskel.train.loop import fit, load_warm_start, warm_start
from jaxskel.train.metrics_log import MetricsWriter, read_metrics
from jaxskel.train.pipeline import (MirrorAugment, _AddTargets, check_data, data_dirs,
                                    prepare_data, sampling_weights, select_channels,
                                    split_source, train_dataset, train_iterator, val_batches,
                                    weighted_epoch)
from jaxskel.train.step import (TrainState, abstract_state, batch_targets, create_state,
                                data_mesh, loss_fn, make_eval_step, make_optimizer,
                                make_train_step, replicate, shard_batch, targets_of)
from jaxskel.train.validation import evaluate_val, skeleton_metrics

__all__ = [
    "DataConfig", "ExperimentConfig", "OptimConfig", "TrainConfig", "fit", "load_warm_start",
    "warm_start", "MetricsWriter", "read_metrics", "MirrorAugment", "check_data", "data_dirs",
    "prepare_data", "sampling_weights", "select_channels", "split_source", "train_dataset",
    "train_iterator", "val_batches", "weighted_epoch", "TrainState", "abstract_state",
    "batch_targets", "create_state", "data_mesh", "loss_fn", "make_eval_step", "make_optimizer",
    "make_train_step", "replicate", "shard_batch", "targets_of", "evaluate_val",
    "skeleton_metrics"]
