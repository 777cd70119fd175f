"""A small corpus of hostile inputs for the CLI, and the cases that feed them to it.

``build(root)`` writes the files under `root` and returns `Case`s: the arguments of one
``jaxskel`` call, the file its one-line error must name, and whether the case is slow.  Each
class of the README's promise is covered: empty, truncated and garbage files, NaN and extreme
coordinates, cyclic rigs, files lying about their sizes (zip bombs, .npy headers, glTF), paths
pointing outside their folder, outputs that would overwrite an input or cannot be written, and
broken model folders and configs.  ``tests/test_hostile_inputs.py`` runs them.

    python tests/hostile_corpus.py DIR      # write the corpus and print the cases
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import shutil
import struct
import sys
import zipfile
from pathlib import Path

import numpy as np

TETRA = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
RIG = "joints root 0.2 0.2 0.2\njoints tip 0.3 0.3 0.3\nroot root\nhier root tip\n"


@dataclasses.dataclass(frozen=True)
class Case:
  id: str
  argv: tuple[str, ...]
  blame: str          # the file (or setting) the error line must name
  outputs: tuple[str, ...] = ()  # must not exist afterwards
  slow: bool = False


def _write(path: Path, data: bytes | str) -> Path:
  path.parent.mkdir(parents=True, exist_ok=True)
  if isinstance(data, str):
    path.write_text(data)
  else:
    path.write_bytes(data)
  return path


def zip_bomb(path: Path, *, name: str = "sdf.npy", shape=(1024, 1024, 256), dtype="<f4") -> Path:
  """A valid .npz whose one member (an .npy of zeros) inflates to prod(shape) * itemsize bytes
  (1 GiB by default) but takes about a megabyte on disk.  Written directly (the deflate stream
  of one 16 MiB block of zeros after a full flush, repeated), so it costs well under a second."""
  import zlib

  header = io.BytesIO()
  np.lib.format.write_array_header_1_0(header, {"descr": dtype, "fortran_order": False,
                                                "shape": tuple(shape)})
  header = header.getvalue()
  nbytes = int(np.prod(shape)) * np.dtype(dtype).itemsize
  if nbytes + len(header) >= 2**32:
    raise ValueError("zip_bomb writes no zip64 records: keep it under 4 GiB")
  block = 1 << 24
  co = zlib.compressobj(9, zlib.DEFLATED, -15)
  parts = [co.compress(header) + co.flush(zlib.Z_FULL_FLUSH)]
  zeros = bytes(block)
  piece = co.compress(zeros) + co.flush(zlib.Z_FULL_FLUSH)
  crc = zlib.crc32(header)
  full, rest = divmod(nbytes, block)
  for _ in range(full):
    crc = zlib.crc32(zeros, crc)
  parts.append(piece * full)
  if rest:
    parts.append(co.compress(bytes(rest)))
    crc = zlib.crc32(bytes(rest), crc)
  parts.append(co.flush())
  data = b"".join(parts)
  size = nbytes + len(header)
  fname = name.encode()
  local = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 8, 0, 0x21, crc, len(data), size,
                      len(fname), 0) + fname
  central = struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, 8, 0, 0x21, crc, len(data),
                        size, len(fname), 0, 0, 0, 0, 0, 0) + fname
  end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, 1, 1, len(central), len(local) + len(data), 0)
  return _write(path, local + data + central + end)


def lying_npz(path: Path, *, shape=(100_000, 100_000, 100)) -> Path:
  """An .npz whose .npy header claims a huge shape over a few bytes of data."""
  path.parent.mkdir(parents=True, exist_ok=True)
  with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
    with z.open("sdf.npy", "w") as f:
      np.lib.format.write_array_header_1_0(f, {"descr": "<f4", "fortran_order": False,
                                               "shape": tuple(shape)})
      f.write(b"\0" * 64)
  return path


def glb(path: Path, json_obj: dict, bin_chunk: bytes = b"") -> Path:
  j = json.dumps(json_obj).encode()
  j += b" " * (-len(j) % 4)
  body = struct.pack("<II", len(j), 0x4E4F534A) + j
  if bin_chunk:
    bin_chunk += b"\0" * (-len(bin_chunk) % 4)
    body += struct.pack("<II", len(bin_chunk), 0x004E4942) + bin_chunk
  return _write(path, struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body)


def broken_models(root: Path, source: str) -> dict[str, Path]:
  """Copies of the model folder `source`, each broken one way."""
  out = {}

  def make(name, fn):
    d = root / "models" / name
    if d.exists():
      shutil.rmtree(d)
    shutil.copytree(source, d)
    fn(d)
    out[name] = d

  def edit(**changes):
    def fn(d):
      meta = json.loads((d / "model.json").read_text())
      for key, value in changes.items():
        section, _, field = key.partition("__")
        if field:
          meta[section][field] = value
        elif value is None:
          meta.pop(section)
        else:
          meta[section] = value
      (d / "model.json").write_text(json.dumps(meta))
    return fn

  def truncate_params(d):
    for p in sorted((d / "params").rglob("*")):
      if p.is_file() and p.stat().st_size > 10_000 and "ocdbt" in str(p.relative_to(d)):
        with open(p, "r+b") as f:
          f.truncate(p.stat().st_size // 3)

  make("truncated_json", lambda d: (d / "model.json").write_text(
      (d / "model.json").read_text()[:40]))
  make("binary_json", lambda d: (d / "model.json").write_bytes(os.urandom(256)))
  make("no_model_key", edit(model=None))
  make("no_params", lambda d: shutil.rmtree(d / "params"))
  make("params_metadata_truncated", lambda d: (d / "params" / "_METADATA").write_text("{"))
  make("params_truncated", truncate_params)
  make("bad_grid", edit(model__grid=47))
  make("grid_wrong_type", edit(model__grid="large"))
  make("channel_out_of_range", edit(channels=[0, 1, 2, 3, 9]))
  make("shape_mismatch", edit(model__stem_features=12))
  return out


def build(root: str | os.PathLike, *, model: str | None = None) -> list[Case]:
  """Writes the corpus under `root`; returns the cases (the model-folder cases only when
  `model`, a model folder to break, is given)."""
  root = Path(root)
  cases: list[Case] = []
  r = lambda *p: str(root.joinpath(*p))

  mesh = _write(root / "ok" / "m.obj", TETRA)
  rig = _write(root / "ok" / "m_rig.txt", RIG)

  # --- meshes: empty, garbage, truncated, NaN, extreme, out of range, degenerate
  meshes = {
      "empty.obj": "",
      "garbage.obj": os.urandom(4096),
      "truncated.obj": TETRA[:37],
      "nan.obj": TETRA.replace("v 1 0 0", "v nan 0 0"),
      "inf.obj": TETRA.replace("v 1 0 0", "v inf 0 0"),
      "extreme.obj": TETRA.replace("v 1 0 0", "v 1e308 0 0").replace("v 0 0 0", "v -1e308 0 0"),
      "out_of_range.obj": TETRA + "f 1 2 99\n",
      "degenerate.obj": "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n",
      "no_faces.obj": "v 0 0 0\nv 1 0 0\nv 0 1 0\n",
      "empty.glb": b"",
      "garbage.glb": b"glTF" + os.urandom(200),
      "lying_length.glb": b"glTF" + struct.pack("<II", 2, 2**31) + b"\0" * 20,
      "empty.ply": "",
      "garbage.stl": os.urandom(300),
  }
  for name, data in meshes.items():
    _write(root / "meshes" / name, data)
    stem = os.path.splitext(name)[0]
    cases.append(Case(f"features-{name}", ("features", r("meshes", name), "-o",
                                           r("out", f"{stem}.npz"), "--resolution", "16"),
                      name, (r("out", f"{stem}.npz"),)))
  cases.append(Case("info-extreme", ("info", r("meshes", "extreme.obj")), "extreme.obj"))
  # 10⁶ faces against a limit of 1,000: refused after the first lines over it, not parsed whole
  _write(root / "meshes" / "long.obj", TETRA + "f 1 2 3\n" * 1_000_000)
  cases.append(Case("info-long-obj", ("info", r("meshes", "long.obj"), "--max-faces", "1000"),
                    "long.obj"))
  cases.append(Case("bind-extreme", ("bind", r("meshes", "extreme.obj"), str(rig), "-o",
                                     r("out", "x.json")), "extreme.obj", (r("out", "x.json"),)))

  # --- rigs: cyclic, unknown parent, garbage, empty, NaN
  rigs = {
      "cyclic_rig.txt": "joints a 0 0 0\njoints b 1 0 0\nroot a\nhier a b\nhier b a\n",
      "unknown_parent_rig.txt": "joints a 0 0 0\njoints b 1 0 0\nroot a\nhier zz b\n",
      "empty_rig.txt": "",
      "garbage_rig.txt": os.urandom(500),
      "nan_rig.txt": RIG.replace("0.3 0.3 0.3", "nan 0 0"),
      # a declared vertex index far beyond the lines that back it (dense weights of 10⁹ rows)
      "huge_vid_rig.txt": "joints a 0 0 0\njoints b 0 1 0\nroot a\nhier a b\n"
                          "skin 1000000000 a 1\n",
  }
  for name, data in rigs.items():
    _write(root / "rigs" / name, data)
    cases.append(Case(f"bind-{name}", ("bind", str(mesh), r("rigs", name), "-o",
                                       r("out", "b.json")), name, (r("out", "b.json"),)))
  # a 10⁵-joint chain: read in linear time, and refused by the GLB writer's joint limit before
  # any skin-weight (bone-heat) work
  _write(root / "rigs" / "long_chain_rig.txt", "".join(
      f"joints j{i} 0 {i} 0\n" for i in range(100_000)) + "root j0\n" + "".join(
      f"hier j{i - 1} j{i}\n" for i in range(1, 100_000)))
  cases.append(Case("bind-long-chain-glb", ("bind", str(mesh), r("rigs", "long_chain_rig.txt"),
                                            "-o", r("out", "chain.glb")), "chain.glb",
                    (r("out", "chain.glb"),)))
  _write(root / "rigs" / "bad.json", '{"format": "jaxskel-skeleton/1", "joints": [[0,0,0]], '
         '"parents": [0]}')
  cases.append(Case("bind-self-parent-json", ("bind", str(mesh), r("rigs", "bad.json"), "-o",
                                              r("out", "b.json")), "bad.json",
                    (r("out", "b.json"),)))

  # --- feature volumes: zip bomb, lying header, not a zip, truncated zip
  zip_bomb(root / "npz" / "bomb.npz")
  lying_npz(root / "npz" / "lying.npz")
  _write(root / "npz" / "notzip.npz", os.urandom(1000))
  _write(root / "npz" / "empty.npz", b"")
  good = root / "npz" / "good.npz"
  with zipfile.ZipFile(good, "w") as z:
    z.writestr("sdf.npy", b"\x93NUMPY" + os.urandom(300))
  _write(root / "npz" / "truncated.npz", good.read_bytes()[:150])
  for name in ("bomb.npz", "lying.npz", "notzip.npz", "empty.npz", "good.npz", "truncated.npz"):
    cases.append(Case(f"show-{name}", ("show", r("npz", name), "-o", r("out", "s.png")), name,
                      (r("out", "s.png"),)))

  # --- outputs that would destroy an input, or cannot be written
  link = root / "links" / "m_link.npz"
  link.parent.mkdir(parents=True, exist_ok=True)
  if not link.exists():
    os.symlink(mesh, link)
  hard = root / "links" / "m_hard.npz"
  if not hard.exists():
    os.link(mesh, hard)
  _write(root / "glb" / "in.glb", b"glTF" + os.urandom(64))
  in_glb = r("glb", "in.glb")
  glb_link = root / "links" / "in_link.txt"
  if not glb_link.exists():
    os.symlink(in_glb, glb_link)
  (root / "a_folder.npz").mkdir(exist_ok=True)
  _write(root / "a_file", "x")
  cases += [
      Case("features-o-input", ("features", str(mesh), "-o", str(mesh)), "m.obj"),
      Case("features-o-symlink-to-input", ("features", str(mesh), "-o", str(link)),
           "m_link.npz"),
      Case("features-o-hardlink-of-input", ("features", str(mesh), "-o", str(hard)),
           "m_hard.npz"),
      Case("convert-rig-out-input", ("convert", in_glb, "--rig-out", in_glb), "in.glb"),
      Case("convert-mesh-out-input", ("convert", in_glb, "--mesh-out", in_glb), "in.glb"),
      Case("convert-rig-out-symlink", ("convert", in_glb, "--rig-out", str(glb_link)),
           "in_link.txt"),
      Case("bind-o-skeleton", ("bind", str(mesh), str(rig), "-o", str(rig)), "m_rig.txt"),
      Case("predict-o-input", ("predict", in_glb, "-o", in_glb), "in.glb"),
      Case("features-o-folder", ("features", str(mesh), "-o", r("a_folder.npz")),
           "a_folder.npz"),
      Case("features-o-under-a-file", ("features", str(mesh), "-o", r("a_file", "x.npz")),
           "x.npz"),
      Case("features-o-proc", ("features", str(mesh), "-o", "/proc/jaxskel-x.npz"), "/proc"),
      Case("features-o-unknown-ext", ("features", str(mesh), "-o", r("out", "x.xyz")),
           "x.xyz", (r("out", "x.xyz"),)),
      Case("show-o-unknown-ext", ("show", str(good), "-o", r("out", "x.xyz")), "x.xyz"),
      Case("bind-o-unknown-ext", ("bind", str(mesh), str(rig), "-o", r("out", "x.zzz")),
           "x.zzz"),
      Case("convert-mesh-out-unknown-ext", ("convert", in_glb, "--mesh-out",
                                            r("out", "x.abc")), "x.abc"),
      Case("predict-o-unknown-ext", ("predict", str(mesh), "-o", r("out", "x.obj")), "x.obj"),
  ]

  # --- configs: unknown field, wrong type, broken file, bad override
  cfgs = {
      "unknown_field.py": ("from jaxskel import train\n"
                           "def get_config(arg=None):\n"
                           "  return train.ExperimentConfig(nonsense=1)\n"),
      "wrong_type.py": ("from jaxskel import train\n"
                        "def get_config(arg=None):\n"
                        "  return train.ExperimentConfig(data=train.DataConfig(batch_size='four'))\n"),
      "syntax.py": "def get_config(:\n",
      "not_a_config.py": "def get_config(arg=None):\n  return 42\n",
  }
  for name, text in cfgs.items():
    _write(root / "configs" / name, text)
    cases.append(Case(f"info-model-{name}", ("info", "--model", r("configs", name)), name))
    cases.append(Case(f"train-{name}", ("train", "--config", r("configs", name), "--workdir",
                                        r("out", "run")), name, (r("out", "run"),)))
  _write(root / "configs" / "ok.py", "from jaxskel import train\n"
         "def get_config(arg=None):\n"
         f"  return train.ExperimentConfig(data=train.DataConfig(dir={r('no_such_data')!r}))\n")
  cases += [
      Case("train-override-wrong-type", ("train", "--config", r("configs", "ok.py"),
                                         "--workdir", r("out", "run"),
                                         "--cfg.data.batch_size=four"), "batch_size",
           (r("out", "run"),)),
      Case("train-override-unknown", ("train", "--config", r("configs", "ok.py"), "--workdir",
                                      r("out", "run"), "--cfg.data.nonsense=1"), "nonsense",
           (r("out", "run"),)),
      Case("train-missing-data", ("train", "--config", r("configs", "ok.py"), "--workdir",
                                  r("out", "run")), "no_such_data", (r("out", "run"),)),
  ]

  # --- a dataset whose index names a file outside the output folder
  ds = root / "dataset"
  _write(ds / "manifest.json", json.dumps({"format": "jaxskel-dataset/1", "resolution": 16,
                                           "splits": {}}))
  _write(ds / "index" / "test.jsonl", json.dumps({"name": "../escaped"}) + "\n")
  _write(ds / "items" / "..%2fescaped.json", "{}")
  cases.append(Case("export-escaping-name", ("data", "export", str(ds), "-o", r("out", "exp")),
                    "test.jsonl", (r("out", "exp"), r("out", "escaped.obj"))))

  # --- model folders
  if model is not None:
    for name, d in broken_models(root, model).items():
      slow = name == "shape_mismatch"  # the network runs before the mismatch shows
      blame = f"models/{name}"
      cases.append(Case(f"predict-model-{name}", ("predict", str(mesh), "-o",
                                                  r("out", f"p_{name}.json"), "--checkpoint",
                                                  str(d)), blame,
                        (r("out", f"p_{name}.json"),), slow))
    cases.append(Case("evaluate-model-truncated_json", (
        "evaluate", "--data", r("ok"), "--checkpoint", r("models", "truncated_json"), "-o",
        r("out", "e.csv")), "models/truncated_json", (r("out", "e.csv"),)))
    cases.append(Case("tune-model-no_params", (
        "tune", "--data", r("ok"), "--checkpoint", r("models", "no_params"), "-o",
        r("out", "t.csv")), "models/no_params", (r("out", "t.csv"), r("out", "t.md"))))
  return cases


if __name__ == "__main__":
  sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
  from jaxskel.inference import default_model_path

  for case in build(sys.argv[1] if len(sys.argv) > 1 else "hostile", model=default_model_path()):
    print(f"{case.id:40s} jaxskel {' '.join(case.argv)}")
