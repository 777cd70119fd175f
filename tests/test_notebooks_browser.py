"""The notebooks in a real browser: JupyterLab on 127.0.0.1, each notebook opened in headless
Chromium (Debian's ``chromium`` driven by the Playwright Python package; never a downloaded
browser), all cells run through JupyterLab's own command, and the rendered page checked: no
error output, the volumes notebook's slice slider moves the picture, the skeletons notebook's
plotly 3D view holds the mesh and both skeletons. A passing run saves one screenshot per
notebook: to docs/notebooks/NAME.png (the pictures the README shows) with
JAXSKEL_SAVE_SCREENSHOTS=1, otherwise to a temporary folder, so that a test run leaves the
checkout as it was.

Inputs are those of tests/test_notebooks.py (its fixtures): the shipped model (or a tiny
random-weight one), a procedural character, a fake training workdir and sweep."""

from __future__ import annotations

import os
import secrets
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import pytest

from tests.test_notebooks import model_path, training_dirs  # noqa: F401  (fixtures)

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = ROOT / "notebooks"
DOC_SHOTS = ROOT / "docs" / "notebooks"
CHROMIUM = "/usr/bin/chromium"
# --headless etc. as asked; SwiftShader gives WebGL (plotly's 3D scenes) without a GPU.
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
SERVER_START = 120   # s for JupyterLab to answer
RUN_ALL = 300        # s for a notebook's cells to run (each takes well under a minute on 2 cores)
UI = 60_000          # ms for a page element or a widget's redraw

pytestmark = pytest.mark.timeout(900)


def _requirements():
  if not os.access(CHROMIUM, os.X_OK):
    pytest.skip(f"{CHROMIUM} is missing (Debian's chromium; .ci/run installs it as root)")
  pytest.importorskip("jupyterlab", reason="jupyterlab is not installed (dev extra)")
  pytest.importorskip("playwright.sync_api", reason="playwright is not installed (dev extra)")
  pytest.importorskip("ipykernel", reason="ipykernel is not installed (dev extra)")


def _free_port() -> int:
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    return s.getsockname()[1]


@pytest.fixture(scope="module")
def lab(tmp_path_factory, model_path, training_dirs):  # noqa: F811
  """(base URL, token): a JupyterLab serving a copy of notebooks/ on 127.0.0.1."""
  _requirements()
  root = tmp_path_factory.mktemp("lab")
  nb_dir = root / "notebooks"
  nb_dir.mkdir()
  for p in NOTEBOOKS.glob("*.ipynb"):
    shutil.copy(p, nb_dir / p.name)
  settings = root / "settings" / "@jupyterlab" / "apputils-extension"
  settings.mkdir(parents=True)  # no "get notified about Jupyter news?" toast over the page
  (settings / "notification.jupyterlab-settings").write_text('{"fetchNews": "false"}')
  workdir, sweep_dir = training_dirs
  port, token = _free_port(), secrets.token_hex(16)
  env = {**os.environ, "JAXSKEL_NOTEBOOK_MODEL": model_path,
         "JAXSKEL_NOTEBOOK_WORKDIR": workdir, "JAXSKEL_NOTEBOOK_SWEEP": sweep_dir,
         "JUPYTER_CONFIG_DIR": str(root / "config"), "JUPYTER_RUNTIME_DIR": str(root / "rt"),
         "IPYTHONDIR": str(root / "ipython")}
  log = open(root / "lab.log", "w")
  proc = subprocess.Popen(
      [sys.executable, "-m", "jupyter", "lab", "--no-browser", f"--port={port}",
       "--ServerApp.port_retries=0", f"--IdentityProvider.token={token}",
       "--ServerApp.ip=127.0.0.1", "--ServerApp.terminals_enabled=False",
       "--LabApp.extension_manager=readonly",
       f"--ServerApp.root_dir={nb_dir}", "--LabApp.expose_app_in_browser=True",
       f"--LabApp.workspaces_dir={root / 'workspaces'}",
       f"--LabApp.user_settings_dir={root / 'settings'}", "--LabApp.news_url=",
       "--LabApp.check_for_updates_class=jupyterlab.NeverCheckForUpdate",
       *(["--allow-root"] if os.geteuid() == 0 else [])],
      cwd=nb_dir, env=env, stdout=log, stderr=subprocess.STDOUT)
  base = f"http://127.0.0.1:{port}"
  try:
    deadline = time.monotonic() + SERVER_START
    while True:
      assert proc.poll() is None, f"jupyter lab exited:\n{(root / 'lab.log').read_text()[-3000:]}"
      try:
        with urllib.request.urlopen(f"{base}/api/status?token={token}", timeout=5) as r:
          if r.status == 200:
            break
      except OSError:
        pass
      assert time.monotonic() < deadline, \
          f"jupyter lab did not answer in {SERVER_START} s:\n{(root / 'lab.log').read_text()[-3000:]}"
      time.sleep(0.5)
    yield base, token
  finally:
    proc.terminate()
    try:
      proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
      proc.kill()
      proc.wait(timeout=30)
    log.close()


