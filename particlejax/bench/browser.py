"""A headless Chromium for the browser tests and the live view's frame-rate
benchmark, and a minimal front end for a widget.

`open_browser()` starts the system's Chromium under playwright (playwright's own
browser download is not used). `Frontend(page, widget)` hosts an anywidget's ESM
in a page and carries its model over playwright to the Python widget object, the
way Jupyter's comm does: the widget's own `send`, `on_msg` and trait sync run
unchanged, only the transport is this one.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import tempfile
from contextlib import contextmanager

INSTALL = (
    "the browser tests need Chromium and playwright: `apt-get install -y chromium` "
    "(Debian's package, /usr/bin/chromium) and `pip install playwright` (in the "
    "test extra); playwright's own browser download is not needed. Or point "
    "$PARTICLEJAX_CHROMIUM at a Chromium binary."
)
# Flags for a closed network: no background connections, no first-run work.
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def chromium() -> str:
    """The Chromium binary's path; RuntimeError saying how to install one."""
    for path in (
        os.environ.get("PARTICLEJAX_CHROMIUM"),
        shutil.which("chromium"),
        shutil.which("chromium-browser"),
        shutil.which("google-chrome"),
    ):
        if path and os.path.exists(path):
            return path
    raise RuntimeError(f"no Chromium found: {INSTALL}")


@contextmanager
def open_browser():
    """A fresh headless Chromium (its own profile folder), yielded as a
    playwright Browser; closed afterwards."""
    path = chromium()
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as e:
        raise RuntimeError(f"playwright does not import ({e}): {INSTALL}") from None
    with tempfile.TemporaryDirectory() as profile, sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            profile, executable_path=path, headless=True, args=FLAGS
        )
        try:
            yield context
        finally:
            context.close()


# The page side: the small part of anywidget's model API that a widget's ESM
# uses (get, set, save_changes, on, off, send), over two bindings.
_HOST = r"""
<!DOCTYPE html><html><head><meta charset="utf-8"></head><body>
<div id="widget"></div>
<script type="module">
const state = STATE;
const handlers = {};
const changed = new Set();
const fire = (name, ...args) => (handlers[name] || []).forEach((f) => f(...args));
const model = {
  get: (k) => state[k],
  set: (k, v) => { state[k] = v; changed.add(k); fire("change:" + k); },
  save_changes: () => {
    const patch = {};
    for (const k of changed) patch[k] = state[k];
    changed.clear();
    window.pjToKernel(JSON.stringify({ method: "update", state: patch }), []);
  },
  on: (name, f) => { (handlers[name] = handlers[name] || []).push(f); },
  off: (name, f) => { handlers[name] = (handlers[name] || []).filter((g) => g !== f); },
  send: (content, callbacks, buffers) => {
    window.pjToKernel(JSON.stringify({ method: "custom", content }), []);
  },
};
window.pjFromKernel = (text, buffers) => {
  const data = JSON.parse(text);
  const bufs = buffers.map((b64) => {
    const bytes = Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
    return new DataView(bytes.buffer);
  });
  if (data.method === "update") {
    for (const [k, v] of Object.entries(data.state)) {
      state[k] = v;
      fire("change:" + k);
    }
  } else if (data.method === "custom") {
    fire("msg:custom", data.content, bufs);
  }
};
const url = URL.createObjectURL(new Blob([ESM], { type: "text/javascript" }));
const mod = await import(url);
const widget = mod.default;
const el = document.getElementById("widget");
if (widget.initialize) await widget.initialize({ model });
await widget.render({ model, el });
window.pjReady = true;
</script></body></html>
"""


class Frontend:
    """A page hosting `widget`'s ESM, its model bridged to the Python object.

    Kernel-to-page messages queue up (the widget sends from its stepping thread)
    and reach the page when `pump()` runs, on the thread that owns the page;
    page-to-kernel messages reach the widget's comm at once, inside a pump.
    """

    def __init__(self, page, widget):
        import base64

        self.page, self.widget = page, widget
        self.outbox: queue.Queue = queue.Queue()
        self._b64 = lambda b: base64.b64encode(bytes(b)).decode("ascii")
        comm = widget.comm
        comm.publish_msg = self._publish  # the kernel's side of the comm: ours
        page.expose_function("pjToKernel", self._receive)
        state = {
            k: v
            for k, v in widget.get_state().items()
            if k not in ("_esm", "_css") and not k.startswith("_view")
        }
        html = _HOST.replace("STATE", json.dumps(state).replace("</", "<\\/")).replace(
            "ESM", json.dumps(widget._esm).replace("</", "<\\/")
        )
        page.set_content(html)
        page.wait_for_function("window.pjReady === true")

    def _publish(self, msg_type, data=None, metadata=None, buffers=None, **keys):
        if msg_type == "comm_msg" and data is not None:
            self.outbox.put((json.dumps(data), [self._b64(b) for b in buffers or []]))

    def _receive(self, text, buffers):
        data = json.loads(text)
        self.widget.comm.handle_msg(
            {
                "content": {"data": data, "comm_id": self.widget.comm.comm_id},
                "buffers": [],
                "metadata": {},
            }
        )

    def pump(self, seconds: float = 0.0) -> int:
        """Deliver the queued kernel messages to the page for `seconds` (at least
        once); returns how many were delivered."""
        import time

        count, end = 0, time.perf_counter() + seconds
        while True:
            try:
                text, buffers = self.outbox.get(timeout=0.005)
            except queue.Empty:
                self.page.wait_for_timeout(1)
            else:
                self.page.evaluate(
                    "([t, b]) => window.pjFromKernel(t, b)", [text, buffers]
                )
                count += 1
            if time.perf_counter() >= end:
                return count
