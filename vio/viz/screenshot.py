"""A PNG of the rerun web viewer showing a recording, taken with headless Chromium (for docs and the README).

Development helper, not part of the pipeline: it needs a ``chromium`` binary (Debian: ``apt-get install
chromium``), which vio does not install. Usage::

    .venv/bin/python -m vio.viz.screenshot RECORDING.rrd docs/img/viewer.png [--wait 60]

What it does: starts ``rerun --web-viewer RECORDING.rrd --bind 127.0.0.1`` (the SDK-bundled web viewer on
``http://127.0.0.1:<web_port>`` fed by a gRPC server on ``<grpc_port>``), starts Chromium headless with the
DevTools protocol, opens the viewer, waits ``wait`` seconds of *real* time (the viewer is a WebAssembly app
rendered by SwiftShader, Chromium's software WebGL; ``--virtual-time-budget`` does not give it time to
compile and draw) and captures the page. Both processes are stopped afterwards.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from pathlib import Path

from vio.errors import VioError

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-background-networking", "--disable-component-update",
                  "--disable-sync", "--no-first-run", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def _rerun_binary() -> str:
    from vio.viz.rerun_log import rerun_binary

    exe = rerun_binary()
    if exe is None:
        raise VioError("no rerun binary found (pip install rerun-sdk)")
    return exe


def _wait_http(url: str, timeout_s: float) -> None:
    t0 = time.time()
    while True:
        try:
            urllib.request.urlopen(url, timeout=2).read(100)
            return
        except OSError:
            if time.time() - t0 > timeout_s:
                raise VioError(f"{url} did not come up within {timeout_s:.0f} s") from None
            time.sleep(0.3)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)  # the process group we started (start_new_session=True)
        proc.wait(timeout=10)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def capture(url: str, out_png: str | Path, *, wait_s: float = 60.0, width: int = 1600, height: int = 1000,
            chromium: str = "chromium", debug_port: int = 9333) -> Path:
    """Open ``url`` in headless Chromium, wait ``wait_s`` seconds, save a ``width x height`` PNG."""
    from tornado.ioloop import IOLoop
    from tornado.websocket import websocket_connect

    out_png = Path(out_png)
    profile = tempfile.mkdtemp(prefix="vio-chromium-")
    cmd = [chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", f"--window-size={width},{height}",
           f"--remote-debugging-port={debug_port}", "about:blank"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        _wait_http(f"http://127.0.0.1:{debug_port}/json/version", 30)
        tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{debug_port}/json"))
        ws_url = next(t["webSocketDebuggerUrl"] for t in tabs if t.get("type") == "page")

        async def run() -> bytes:
            import asyncio

            ws = await websocket_connect(ws_url, max_message_size=256 * 1024 * 1024)
            counter = 0

            async def call(method: str, **params: object) -> dict:
                nonlocal counter
                counter += 1
                ws.write_message(json.dumps({"id": counter, "method": method, "params": params}))
                while True:
                    msg = json.loads(await ws.read_message())
                    if msg.get("id") == counter:
                        return msg

            await call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1,
                       mobile=False)
            await call("Page.navigate", url=url)
            await asyncio.sleep(wait_s)
            shot = await call("Page.captureScreenshot", format="png")
            ws.close()
            return base64.b64decode(shot["result"]["data"])

        data = IOLoop.current().run_sync(run, timeout=wait_s + 120)
    finally:
        _stop(proc)
        shutil.rmtree(profile, ignore_errors=True)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    out_png.write_bytes(data)
    return out_png


def screenshot_recording(rrd: str | Path, out_png: str | Path, *, wait_s: float = 60.0, web_port: int = 9090,
                         grpc_port: int = 9876, width: int = 1600, height: int = 1000, optimize: bool = True
                         ) -> Path:
    """Serve ``rrd`` in rerun's web viewer and capture it (see the module docstring). With ``optimize``
    the recording is first compacted by ``rerun rrd optimize`` (into a temporary copy)."""
    rrd = Path(rrd)
    if not rrd.is_file():
        raise FileNotFoundError(rrd)
    tmp = tempfile.mkdtemp(prefix="vio-shot-")
    if optimize:
        # compact the many small per-frame chunks into few big ones: the web viewer ingests them far faster
        opt = Path(tmp) / rrd.name
        subprocess.run([_rerun_binary(), "rrd", "optimize", str(rrd), "-o", str(opt)], check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600)
        rrd = opt
    env = dict(os.environ, BROWSER="true")  # rerun must not try to open a browser itself
    cmd = [_rerun_binary(), "--web-viewer", str(rrd), "--web-viewer-port", str(web_port), "--port", str(grpc_port),
           "--bind", "127.0.0.1", "--renderer", "webgl", "--hide-welcome-screen"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                            start_new_session=True)
    try:
        _wait_http(f"http://127.0.0.1:{web_port}/", 60)
        src = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
        return capture(f"http://127.0.0.1:{web_port}/?url={src}&renderer=webgl", out_png, wait_s=wait_s,
                       width=width, height=height)
    finally:
        _stop(proc)
        shutil.rmtree(tmp, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m vio.viz.screenshot", description=__doc__.split("\n\n")[0])
    p.add_argument("rrd")
    p.add_argument("out_png")
    p.add_argument("--wait", type=float, default=60.0, help="seconds to let the viewer load and draw")
    p.add_argument("--size", default="1600x1000")
    p.add_argument("--web-port", type=int, default=9090)
    p.add_argument("--grpc-port", type=int, default=9876)
    p.add_argument("--no-optimize", action="store_true", help="serve the recording as it is (no compaction)")
    a = p.parse_args(argv)
    w, h = (int(v) for v in a.size.lower().split("x"))
    out = screenshot_recording(a.rrd, a.out_png, wait_s=a.wait, web_port=a.web_port, grpc_port=a.grpc_port,
                               width=w, height=h, optimize=not a.no_optimize)
    print(f"wrote {out} ({out.stat().st_size / 1e3:.0f} kB)")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
