"""One 3×3×3 convolution with both gradients, "wide_out" against "wide_mix", per layer shape.

    python benchmarks/conv_backward.py [--reps 9] [--json OUT.json]

"wide_mix" is "wide_out"'s forward pass with the gradients of the dilated formulation
(`jaxskel.ops.conv3d.wide_mix_conv3d`); this times forward + input and kernel gradients of
one convolution for the cpu preset's shapes (batch 4) and a 12-channel module input, the two
alternating in one process, and prints the median milliseconds and their ratio, with the CPU
model.  Runs with the `jaxskel` command's CPU settings (it re-executes itself with them).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SHAPES = ((48, 4, 8, 8), (48, 4, 8, 4), (48, 4, 12, 8), (24, 4, 16, 16), (12, 4, 24, 24),
          (6, 4, 40, 40), (6, 4, 36, 36))


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--reps", type=int, default=9)
  p.add_argument("--json", default=None)
  args = p.parse_args(argv)
  from jaxskel.runtime import cpu_malloc_tuned, cpu_process_env
  if not cpu_malloc_tuned():
    os.execve(sys.executable, [sys.executable, *sys.argv], cpu_process_env())
  from jaxskel import model
  model.configure_cpu()
  import jax
  import jax.numpy as jnp
  import numpy as np

  from jaxskel.ops import conv3d as ops
  sys.path.insert(0, str(Path(__file__).resolve().parent))
  from end_to_end import cpu_model

  impls = ("wide_out", "wide_mix")
  rows = []
  print(f"CPU: {cpu_model()}; {args.reps} alternated calls each, median ms")
  print(f"{'grid':>5} {'batch':>5} {'cin':>4} {'cout':>4} {'wide_out':>9} {'wide_mix':>9} {'ratio':>6}")
  for n, b, ci, co in SHAPES:
    x = jax.random.normal(jax.random.key(0), (b, n, n, n, ci))
    k = jax.random.normal(jax.random.key(1), (3, 3, 3, ci, co)) * 0.1
    fns = {nm: jax.jit(lambda x, k, nm=nm: jax.grad(
        lambda v, w: jnp.sum(ops.conv3d(v, w, impl=nm) ** 2), (0, 1))(x, k)) for nm in impls}
    for f in fns.values():
      jax.block_until_ready(f(x, k))
    times = {nm: [] for nm in impls}
    for rep in range(args.reps):
      for nm in (impls if rep % 2 == 0 else impls[::-1]):
        t0 = time.perf_counter()
        jax.block_until_ready(fns[nm](x, k))
        times[nm].append(time.perf_counter() - t0)
    a, m = (1000 * float(np.median(times[nm])) for nm in impls)
    rows.append({"grid": n, "batch": b, "cin": ci, "cout": co, "wide_out_ms": a,
                 "wide_mix_ms": m, "ratio": m / a})
    print(f"{n:>5} {b:>5} {ci:>4} {co:>4} {a:>9.1f} {m:>9.1f} {m / a:>6.2f}", flush=True)
  if args.json:
    Path(args.json).write_text(json.dumps({"cpu": cpu_model(), "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
  main()