@pytest.fixture(scope="module")
def browser(lab, tmp_path_factory):
  from playwright.sync_api import sync_playwright

  with sync_playwright() as pw:
    context = pw.chromium.launch_persistent_context(
        str(tmp_path_factory.mktemp("chromium-profile")), executable_path=CHROMIUM,
        headless=True, args=CHROMIUM_ARGS, viewport={"width": 1280, "height": 900})
    try:
      yield context
    finally:
      context.close()


# the notebook panel of PATH (found by path: a workspace may hold other tabs)
_NOTEBOOK_STATE = """(path) => {
  if (!window.jupyterapp) return null;
  const w = Array.from(window.jupyterapp.shell.widgets('main'))
      .find(w => w.context && w.context.path === path);
  if (!w || !w.content || !w.sessionContext) return null;
  const kernel = w.sessionContext.session && w.sessionContext.session.kernel;
  const cells = w.content.widgets.filter(c => c.model.type === 'code');
  return {kernel: kernel ? kernel.status : null,
          counts: cells.map(c => c.model.executionCount),
          errors: cells.flatMap((c, i) => c.model.outputs.toJSON()
              .filter(o => o.output_type === 'error').map(o => [i, o.ename, o.evalue]))};
}"""


def _open_and_run(browser, lab, name: str):
  """Open NAME.ipynb in JupyterLab, run all cells, wait until every code cell has run."""
  base, token = lab
  page = browser.new_page()
  page.set_default_timeout(UI)
  path = f"{name}.ipynb"
  # a workspace of its own, reset: only this notebook open
  page.goto(f"{base}/lab/workspaces/{name}/tree/{path}?reset&token={token}",
            wait_until="domcontentloaded")
  page.wait_for_selector(".jp-Notebook .jp-Cell", timeout=UI)
  # the kernel has started (idle) before the run is asked for
  page.wait_for_function(f"""(path) => {{ const s = ({_NOTEBOOK_STATE})(path);
                                          return s && s.kernel === 'idle'; }}""",
                         arg=path, timeout=UI * 2)
  page.evaluate("() => window.jupyterapp.commands.execute('application:toggle-left-area')")
  page.evaluate("() => window.jupyterapp.commands.execute('notebook:run-all-cells')")
  deadline = time.monotonic() + RUN_ALL
  while True:  # every code cell has run and the kernel is idle again
    state = page.evaluate(_NOTEBOOK_STATE, path)
    if state and state["kernel"] == "idle" and state["counts"] \
        and all(c is not None for c in state["counts"]):
      break
    assert time.monotonic() < deadline, f"{name}.ipynb did not finish in {RUN_ALL} s: {state}"
    page.wait_for_timeout(500)
  state = page.evaluate(_NOTEBOOK_STATE, path)
  assert not state["errors"], f"{name}.ipynb: error outputs {state['errors']}"
  tracebacks = page.locator('.jp-OutputArea-output[data-mime-type="application/vnd.jupyter.stderr"]',
                            has_text="Traceback")
  assert tracebacks.count() == 0, f"{name}.ipynb: {tracebacks.first.inner_text()[:2000]}"
  errors = page.locator(".jp-RenderedText", has_text="Error")
  assert errors.count() == 0, f"{name}.ipynb: {errors.first.inner_text()[:2000]}"
  return page


