"""A PyTorch mirror of `jaxskel.model.SkeletonNet`, built from (and loading) a Flax parameter tree.

Benchmark peer only (the `bench` extra): jaxskel itself never imports torch.  Every layer is
constructed from the Flax sub-tree of the same name, so the architecture follows the parameters
(a ResBlock has a skip convolution exactly when its Flax twin has `skip_conv`), and the weights are
copied over:

  * Conv   flax (kx, ky, kz, Cin, Cout)        → torch Conv3d (Cout, Cin, kx, ky, kz)
           (both are cross-correlations over the same spatial order: torch D, H, W = x, y, z);
  * ConvT  flax (Cin, 2, 2, 2, Cout)           → torch ConvTranspose3d (Cin, Cout, 2, 2, 2);
  * BN     scale/bias + running mean/var        → BatchNorm3d weight/bias/running_mean/var
           (torch momentum = 1 - flax momentum);
  * Dense  flax (in, out) kernel                → torch Linear weight (out, in).

Tensors are NCDHW (channels-last 3D memory format in the benchmark); `TorchSkeletonNet.forward`
takes the jaxskel layout (B, X, Y, Z, C) as a torch tensor *view* and returns the same list of
(joint, bone) logits, each (B, X, Y, Z).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


def _t(a) -> torch.Tensor:
  return torch.from_numpy(np.array(a, dtype=np.float32))


def conv_from(p: dict, stride: int = 1) -> nn.Conv3d:
  k = np.asarray(p["kernel"])  # (kx, ky, kz, cin, cout)
  ks, cin, cout = k.shape[0], k.shape[3], k.shape[4]
  # SAME padding: odd kernels pad (k-1)/2 on both sides; the stride-2 2³ convs need none.
  pad = 0 if stride > 1 else (ks - 1) // 2
  c = nn.Conv3d(cin, cout, ks, stride=stride, padding=pad, bias="bias" in p)
  with torch.no_grad():
    c.weight.copy_(_t(k.transpose(4, 3, 0, 1, 2)))
    if "bias" in p:
      c.bias.copy_(_t(p["bias"]))
  return c


def bn_from(p: dict, s: dict, momentum: float, eps: float) -> nn.BatchNorm3d:
  n = np.asarray(p["scale"]).shape[0]
  b = nn.BatchNorm3d(n, eps=eps, momentum=1.0 - momentum)
  with torch.no_grad():
    b.weight.copy_(_t(p["scale"]))
    b.bias.copy_(_t(p["bias"]))
    b.running_mean.copy_(_t(s["mean"]))
    b.running_var.copy_(_t(s["var"]))
  return b


class ConvBNReLU(nn.Module):
  def __init__(self, p, s, stride, cfg):
    super().__init__()
    self.conv = conv_from(p["Conv_0"], stride)
    self.bn = bn_from(p["BatchNorm_0"], s["BatchNorm_0"], cfg.bn_momentum, cfg.bn_epsilon)

  def forward(self, x):
    return torch.relu(self.bn(self.conv(x)))


class ResBlock(nn.Module):
  def __init__(self, p, s, cfg):
    super().__init__()
    m, e = cfg.bn_momentum, cfg.bn_epsilon
    self.c0, self.b0 = conv_from(p["Conv_0"]), bn_from(p["BatchNorm_0"], s["BatchNorm_0"], m, e)
    self.c1, self.b1 = conv_from(p["Conv_1"]), bn_from(p["BatchNorm_1"], s["BatchNorm_1"], m, e)
    self.skip = None
    if "skip_conv" in p:
      self.skip = nn.Sequential(conv_from(p["skip_conv"]), bn_from(p["skip_bn"], s["skip_bn"], m, e))

  def forward(self, x):
    y = torch.relu(self.b0(self.c0(x)))
    y = self.b1(self.c1(y))
    if self.skip is not None:
      x = self.skip(x)
    return torch.relu(y + x)


class Up(nn.Module):
  def __init__(self, pk, pb, sb, cfg):
    super().__init__()
    k = np.asarray(pk["kernel"])  # (cin, 2, 2, 2, cout)
    self.conv = nn.ConvTranspose3d(k.shape[0], k.shape[-1], 2, stride=2, bias=False)
    with torch.no_grad():
      self.conv.weight.copy_(_t(k.transpose(0, 4, 1, 2, 3)))
    self.bn = bn_from(pb, sb, cfg.bn_momentum, cfg.bn_epsilon)

  def forward(self, x):
    return torch.relu(self.bn(self.conv(x)))


class Head(nn.Module):
  def __init__(self, p, s, cfg):
    super().__init__()
    self.res = ResBlock(p["ResBlock_0"], s["ResBlock_0"], cfg)
    self.c0 = conv_from(p["Conv_0"])
    self.bn = bn_from(p["BatchNorm_0"], s["BatchNorm_0"], cfg.bn_momentum, cfg.bn_epsilon)
    self.drop = nn.Dropout(cfg.dropout)
    self.c1 = conv_from(p["Conv_1"])

  def forward(self, x):
    x = self.res(x)
    x = self.drop(torch.relu(self.bn(self.c0(x))))
    return self.c1(x)[:, 0]


class Hourglass(nn.Module):
  def __init__(self, p, s, cfg):
    super().__init__()
    self.cfg = cfg
    r = lambda i: ResBlock(p[f"ResBlock_{i}"], s[f"ResBlock_{i}"], cfg)
    self.down = nn.ModuleList(
        [ConvBNReLU(p[f"ConvBNReLU_{i}"], s[f"ConvBNReLU_{i}"], 2, cfg) for i in range(3)])
    self.res = nn.ModuleList([r(i) for i in range(10)])
    self.up = nn.ModuleList([Up(p[f"ConvTranspose_{i}"], p[f"BatchNorm_{i}"], s[f"BatchNorm_{i}"],
                                cfg) for i in range(3)])
    self.control = None
    if cfg.use_control:
      d = p["control_dense"]
      k = np.asarray(d["kernel"])
      self.control = nn.Linear(k.shape[0], k.shape[1])
      with torch.no_grad():
        self.control.weight.copy_(_t(k.T))
        self.control.bias.copy_(_t(d["bias"]))
    self.joint = Head(p["joint_head"], s["joint_head"], cfg)
    self.bone = Head(p["bone_head"], s["bone_head"], cfg)

  def forward(self, x, control):
    e0 = x
    e1 = self.res[0](self.down[0](e0))
    e2 = self.res[1](self.down[1](e1))
    e3 = self.res[2](self.down[2](e2))
    b = e3
    if self.control is not None:
      n = e3.shape[2]
      f = self.cfg.control_features
      c = control.reshape(-1, 1)
      if self.cfg.control == "dense":
        m = self.control(c).reshape(-1, n, n, n, f)
      else:
        m = self.control(c)[:, None, None, None, :].expand(-1, n, n, n, f)
      m = m.permute(0, 4, 1, 2, 3).contiguous(memory_format=torch.channels_last_3d)
      b = torch.cat([b, m], 1)
    b = self.res[3](b)
    d = self.res[4](b)
    d = self.up[0](d) + self.res[5](e2)
    d = self.res[6](d)
    d = self.up[1](d) + self.res[7](e1)
    d = self.res[8](d)
    d = self.up[2](d) + self.res[9](e0)
    return self.joint(d), self.bone(d)


class TorchSkeletonNet(nn.Module):
  """The stack, from jaxskel (params, state) and its `ModelConfig`."""

  def __init__(self, params, state, cfg):
    super().__init__()
    self.cfg = cfg
    self.stem = ConvBNReLU(params["stem_conv"], state["stem_conv"], 1, cfg)
    self.stem_res = ResBlock(params["stem_res"], state["stem_res"], cfg)
    self.modules_ = nn.ModuleList([Hourglass(params[f"module_{m}"], state[f"module_{m}"], cfg)
                                   for m in range(cfg.num_modules)])

  def forward(self, volume, control):
    """volume: (B, C, X, Y, Z) (use channels_last_3d memory); returns [(joint, bone)] (B, X, Y, Z)."""
    s1 = self.stem_res(self.stem(volume))
    inp, first, outs = s1, None, []
    for mod in self.modules_:
      j, b = mod(inp, control)
      outs.append((j, b))
      probs = torch.stack([torch.sigmoid(j), torch.sigmoid(b)], 1)
      if first is None:
        first = probs
      prev = first if self.cfg.stacking == "refine_first" else probs
      inp = torch.cat([s1, prev], 1)
    return outs


def to_torch_volume(volume: np.ndarray) -> torch.Tensor:
  """(B, X, Y, Z, C) numpy → (B, C, X, Y, Z) tensor in channels-last-3d memory (no reordering of
  the bytes: channels-last NCDHW *is* the jaxskel layout)."""
  t = torch.from_numpy(np.ascontiguousarray(volume, dtype=np.float32))
  return t.permute(0, 4, 1, 2, 3)


def build(params, state, cfg, *, channels_last: bool = True) -> TorchSkeletonNet:
  net = TorchSkeletonNet(params, state, cfg)
  if channels_last:
    net = net.to(memory_format=torch.channels_last_3d)
  return net
