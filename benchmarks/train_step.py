"""Train-step time of the experiment presets: several checkouts A/B in one run, FLOPs, real data.

    python benchmarks/train_step.py [--presets cpu paper] [--cfg.KEY=VALUE ...] [--steps 3]
        [--rounds 1] [--checkout DIR ...] [--real DATA_DIR] [--flops] [--peak]
        [--host-devices N] [--batch-size B] [--json OUT] [--malloc tuned|system]
        [--xla-flags FLAGS ...]

Each (checkout, preset) runs in its own subprocess with that checkout on ``sys.path``:
`create_state`, one compiled `train_step` (donated state), then timed steps.  The subprocesses
stay alive and take turns: every round each runs ``--steps`` steps, in an order that alternates
between rounds (ABBA...), so several checkouts (``--checkout /tmp/c8577a3 --checkout .``) are
compared on the same machine in the same minutes; the medians over all rounds are reported with
each one's examples/s relative to the first checkout.  Why in turns: this 2-core VM's speed drifts
by 30-50 % over minutes, so separate runs of A and B cannot be compared.

``--cfg.KEY=VALUE`` overrides apply to every preset in every checkout, so a configuration stays
measurable after its preset changes: the cpu preset as of commit c8577a3 is ``--presets cpu
--cfg.model.grid=48 --cfg.model.num_modules=1 --cfg.model.encoder_features=16,24,36
--cfg.data.batch_size=4`` (what it differs in since, the granularity's encoding, the learning
rate and where joints outside the mask go, costs the step nothing: the FLOP counts agree,
``--flops``).  The synthetic batch is a random volume, a full mask and a 20-joint
chain (its target maps made on the host first when ``targets.where="host"``, timed apart as
``host_targets_s``).  ``--real DIR[,DIR...]``: the steps are also fed by the training pipeline
(`train.train_iterator` with ``data.dir`` set to it: grain threads, weighted sampling, mirror
augmentation, host targets), alternating
with steps on one fixed batch already in memory (the first real batch, so both compile once);
the ratio real/synthetic says whether the step waits for data.  ``--flops``: XLA's operation
count of the compiled step (``cost_analysis``) and of the same step with ``conv_impl="xla"``
(the formulation-independent count), hence GFLOP/s.  ``--peak``: the machine's nominal fp32 peak
(cores × 2 FMA units × SIMD lanes × 2 × clock, from /proc/cpuinfo) and two measured ceilings in
the first checkout: a large matrix multiply and the best single 3×3×3 convolution of the preset
(forward + both gradients).  The subprocesses run with the `jaxskel` command's CPU settings
(`jaxskel.runtime`: tuned malloc, `configure_cpu`) unless ``--malloc system``.
``--xla-flags FLAGS`` (repeatable; ``""`` is none) runs every checkout once per value, with
those flags added to XLA_FLAGS, so XLA options are compared in the same turns.  Prints a table;
``--json`` writes the records.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Runs in the checkout's own code (a command per stdin line, one JSON line back), so it uses only
# names that every version since issue 7 has: config.load_config, train.{create_state, ...}.
CHILD = r'''
import json, resource, sys, time
from jaxskel.runtime import configure_cpu
configure_cpu()  # as the jaxskel command does, before jax starts
import numpy as np, jax
from jaxskel import config, train
spec, overrides, real = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3]
cfg = config.load_config(spec, overrides)
g, b, m = cfg.model.grid, cfg.data.batch_size, cfg.data.max_joints
mesh = train.data_mesh()
targets_s, it = 0.0, None
if real:
  it = train.train_iterator(config.apply_overrides(cfg, [f"data.dir={real}"]), 0)
  batch_np = next(it)
else:
  rng = np.random.default_rng(0)
  joints = np.zeros((b, m, 3), np.float32); valid = np.zeros((b, m), bool)
  parents = np.full((b, m), -1, np.int32)
  for i in range(b):
    n = 20
    joints[i, :n] = np.stack([np.linspace(g * .2, g * .8, n), np.full(n, g / 2),
                              np.full(n, g / 2)], 1)
    valid[i, :n] = True; parents[i, 1:n] = np.arange(n - 1)
  batch_np = {"volume": rng.normal(size=(b, g, g, g, len(cfg.data.channels))).astype(np.float32),
              "mask": np.ones((b, g, g, g), bool), "joints": joints, "joint_valid": valid,
              "parents": parents, "granularity": np.full((b,), 0.02, np.float32)}
  if cfg.targets.where == "host":  # as the grain pipeline does
    from jaxskel import targets
    t0 = time.perf_counter()
    maps = [targets.heatmaps_numpy(joints[i][valid[i]], parents[i][valid[i]], grid=g,
                                   cfg=cfg.targets) for i in range(b)]
    targets_s = time.perf_counter() - t0
    batch_np["joint_target"] = np.stack([x[0] for x in maps])
    batch_np["bone_target"] = np.stack([x[1] for x in maps])
state = train.replicate(train.create_state(jax.random.key(0), cfg=cfg), mesh)
step = train.make_train_step(cfg)
batch = train.shard_batch(batch_np, mesh)
t0 = time.perf_counter(); state, metrics = step(state, batch); jax.block_until_ready(metrics)
info = {"preset": spec, "grid": g, "modules": cfg.model.num_modules, "batch_size": b,
        "conv_impl": cfg.model.conv_impl, "backend": jax.default_backend(),
        "first_step_s": time.perf_counter() - t0, "host_targets_s": targets_s,
        "devices": jax.device_count(),
        "async_dispatch": bool(jax.config.values["jax_cpu_enable_async_dispatch"])}

def flops(c):
  ca = jax.jit(train.make_train_step(c)).lower(state, batch).compile().cost_analysis()
  ca = ca[0] if isinstance(ca, (list, tuple)) else ca
  return float(ca.get("flops", float("nan")))

def timed(fn, n):
  out = []
  for _ in range(n):
    t0 = time.perf_counter(); fn(); out.append(time.perf_counter() - t0)
  return out

def probe():
  import jax.numpy as jnp
  from jaxskel import model
  k = 2048
  a = jnp.ones((k, k), jnp.float32)
  mm = jax.jit(lambda x: x @ x); mm(a).block_until_ready()
  t_mm = min(timed(lambda: mm(a).block_until_ready(), 5))
  best = None
  for cin, n in ((8, g), (16, g // 2), (24, g // 4), (36, g // 8)):
    x = jnp.ones((b, n, n, n, cin), jnp.float32); w = jnp.ones((3, 3, 3, cin, cin), jnp.float32)
    f = jax.jit(jax.grad(lambda x, w: model.conv3d(x, w, impl=cfg.model.conv_impl).sum(), (0, 1)))
    jax.block_until_ready(f(x, w))
    t = min(timed(lambda: jax.block_until_ready(f(x, w)), 5))
    gf = 3 * 2 * 27 * cin * cin * b * n ** 3 / t / 1e9  # forward + input + weight gradient
    if best is None or gf > best["gflops"]:
      best = {"cin": cin, "cout": cin, "size": n, "s": t, "gflops": gf}
  return {"matmul_gflops": 2 * k ** 3 / t_mm / 1e9, "conv": best}

def do_step():
  global state, metrics
  state, metrics = step(state, batch); jax.block_until_ready(metrics)

def do_real():
  global state, metrics
  state, metrics = step(state, train.shard_batch(next(it), mesh)); jax.block_until_ready(metrics)

print(json.dumps(info), flush=True)
for line in sys.stdin:
  cmd, _, arg = line.strip().partition(" ")
  if cmd == "syn":
    res = timed(do_step, int(arg))
  elif cmd == "real":
    res = timed(do_real, int(arg))
  elif cmd == "flops":
    import dataclasses
    res = {"flops": flops(cfg), "flops_xla": flops(dataclasses.replace(
        cfg, model=dataclasses.replace(cfg.model, conv_impl="xla")))}
  elif cmd == "probe":
    res = probe()
  else:
    break
  res = res if isinstance(res, dict) else {"times": res}
  res["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
  print(json.dumps(res), flush=True)
'''


def nominal_peak() -> dict:
  """cores × 2 FMA units × fp32 SIMD lanes × 2 flops × clock, read from /proc/cpuinfo (the
  clock is the kernel's TSC estimate; under a hypervisor turbo and AVX-512 licences differ)."""
  try:
    text = open("/proc/cpuinfo").read()
  except OSError:
    return {}
  first = text.split("\n\n")[0]
  field = {k.strip(): v.strip() for k, _, v in (ln.partition(":") for ln in first.splitlines())}
  flags = field.get("flags", "").split()
  lanes = 16 if "avx512f" in flags else 8 if "avx2" in flags else 4
  mhz = float(field.get("cpu MHz", 0) or 0) or float(field.get("bogomips", 0)) / 2
  cores = os.cpu_count() or 1
  return {"model": field.get("model name", "?"), "cores": cores, "lanes": lanes, "mhz": mhz,
          "amx": "amx_tile" in flags,
          "gflops": cores * 2 * lanes * 2 * mhz / 1e3}


class Child:
  """One (checkout, preset) subprocess, driven a command at a time."""

  def __init__(self, checkout, preset, overrides, real, env, xla_flags=None):
    spec = os.path.join(checkout, "experiments", "configs", f"{preset}.py")
    env = dict(env or os.environ)
    env["PYTHONPATH"] = os.pathsep.join([checkout] + [p for p in [env.get("PYTHONPATH")] if p])
    if xla_flags:
      env["XLA_FLAGS"] = " ".join([env.get("XLA_FLAGS", ""), xla_flags]).strip()
    self.xla_flags = xla_flags
    self.name = f"{os.path.basename(os.path.abspath(checkout))}:{preset}"
    self.proc = subprocess.Popen([sys.executable, "-c", CHILD, spec, json.dumps(overrides),
                                  real or ""], cwd=checkout, env=env, text=True,
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    self.info = self._read()
    self.syn, self.real, self.extra = [], [], {}

  def _read(self):
    line = self.proc.stdout.readline()
    if not line:
      raise RuntimeError(f"{self.name}: the subprocess failed (its stderr is above)")
    return json.loads(line)

  def ask(self, cmd):
    self.proc.stdin.write(cmd + "\n")
    self.proc.stdin.flush()
    res = self._read()
    self.extra["peak_rss_mib"] = res.pop("peak_rss_mib")
    return res

  def close(self):
    self.proc.stdin.close()
    self.proc.wait()


def median(xs):
  xs = sorted(xs)
  n = len(xs)
  return float("nan") if not n else (xs[n // 2] + xs[(n - 1) // 2]) / 2


def main():
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--presets", nargs="+", default=["cpu", "paper"])
  ap.add_argument("--steps", type=int, default=3, help="timed steps per child per round")
  ap.add_argument("--rounds", type=int, default=1)
  ap.add_argument("--checkout", action="append", default=None,
                  help="a checkout to measure (repeat for A/B; default: this one)")
  ap.add_argument("--real", default=None, help="also feed steps from this dataset's pipeline")
  ap.add_argument("--flops", action="store_true")
  ap.add_argument("--peak", action="store_true")
  ap.add_argument("--host-devices", type=int, default=None, metavar="N",
                  help="split the CPU into N XLA devices in every child (as `jaxskel train "
                       "--host-devices N`: the batch sharded over them)")
  ap.add_argument("--batch-size", default="default", help="override the preset's batch size")
  ap.add_argument("--json", default=None)
  ap.add_argument("--malloc", choices=("tuned", "system"), default="tuned",
                  help="start each process with jaxskel.runtime.CPU_GLIBC_TUNABLES "
                       "(default, as the jaxskel command runs) or the system's malloc settings")
  ap.add_argument("--xla-flags", action="append", default=None, metavar="FLAGS",
                  help="run every checkout once per value with these XLA flags added "
                       "(repeatable; \"\" is none)")
  args, rest = ap.parse_known_args()
  overrides = [r for r in rest if r.startswith("--cfg.")]
  if len(overrides) != len(rest):
    ap.error(f"unrecognised arguments: {[r for r in rest if r not in overrides]}")
  if args.batch_size != "default":
    overrides.append(f"--cfg.data.batch_size={int(args.batch_size)}")
  env = None
  if args.malloc == "tuned":
    sys.path.insert(0, ROOT)
    from jaxskel.runtime import cpu_process_env
    env = cpu_process_env()
  if args.host_devices:
    env = dict(env or os.environ)
    env["XLA_FLAGS"] = " ".join(
        [f for f in env.get("XLA_FLAGS", "").split()
         if not f.startswith("--xla_force_host_platform_device_count")]
        + [f"--xla_force_host_platform_device_count={args.host_devices}"])
  checkouts = [os.path.abspath(c) for c in (args.checkout or [ROOT])]
  peak = nominal_peak()
  rows = []
  for preset in args.presets:
    children = [Child(c, preset, overrides, args.real, env, flags) for c in checkouts
                for flags in (args.xla_flags or [None])]
    if args.peak:
      children[0].extra["probe"] = children[0].ask("probe")
    if args.flops:
      for ch in children:
        ch.extra.update(ch.ask("flops"))
    for r in range(args.rounds):
      for ch in (children if r % 2 == 0 else children[::-1]):
        ch.syn += ch.ask(f"syn {args.steps}")["times"]
        if args.real:
          ch.real += ch.ask(f"real {args.steps}")["times"]
    for ch in children:
      ch.close()
      s = median(ch.syn)
      row = {**ch.info, "checkout": os.path.dirname(os.path.dirname(os.path.dirname(
          ch.info["preset"]))), "overrides": overrides, "step_s": s, "step_times": ch.syn,
          "examples_per_s": ch.info["batch_size"] / s, "xla_flags": ch.xla_flags, **ch.extra}
      if args.real:
        row.update(real_step_s=median(ch.real), real_step_times=ch.real,
                   real_over_synthetic=median(ch.real) / s, data=args.real)
      if "flops_xla" in row:
        row["gflop_per_example"] = row["flops_xla"] / row["batch_size"] / 1e9
        row["gflops"] = row["flops_xla"] / s / 1e9
      rows.append(row)
    base = rows[-len(children)]["examples_per_s"]
    for row in rows[-len(children):]:
      row["vs_first"] = row["examples_per_s"] / base
  print(f"CPU: {peak.get('model', '?')}, {peak.get('cores', '?')} cores; command: "
        f"{' '.join([os.path.basename(sys.argv[0])] + sys.argv[1:])}")
  print(f"{'checkout:preset':<22} {'grid':>4} {'mod':>3} {'batch':>5} {'first s':>8} "
        f"{'step s':>7} {'ex/s':>6} {'×first':>6} {'real/syn':>8} {'GF/ex':>6} {'GF/s':>6} "
        f"{'peak MiB':>8}")
  variants = sorted({r["xla_flags"] for r in rows if r["xla_flags"]})
  for i, v in enumerate(variants):
    print(f"flags {i + 1}: {v}")
  for r in rows:
    name = f"{os.path.basename(r['checkout'])}:{os.path.basename(r['preset'])[:-3]}"
    if args.xla_flags:
      name += f"+f{variants.index(r['xla_flags']) + 1}" if r["xla_flags"] else "+f0"
    print(f"{name[:22]:<22} {r['grid']:>4} {r['modules']:>3} {r['batch_size']:>5} "
          f"{r['first_step_s']:>8.1f} {r['step_s']:>7.3f} {r['examples_per_s']:>6.2f} "
          f"{r['vs_first']:>6.2f} {r.get('real_over_synthetic', float('nan')):>8.3f} "
          f"{r.get('gflop_per_example', float('nan')):>6.2f} {r.get('gflops', float('nan')):>6.1f} "
          f"{r['peak_rss_mib']:>8.0f}")
  if args.peak and peak:
    p = rows[0].get("probe", {}) if rows else {}
    conv = p.get("conv", {})
    print(f"nominal fp32 peak {peak['gflops']:.0f} GFLOP/s ({peak['cores']} cores × 2 FMA × "
          f"{peak['lanes']} lanes × 2 × {peak['mhz']:.0f} MHz; AMX {peak['amx']}); measured: "
          f"2048² matmul {p.get('matmul_gflops', float('nan')):.1f} GFLOP/s, best 3³ conv "
          f"(fwd+grads) {conv.get('gflops', float('nan')):.1f} GFLOP/s "
          f"({conv.get('cin')}→{conv.get('cout')} at {conv.get('size')}³ × batch)")
  print(f"backend: {rows[0]['backend'] if rows else '?'}")
  if args.json:
    with open(args.json, "w") as f:
      json.dump({"cpu": peak, "command": sys.argv, "rows": rows}, f, indent=1)


if __name__ == "__main__":
  main()