def _screenshot(page, name: str):
  folder = (DOC_SHOTS if os.environ.get("JAXSKEL_SAVE_SCREENSHOTS") == "1"
            else Path(tempfile.gettempdir()) / "jaxskel-notebook-screenshots")
  folder.mkdir(parents=True, exist_ok=True)
  page.screenshot(path=str(folder / f"{name}.png"))


def _scroll_to(page, locator):
  locator.evaluate("e => e.scrollIntoView({block: 'start'})")
  locator.wait_for(state="visible")


def _wait_idle(page, path: str, settle: float = 2.0):
  """Until the kernel has been idle for SETTLE seconds (a slider's redraws are several
  requests: idle for a moment between them)."""
  deadline, since = time.monotonic() + UI / 1000 * 2, None
  while True:
    state = page.evaluate(_NOTEBOOK_STATE, path)
    now = time.monotonic()
    if state and state["kernel"] == "idle":
      since = since or now
      if now - since >= settle:
        return
    else:
      since = None
    assert now < deadline, f"{path}: the kernel did not go idle: {state}"
    page.wait_for_timeout(250)


def test_inspect_volumes_in_browser(browser, lab):
  page = _open_and_run(browser, lab, "inspect_volumes")
  slider = page.locator(".widget-slider", has=page.locator(".widget-label", has_text="slice"))
  slider.wait_for(state="attached")
  assert slider.count() == 1
  _scroll_to(page, slider)
  box = page.locator(".widget-vbox", has=slider).first
  # the VBox's children: the controls, the channels' Output, the probability maps' Output
  channels = box.locator(":scope > .widget-output").first
  picture = channels.locator("img").first
  picture.wait_for(state="visible")
  before_src = picture.get_attribute("src")
  before_png = picture.screenshot()
  readout = slider.locator(".widget-readout")
  value = int(readout.inner_text().strip())
  handle = slider.locator(".noUi-handle")
  handle.focus()
  for _ in range(2):  # two slices back (towards the body's middle for the screenshot)
    handle.press("ArrowLeft")
  assert int(readout.inner_text().strip()) == value - 2
  # the kernel redrew the channels at the new slice (a new image in that Output)
  channels.evaluate("e => { e.dataset.h12 = 'channels'; }")
  page.wait_for_function(
      """(old) => { const img = document.querySelector('[data-h12="channels"] img');
                    return img && img.complete && img.naturalWidth > 0
                        && img.getAttribute('src') !== old; }""",
      arg=before_src, timeout=UI * 2)
  _wait_idle(page, "inspect_volumes.ipynb")  # both views redrawn
  picture = channels.locator("img").first
  picture.wait_for(state="visible")
  after_png = picture.screenshot()
  assert picture.get_attribute("src") != before_src
  assert after_png != before_png
  _scroll_to(page, box)
  _screenshot(page, "inspect_volumes")
  page.close()


def test_skeletons_in_browser(browser, lab):
  page = _open_and_run(browser, lab, "skeletons")
  plot = page.locator(".js-plotly-plot").first
  plot.wait_for(state="attached", timeout=UI)
  _scroll_to(page, plot)
  traces = page.evaluate(
      "() => document.querySelector('.js-plotly-plot').data.map(t => [t.type, t.name])")
  types = [t for t, _ in traces]
  names = {n for _, n in traces}
  assert "mesh3d" in types, traces
  for sk in ("predicted", "reference"):
    assert {f"{sk} bones", f"{sk} joints"} <= names, traces
  # the 3D scenes drew (WebGL canvases), not plotly's "WebGL is not supported" message
  assert page.locator(".js-plotly-plot canvas").count() > 0
  assert page.locator(".js-plotly-plot", has_text="WebGL is not supported").count() == 0
  assert page.locator(".widget-slider", has=page.locator(".widget-label",
                                                          has_text="granularity")).count() == 1
  _screenshot(page, "skeletons")
  page.close()


def test_training_in_browser(browser, lab):
  page = _open_and_run(browser, lab, "training")
  images = page.locator(".jp-OutputArea-output img")
  images.first.wait_for(state="attached")
  assert images.count() >= 3
  _scroll_to(page, images.first)
  _screenshot(page, "training")
  page.close()
