"""Two or more variants of the 88³ hourglass timed in one process, calls alternated (A/B).

    python benchmarks/ab_hourglass.py impl=slices_out impl=wide_out
    python benchmarks/ab_hourglass.py "" ynnmin=0 cinm=1 --train --reps 4
    python benchmarks/ab_hourglass.py impl=wide_out,cinm=1 impl=wide_out --resolution 64

Each positional argument is one variant, a comma-separated list of settings (empty: the
defaults): `impl=NAME` (a formulation of benchmarks/conv3d_variants.py: jaxskel's
`ModelConfig.conv_impl` values and the ones it no longer ships), `ynnmin=N` and `cinm=N` (the
channel padding rules of the "wide_out" formulation, `jaxskel.ops.conv3d.YNN_MIN_CHANNELS` and
`CIN_MULTIPLE`; 0 and 1 turn them off).  Every variant is compiled first (same random weights,
4 modules, batch 1), its outputs are compared with the first variant's (max |a - b| / max |a|
over the output leaves: logits, or with --train the parameter gradients, where leaves whose
gradient is analytically ~0 show float noise), then the calls alternate, `--reps` each, in
forward-reverse order.  Prints per variant the median and minimum wall time and process CPU
time (user + sys).  This machine's run-to-run noise is ±15 % between processes; alternating in
one process is how the session-5 changes in BUILD_NOTES.md ("CPU speed") were measured.  Run it
as the `jaxskel` command runs (`GLIBC_TUNABLES` from `jaxskel.runtime.cpu_process_env`): it
re-executes itself with them unless they are set.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _cpu_s() -> float:
  r = resource.getrusage(resource.RUSAGE_SELF)
  return r.ru_utime + r.ru_stime


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("variants", nargs="+", help='settings per variant, e.g. "impl=slices_out"')
  p.add_argument("--resolution", type=int, default=88)
  p.add_argument("--modules", type=int, default=4)
  p.add_argument("--train", action="store_true", help="time forward + backward (gradients)")
  p.add_argument("--reps", type=int, default=8)
  args = p.parse_args(argv)

  from jaxskel.runtime import cpu_malloc_tuned, cpu_process_env
  if not cpu_malloc_tuned():
    os.execve(sys.executable, [sys.executable, *sys.argv], cpu_process_env())
  from jaxskel import model
  model.configure_cpu()
  import jax
  import jax.numpy as jnp
  import numpy as np

  sys.path.insert(0, str(Path(__file__).resolve().parent))
  import conv3d_variants
  from profile_hourglass import random_network
  n = args.resolution
  params, state, vol, ctl, target = random_network(
      model.ModelConfig(grid=n, num_modules=args.modules))

  variants = []
  for spec in args.variants:
    kv = dict(item.split("=", 1) for item in spec.split(",") if item)
    unknown = set(kv) - {"impl", "ynnmin", "cinm"}
    if unknown:
      raise SystemExit(f"unknown setting(s) {sorted(unknown)} in {spec!r}")
    impl = kv.get("impl", "auto")
    cfg = model.ModelConfig(grid=n, num_modules=args.modules,
                            conv_impl=conv3d_variants.config_impl(impl))
    settings = {name: int(kv[key]) for key, name in
                (("ynnmin", "min_channels"), ("cinm", "cin_multiple")) if key in kv}
    if args.train:
      def loss(p, s, v, cfg=cfg):
        outs, new_state = model.apply(p, s, v, ctl, train=True, rng=jax.random.key(0), cfg=cfg)
        return (sum(jnp.mean(jax.nn.softplus(o) - o * target) for pair in outs for o in pair),
                new_state)
      fn = jax.jit(jax.grad(loss, has_aux=True))
    else:
      fn = jax.jit(lambda p, s, v, cfg=cfg: model.apply(p, s, v, ctl, train=False, rng=None,
                                                         cfg=cfg)[0])
    with conv3d_variants.network_formulation(impl, **settings):  # read while tracing
      f = fn.lower(params, state, vol).compile()
    out = jax.tree.map(np.asarray, f(params, state, vol))
    variants.append((spec or "defaults", f, out))

  ref = jax.tree.leaves(variants[0][2])
  for name, _, out in variants[1:]:
    err = max(float(np.max(np.abs(a - b)) / (np.max(np.abs(a)) + 1e-30))
              for a, b in zip(ref, jax.tree.leaves(out)))
    print(f"{name}: max rel. difference from {variants[0][0]}: {err:.2e}")
  wall = {name: [] for name, *_ in variants}
  cpu = {name: [] for name, *_ in variants}
  for r in range(args.reps):
    for name, f, _ in (variants if r % 2 == 0 else variants[::-1]):
      c0, t0 = _cpu_s(), time.perf_counter()
      jax.block_until_ready(f(params, state, vol))
      wall[name].append(time.perf_counter() - t0)
      cpu[name].append(_cpu_s() - c0)
  what = "training step (forward + backward)" if args.train else "forward (inference)"
  print(f"{n}³, {args.modules} modules, {what}, {args.reps} calls each, backend "
        f"{jax.default_backend()}")
  print(f"{'variant':32s} {'wall med':>9s} {'wall min':>9s} {'cpu med':>9s} {'cpu min':>9s}")
  for name, ws in wall.items():
    print(f"{name:32s} {np.median(ws):9.3f} {min(ws):9.3f} "
          f"{np.median(cpu[name]):9.3f} {min(cpu[name]):9.3f}")


if __name__ == "__main__":
  main()
