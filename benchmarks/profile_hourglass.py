"""Where the time of one jitted hourglass call goes, per XLA op (CPU or GPU).

    python benchmarks/profile_hourglass.py                    # 88³, 4 modules, forward
    python benchmarks/profile_hourglass.py --train --top 40   # forward + backward
    python benchmarks/profile_hourglass.py --resolution 48 --impl xla
    python benchmarks/profile_hourglass.py --resolution 48 --modules 1 --batch 4 --train

Runs the paper's network (random weights, `model.shapes`) a few times, then once under
`jax.profiler` with a Perfetto trace, and prints (1) the wall times, (2) the trace's op time per
op kind (the fusion name up to its first dot: `ynn_fusion` = YNNPACK convolutions and matmuls,
`*_pad_fusion`, `concatenate`, ...), (3) the `--top` slowest ops with their result shape and the
source op (joined with the compiled HLO).  Ops that run concurrently on several threads overlap in
the trace, so their times add up to more than the wall time: only wall times decide a change.
Used for the session-4 entries of BUILD_NOTES.md, "CPU speed".
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import re
import sys
import tempfile
import time
from pathlib import Path


def random_network(cfg, seed: int = 0, batch: int = 1):
  """(params, state, volume, control, target) for `cfg` drawn with NumPy from the shapes (no
  initialiser compiled): weights N(0, 0.1²), batch statistics U(0.5, 1.5), a N(0, 1) volume of
  `batch` examples, control 0.3 and a 10 %-dense binary target."""
  import jax
  import jax.numpy as jnp
  import numpy as np

  from jaxskel import model
  n = cfg.grid
  p_shape, s_shape = model.shapes(cfg=cfg)
  rng = np.random.default_rng(seed)
  params = jax.tree.map(lambda l: jnp.asarray(rng.normal(size=l.shape) * 0.1, jnp.float32),
                        p_shape)
  state = jax.tree.map(lambda l: jnp.asarray(rng.uniform(0.5, 1.5, size=l.shape), jnp.float32),
                       s_shape)
  vol = jnp.asarray(rng.normal(size=(batch, n, n, n, cfg.in_channels)), jnp.float32)
  ctl = jnp.full((batch,), 0.3, jnp.float32)
  target = jnp.asarray(rng.uniform(size=(batch, n, n, n)) > 0.9, jnp.float32)
  return params, state, vol, ctl, target


def main(argv=None):
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--resolution", type=int, default=88)
  p.add_argument("--modules", type=int, default=4)
  p.add_argument("--batch", type=int, default=1, help="examples per call (the cpu preset: 4)")
  p.add_argument("--impl", default="auto",
                 help="conv formulation (jaxskel's or benchmarks/conv3d_variants.py's)")
  p.add_argument("--train", action="store_true", help="profile forward + backward (training)")
  p.add_argument("--repeats", type=int, default=3)
  p.add_argument("--top", type=int, default=25)
  args = p.parse_args(argv)

  from jaxskel import model
  model.configure_cpu()
  import jax
  import jax.numpy as jnp

  sys.path.insert(0, str(Path(__file__).resolve().parent))
  import conv3d_variants
  cfg = model.ModelConfig(grid=args.resolution, num_modules=args.modules,
                          conv_impl=conv3d_variants.use(args.impl))
  params, state, vol, ctl, target = random_network(cfg, batch=args.batch)
  if args.train:

    def loss(p, s, v):
      outs, new_state = model.apply(p, s, v, ctl, train=True, rng=jax.random.key(0), cfg=cfg)
      return sum(jnp.mean(jax.nn.softplus(o) - o * target) for pair in outs for o in pair), new_state
    fn = jax.jit(jax.grad(loss, has_aux=True))
  else:
    fn = jax.jit(lambda p, s, v: model.apply(p, s, v, ctl, train=False, rng=None, cfg=cfg)[0])

  t0 = time.perf_counter()
  jax.block_until_ready(fn(params, state, vol))
  print(f"compile + first call {time.perf_counter() - t0:.2f} s")
  walls = []
  for _ in range(args.repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(params, state, vol))
    walls.append(time.perf_counter() - t0)
  print("wall (s):", " ".join(f"{w:.3f}" for w in walls))

  with tempfile.TemporaryDirectory() as tmp:
    jax.profiler.start_trace(tmp, create_perfetto_trace=True)
    jax.block_until_ready(fn(params, state, vol))
    jax.profiler.stop_trace()
    trace = max(Path(tmp).rglob("*.trace.json.gz"))
    with gzip.open(trace) as f:
      events = json.load(f)["traceEvents"]
  per_op = collections.defaultdict(float)
  count = collections.Counter()
  spans = []
  for e in events:
    name = e.get("name", "")
    if e.get("ph") != "X" or name.startswith(("$", "end:", "Thunk", "Threadpool")):
      continue
    per_op[name] += e["dur"] / 1e3
    count[name] += 1
    spans.append((e["ts"], e["ts"] + e["dur"], name))
  hlo = {}
  for line in fn.lower(params, state, vol).compile().as_text().splitlines():
    m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = (\S+) ", line)
    if m:
      src = re.search(r'op_name="([^"]*)"', line)
      hlo[m.group(1)] = (m.group(2), src.group(1) if src else "")
  # Wall time covered by at least one XLA op, and the idle gaps between them.
  op_spans = sorted((a, b) for a, b, name in spans if name in hlo)
  covered, end, first = 0.0, None, op_spans[0][0] if op_spans else 0.0
  for a, b in op_spans:
    if end is None or a > end:
      covered += b - a
      end = b
    elif b > end:
      covered += b - end
      end = b
  other = collections.Counter()
  for a, b, name in spans:
    if name not in hlo:
      other[re.sub(r"[.\d]+$", "", name)] += (b - a) / 1e3
  if other:
    print("trace events that are not XLA ops (ms):",
          ", ".join(f"{k} {v:.1f}" for k, v in other.most_common(8)))
  if op_spans:
    print(f"traced call: {(end - first) / 1e3:.1f} ms from first to last op, "
          f"{covered / 1e3:.1f} ms with an op running, {(end - first - covered) / 1e3:.1f} ms idle")
  kinds = collections.defaultdict(float)
  kind_count = collections.Counter()
  for name, ms in per_op.items():
    if name not in hlo:  # runtime bookkeeping, not an XLA op
      continue
    kinds[name.split(".")[0]] += ms
    kind_count[name.split(".")[0]] += count[name]
  print(f"\n{'op kind':32s} {'ms':>9s} {'ops':>5s}")
  for k, ms in sorted(kinds.items(), key=lambda kv: -kv[1])[:20]:
    print(f"{k:32s} {ms:9.1f} {kind_count[k]:5d}")

  print(f"\n{'ms':>8s}  {'op':28s} {'result':28s} source")
  for name, ms in sorted(per_op.items(), key=lambda kv: -kv[1]):
    if name in hlo:
      shape, src = hlo[name]
      print(f"{ms:8.1f}  {name:28s} {shape[:28]:28s} {src[-70:]}")
      args.top -= 1
      if args.top <= 0:
        break


if __name__ == "__main__":
  main()
