"""jaxskel's hourglass network against an identical PyTorch reference, timed in the same run.

    python benchmarks/hourglass.py                          # 48³, 64³, 88³; table on stdout
    python benchmarks/hourglass.py --resolution 88 --json bench.json
    python benchmarks/hourglass.py --impl xla --modules 1   # another formulation / a smaller net

For every resolution a fresh subprocess builds the paper's network (4 modules unless --modules)
with one set of random weights (drawn with NumPy from `model.shapes`; BatchNorm statistics and
affine parameters away from (0, 1) so that they matter), copies them into the PyTorch mirror (`benchmarks/torch_hourglass.py`), asserts that the
outputs agree (max |jax - torch| / max |torch| <= 1e-4, inference mode), and then times, with
jax and torch runs interleaved so that both see the same machine load:

  forward     batch 1, inference mode (jax: jitted `model.apply(train=False)`; torch:
              `inference_mode`, channels-last 3D memory, `torch.set_num_threads(2)`);
  train step  forward (training mode: batch statistics, dropout) + a sigmoid cross-entropy loss
              on all 2·modules outputs + the backward pass to every parameter; no optimizer
              step on either side.

Times are medians over --repeats runs after --warmup runs (compilation excluded).  The peak RSS
of the jax forward is measured in another fresh subprocess that imports only jax/jaxskel and runs
the forward (compile + 2 runs); it is the process's `ru_maxrss` (the whole process: Python, jax
runtime, buffers).  Timings on a shared machine are noisy: compare ratios from the same run.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESOLUTIONS = (48, 64, 88)
TOL = 1e-4


def _cfg(args, res):
  """The network's config; a formulation jaxskel does not ship (benchmarks/conv3d_variants.py)
  is put in force for the rest of the process."""
  sys.path.insert(0, str(Path(__file__).resolve().parent))
  import conv3d_variants

  from jaxskel.model import ModelConfig
  return ModelConfig(grid=res, num_modules=args.modules, conv_impl=conv3d_variants.use(args.impl),
                     dtype=args.dtype)


def _setup(args, res):
  import jax
  import jax.numpy as jnp
  import numpy as np

  from jaxskel import model

  cfg = _cfg(args, res)
  # The weights are drawn here with NumPy from the shapes (`model.shapes`, no compilation; He
  # normal for kernels, BatchNorm statistics and affine parameters away from (0, 1) so that they
  # matter).  `model.init`'s jitted initialisers are not part of what is measured.
  p_shape, s_shape = model.shapes(cfg=cfg)
  rng = np.random.default_rng(0)

  def draw(path, leaf):
    name = str(getattr(path[-1], "key", path[-1]))
    shape = leaf.shape
    if name == "kernel":
      fan_in = int(np.prod(shape[:-1])) if len(shape) != 5 or shape[1:4] != (2, 2, 2) else shape[0]
      a = rng.normal(size=shape) * np.sqrt(2.0 / fan_in)
    elif name in ("bias", "mean"):
      a = 0.1 * rng.normal(size=shape)
    elif name in ("scale", "var"):
      a = rng.uniform(0.5, 1.5, size=shape)
    else:
      raise ValueError(f"unexpected leaf {name}")
    return jnp.asarray(a, jnp.float32)

  params = jax.tree_util.tree_map_with_path(draw, p_shape)
  state = jax.tree_util.tree_map_with_path(draw, s_shape)
  volume = rng.normal(size=(1, res, res, res, cfg.in_channels)).astype(np.float32)
  control = np.array([0.3], np.float32)
  targets = [(rng.uniform(size=(1, res, res, res)) > 0.9).astype(np.float32)
             for _ in range(2 * cfg.num_modules)]
  return cfg, params, state, volume, control, targets


def _jax_fns(cfg, params, state, volume, control, targets):
  import jax
  import jax.numpy as jnp

  from jaxskel import model

  vol, ctl = jnp.asarray(volume), jnp.asarray(control)
  tg = [jnp.asarray(t) for t in targets]

  @jax.jit
  def forward(params, state, vol, ctl):
    outs, _ = model.apply(params, state, vol, ctl, train=False, rng=None, cfg=cfg)
    return outs

  def loss(params, state, vol, ctl, rng):
    outs, new_state = model.apply(params, state, vol, ctl, train=True, rng=rng, cfg=cfg)
    flat = [o for pair in outs for o in pair]
    l = sum(jnp.mean(jax.nn.softplus(o) - t * o) for o, t in zip(flat, tg))
    return l, new_state

  grad_fn = jax.jit(jax.value_and_grad(loss, has_aux=True))
  key = jax.random.key(1)

  def run_forward():
    return jax.block_until_ready(forward(params, state, vol, ctl))

  def run_train():
    return jax.block_until_ready(grad_fn(params, state, vol, ctl, key))

  return run_forward, run_train


def _torch_fns(cfg, params, state, volume, control, targets, threads):
  import numpy as np
  import torch

  sys.path.insert(0, str(Path(__file__).resolve().parent))
  import torch_hourglass as th

  torch.set_num_threads(threads)
  net = th.build(jax_to_numpy(params), jax_to_numpy(state), cfg)
  vol = th.to_torch_volume(volume)  # (B, C, X, Y, Z), channels-last memory
  ctl = torch.from_numpy(control)
  tg = [torch.from_numpy(t) for t in targets]

  def run_forward():
    net.eval()
    with torch.inference_mode():
      return net(vol, ctl)

  def run_train():
    net.train()
    for p in net.parameters():
      p.grad = None
    outs = net(vol, ctl)
    flat = [o for pair in outs for o in pair]
    l = sum(torch.mean(torch.nn.functional.softplus(o) - t * o) for o, t in zip(flat, tg))
    l.backward()
    return l

  return run_forward, run_train


def jax_to_numpy(tree):
  import jax
  import numpy as np
  return jax.tree_util.tree_map(lambda a: np.asarray(a), tree)


def agreement(jax_outs, torch_outs) -> float:
  import numpy as np
  worst = 0.0
  for (ja, jb), (ta, tb) in zip(jax_outs, torch_outs):
    for a, b in ((ja, ta), (jb, tb)):
      a, b = np.asarray(a), b.detach().numpy()
      worst = max(worst, float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-12)))
  return worst


def _median_interleaved(fa, fb, warmup, repeats):
  for _ in range(warmup):
    fa()
    fb()
  ta, tb = [], []
  for _ in range(repeats):
    t0 = time.perf_counter(); fa(); ta.append(time.perf_counter() - t0)
    t0 = time.perf_counter(); fb(); tb.append(time.perf_counter() - t0)
  return statistics.median(ta), statistics.median(tb), ta, tb


def worker(args, res):
  cfg, params, state, volume, control, targets = _setup(args, res)
  jf, jt = _jax_fns(cfg, params, state, volume, control, targets)
  tf, tt = _torch_fns(cfg, params, state, volume, control, targets, args.threads)
  t0 = time.perf_counter(); jo = jf(); compile_fwd = time.perf_counter() - t0
  err = agreement(jo, tf())
  if args.dtype == "float32" and err > TOL:
    raise SystemExit(f"jax and torch disagree at {res}³: relative error {err:.2e} > {TOL}")
  rec = {"resolution": res, "impl": args.impl, "dtype": args.dtype, "modules": args.modules,
         "max_rel_err": err, "jax_compile_forward_s": compile_fwd}
  jfw, tfw, ja, ta = _median_interleaved(jf, tf, args.warmup, args.repeats)
  rec.update(jax_forward_s=jfw, torch_forward_s=tfw, forward_ratio=jfw / tfw,
             jax_forward_runs=ja, torch_forward_runs=ta)
  if not args.no_train:
    t0 = time.perf_counter(); jt(); rec["jax_compile_train_s"] = time.perf_counter() - t0
    jtr, ttr, ja, ta = _median_interleaved(jt, tt, args.warmup, args.repeats)
    rec.update(jax_train_step_s=jtr, torch_train_step_s=ttr, train_ratio=jtr / ttr,
               jax_train_runs=ja, torch_train_runs=ta)
  print(json.dumps(rec), flush=True)


def rss_worker(args, res):
  """Peak RSS of the jax forward alone (compile + 2 runs), MiB."""
  import jax
  import jax.numpy as jnp

  from jaxskel import model
  cfg, params, state, volume, control, _ = _setup(args, res)
  f = jax.jit(lambda p, s, v, c: model.apply(p, s, v, c, train=False, rng=None, cfg=cfg)[0])
  for _ in range(3):
    jax.block_until_ready(f(params, state, jnp.asarray(volume), jnp.asarray(control)))
  print(json.dumps({"jax_peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def _spawn(args, res, mode):
  cmd = [sys.executable, __file__, f"--{mode}", str(res), "--impl", args.impl, "--dtype",
         args.dtype, "--modules", str(args.modules), "--repeats", str(args.repeats), "--warmup",
         str(args.warmup), "--threads", str(args.threads)] + (["--no-train"] if args.no_train else [])
  env = None
  if args.malloc == "tuned":  # the settings `jaxskel` runs with (one process: both peers get them)
    from jaxskel.runtime import cpu_process_env
    env = cpu_process_env()
  out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT, env=env)
  return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--resolution", type=int, choices=RESOLUTIONS + (16, 24, 32), default=None)
  p.add_argument("--json", type=Path, default=None)
  p.add_argument("--impl", default="auto",
                 help="conv formulation, jaxskel's conv_impl or one of benchmarks/"
                      "conv3d_variants.py (default auto)")
  p.add_argument("--dtype", default="float32", choices=("float32", "bfloat16"))
  p.add_argument("--modules", type=int, default=4)
  p.add_argument("--repeats", type=int, default=5)
  p.add_argument("--warmup", type=int, default=1)
  p.add_argument("--threads", type=int, default=2,
                 help="torch.set_num_threads; 1 also makes XLA single-threaded")
  p.add_argument("--no-train", action="store_true")
  p.add_argument("--malloc", choices=("tuned", "system"), default="tuned",
                 help="start the workers with jaxskel.runtime.CPU_GLIBC_TUNABLES (default, as the "
                      "jaxskel command runs) or the system's malloc settings")
  p.add_argument("--worker", type=int, help=argparse.SUPPRESS)
  p.add_argument("--rss-worker", type=int, help=argparse.SUPPRESS)
  args = p.parse_args(argv)
  if args.worker or args.rss_worker:
    if args.threads == 1:  # both peers single-threaded (a fairer race on a busy machine)
      os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                                 " --xla_cpu_multi_thread_eigen=false"
                                 " intra_op_parallelism_threads=1").strip()
    from jaxskel import model
    model.configure_cpu()
    return worker(args, args.worker) if args.worker else rss_worker(args, args.rss_worker)
  records = []
  for res in ([args.resolution] if args.resolution else RESOLUTIONS):
    rec = _spawn(args, res, "worker")
    rec.update(_spawn(args, res, "rss-worker"))
    rec["malloc"] = args.malloc
    records.append(rec)
    print(f"{res}³ done: forward {rec['jax_forward_s']:.3f}s vs {rec['torch_forward_s']:.3f}s",
          file=sys.stderr, flush=True)
  hdr = (f"{'res':>4} {'impl':>10} {'err':>8} {'jax fwd':>8} {'torch fwd':>9} {'ratio':>6} "
         f"{'jax train':>9} {'torch train':>11} {'ratio':>6} {'jax RSS MiB':>11}")
  print(hdr)
  for r in records:
    tr = (f"{r['jax_train_step_s']:9.3f} {r['torch_train_step_s']:11.3f} {r['train_ratio']:6.2f}"
          if "train_ratio" in r else f"{'-':>9} {'-':>11} {'-':>6}")
    print(f"{r['resolution']:>4} {r['impl']:>10} {r['max_rel_err']:8.1e} {r['jax_forward_s']:8.3f} "
          f"{r['torch_forward_s']:9.3f} {r['forward_ratio']:6.2f} {tr} {r['jax_peak_rss_mib']:11.0f}")
  if args.json:
    keys = ("resolution", "jax_forward_s", "torch_forward_s", "forward_ratio", "jax_train_step_s",
            "torch_train_step_s", "train_ratio", "jax_peak_rss_mib")
    out = [{**{k: r.get(k) for k in keys}, **{k: v for k, v in r.items() if k not in keys}}
           for r in records]
    args.json.write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
  main()
