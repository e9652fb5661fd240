"""Every server vio starts listens on loopback unless an address is given, and stays usable there.

The listening sockets are read from ``/proc/net/tcp{,6}`` and matched to this process and its children
through their file descriptors, so a test sees exactly what a port scan from the network would find.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from conftest import default_sigint

ROOT = Path(__file__).resolve().parents[1]

pytestmark = [pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc/net/tcp"),
              pytest.mark.filterwarnings("ignore:RRD file has no footer")]  # a recording pulled while served


# -- listening sockets ---------------------------------------------------------------------------------
def _tree(pid: int) -> set[int]:
    """``pid`` and all its descendants."""
    parents: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            parents[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    out, todo = {pid}, [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parents.items() if pp == p and c not in out]
        out.update(kids)
        todo.extend(kids)
    return out


def _socket_inodes(pids: set[int]) -> set[str]:
    inodes = set()
    for pid in pids:
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if link.startswith("socket:["):
                inodes.add(link[8:-1])
    return inodes


def _addr(hexaddr: str) -> str:
    if len(hexaddr) == 8:
        return socket.inet_ntop(socket.AF_INET, bytes.fromhex(hexaddr)[::-1])
    b = bytes.fromhex(hexaddr)
    return socket.inet_ntop(socket.AF_INET6, b"".join(b[i:i + 4][::-1] for i in range(0, 16, 4)))


def listening(pid: int | None = None) -> set[tuple[str, int]]:
    """(address, port) of the TCP sockets in LISTEN state held by ``pid`` (default: this process) and its
    children."""
    inodes = _socket_inodes(_tree(pid or os.getpid()))
    out = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            f = row.split()
            if f[3] == "0A" and f[9] in inodes:  # 0A: LISTEN
                a, port = f[1].split(":")
                out.add((_addr(a), int(port, 16)))
    return out


def is_loopback(addr: str) -> bool:
    return addr.startswith("127.") or addr == "::1"


def _get(url: str) -> str:
    with urllib.request.urlopen(url, timeout=10) as r:
        assert r.status == 200
        return r.read(4096).decode("utf-8", "replace")


def _rerun_pull(grpc_url: str, out: Path, want: str, timeout_s: float = 30.0) -> set[str]:
    """Connect to a gRPC server as a viewer would and save what it streams; the entity paths received."""
    from rerun.chunk import RrdReader

    from vio.viz.rerun_log import rerun_binary

    proc = subprocess.Popen([rerun_binary(), grpc_url, "--save", str(out)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    paths: set[str] = set()
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            time.sleep(0.5)
            if out.exists() and out.stat().st_size > 0:
                try:
                    store = RrdReader(out).stream().collect()
                    paths = {ch.entity_path for ch in store.stream().to_chunks()}
                except Exception:  # noqa: BLE001 - a file still being written
                    continue
                if want in paths:
                    break
    finally:
        proc.terminate()
        proc.wait(timeout=10)
    return paths


# -- the rerun server of RunLogger ---------------------------------------------------------------------
def test_run_logger_serves_on_loopback_only_and_the_recording_is_reachable(tmp_path):
    pytest.importorskip("rerun")
    from vio.viz.rerun_log import RunLogger

    before = listening()
    lg = RunLogger(None, serve=True, grpc_port=0, web_port=0)
    try:
        lg.log_text("served by the security test")
        lg.flush()
        new = listening() - before
        grpc_port = int(lg.grpc_url.rsplit(":", 1)[1].split("/")[0])
        web_port = int(lg.viewer_url.split(":")[2].split("/")[0])
        assert {p for _, p in new} == {grpc_port, web_port}
        assert all(is_loopback(a) for a, _ in new), new
        assert lg.viewer_url.startswith(f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A")
        assert "<html" in _get(lg.viewer_url).lower()
        paths = _rerun_pull(lg.grpc_url, tmp_path / "pulled.rrd", "/log")
        assert "/log" in paths, paths
    finally:
        lg.close()
    assert not (listening() - before), "close() stops both servers"


def test_run_logger_binds_another_address_only_when_asked():
    pytest.importorskip("rerun")
    from vio.viz.rerun_log import RunLogger

    before = listening()
    lg = RunLogger(None, serve=True, host="0.0.0.0", grpc_port=0, web_port=0)
    try:
        new = listening() - before
        assert len(new) == 2 and {a for a, _ in new} == {"0.0.0.0"}
        assert lg.viewer_url.startswith("http://127.0.0.1:")  # the URL that works on this machine
        assert "<html" in _get(lg.viewer_url).lower()
    finally:
        lg.close()


def test_busy_port_is_a_clear_error():
    pytest.importorskip("rerun")
    from vio.errors import VioError
    from vio.viz.rerun_log import RunLogger

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(VioError, match=f"127.0.0.1:{port}"):
            RunLogger(None, serve=True, grpc_port=port, web_port=0)


STAND_IN_VIEWER = """#!{python}
import argparse, socket, time
p = argparse.ArgumentParser()
p.add_argument("--port", type=int)
p.add_argument("--bind", default="0.0.0.0")  # the real viewer's default
p.add_argument("--expect-data-soon", action="store_true")
a = p.parse_args()
s = socket.socket()
s.bind((a.bind, a.port))
s.listen()
time.sleep(60)
"""


def test_spawned_native_viewer_listens_on_loopback(tmp_path, monkeypatch):
    """Without a display the real viewer cannot start here: a stand-in with the viewer's --port/--bind options
    shows what vio asks for."""
    pytest.importorskip("rerun")
    from vio.viz import rerun_log

    exe = tmp_path / "rerun"
    exe.write_text(STAND_IN_VIEWER.format(python=sys.executable))
    exe.chmod(0o755)
    monkeypatch.setattr(rerun_log, "rerun_binary", lambda: str(exe))
    before = listening()
    port = _free_port()
    try:
        assert rerun_log.spawn_viewer(port) == f"rerun+http://127.0.0.1:{port}/proxy"
        new = listening() - before
        assert new == {("127.0.0.1", port)}
        assert rerun_log.spawn_viewer(port).endswith(f":{port}/proxy")  # a viewer already there is reused
        assert listening() - before == new
    finally:
        for pid in _tree(os.getpid()) - {os.getpid()}:
            if Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[1:2] == [str(exe).encode()]:
                os.kill(pid, signal.SIGTERM)


def test_run_logger_without_sinks_spawns_through_spawn_viewer(monkeypatch):
    pytest.importorskip("rerun")
    import rerun as rr

    from vio.viz import rerun_log

    port = _free_port()
    viewer = rr.RecordingStream("stand-in viewer")  # a gRPC server where the spawned viewer would listen
    viewer.set_sinks(rr.GrpcServerSink(bind_ip="127.0.0.1", port=port))
    calls = []
    monkeypatch.setattr(rerun_log, "spawn_viewer", lambda: calls.append(1) or f"rerun+http://127.0.0.1:{port}/proxy")
    lg = rerun_log.RunLogger(None)
    lg.log_text("x")
    lg.close()
    viewer.disconnect()
    assert calls == [1]


# -- the CLI: vio play --serve -------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("host", [None, "0.0.0.0"])
def test_vio_play_serve(tmp_path, host):
    pytest.importorskip("rerun")
    from test_viz_rerun import write_run_dir

    write_run_dir(tmp_path / "run", n=4)
    g, w = _free_port(), _free_port()
    cmd = [sys.executable, "-m", "vio", "play", str(tmp_path / "run"), "--serve", "--rerun-grpc-port", str(g),
           "--rerun-web-port", str(w)] + (["--rerun-host", host] if host else [])
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            preexec_fn=default_sigint)
    try:
        text = _wait_for(proc, "still serving")
        assert "still serving" in text, text
        socks = listening(proc.pid)
        assert {p for _, p in socks} == {g, w}
        if host is None:
            assert all(is_loopback(a) for a, _ in socks), socks
            assert "listens on" not in text  # no warning for the default
        else:
            assert {a for a, _ in socks} == {"0.0.0.0"}
            assert "WARNING" in text and "listens on 0.0.0.0" in text and "anyone on" in text
        url = f"http://127.0.0.1:{w}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{g}%2Fproxy"
        assert url in text
        assert "<html" in _get(url).lower()
        assert f"--connect rerun+http://127.0.0.1:{g}/proxy" in text
        proc.send_signal(signal.SIGINT)
        out, rest = proc.communicate(timeout=30)
        assert proc.returncode == 0, rest
        assert "Traceback" not in rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    time.sleep(0.2)
    with pytest.raises(OSError):  # the web viewer process went with it
        socket.create_connection(("127.0.0.1", w), timeout=1).close()


def _wait_for(proc: subprocess.Popen, text: str, timeout_s: float = 120) -> str:
    lines = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        line = proc.stderr.readline()
        if not line:
            break
        lines.append(line)
        if text in line:
            break
    return "".join(lines)


def test_vio_run_rerun_serve(tmp_path):
    pytest.importorskip("rerun")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    seq = tmp_path / "seq"
    subprocess.run([sys.executable, "-m", "vio", "simulate", "--features-only", "--duration", "3", "--out", str(seq)],
                   check=True, capture_output=True, env=env, timeout=120)
    g, w = _free_port(), _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "vio", "run", str(seq), "--tracks", str(seq / "tracks.csv"),
                             "--out", str(tmp_path / "run"), "--rerun-serve", "--rerun-grpc-port", str(g),
                             "--rerun-web-port", str(w)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, preexec_fn=default_sigint)
    try:
        text = _wait_for(proc, "still serving")
        assert "serving the run live: web viewer http://127.0.0.1:" in text, text
        assert "still serving" in text, text
        socks = listening(proc.pid)
        assert {p for _, p in socks} == {g, w} and all(is_loopback(a) for a, _ in socks), socks
        paths = _rerun_pull(f"rerun+http://127.0.0.1:{g}/proxy", tmp_path / "pulled.rrd", "/world/body")
        assert "/world/body" in paths, paths
        proc.send_signal(signal.SIGINT)
        out, rest = proc.communicate(timeout=30)
        assert proc.returncode == 0 and "status: finished" in out, out + rest
        assert "Traceback" not in rest
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_serve_options_need_serve(tmp_path):
    from test_viz_rerun import write_run_dir

    write_run_dir(tmp_path / "run", n=2)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for cmd in (["play", str(tmp_path / "run"), "--rerun-host", "0.0.0.0"],
                ["run", str(tmp_path / "nope"), "--out", str(tmp_path / "o"), "--rerun-web-port", "9"]):
        r = subprocess.run([sys.executable, "-m", "vio", *cmd], capture_output=True, text=True, env=env, timeout=60)
        assert r.returncode == 2 and "only apply with" in r.stderr and "Traceback" not in r.stderr
    r = subprocess.run([sys.executable, "-m", "vio", "play", str(tmp_path / "run"), "--serve", "--rerun-host",
                        "my-laptop"], capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 2 and "expected an IP address" in r.stderr


def test_bind_address_and_warning(caplog):
    import argparse

    from vio.cli.common import bind_address, warn_if_exposed

    assert bind_address("localhost") == "127.0.0.1" and bind_address("::1") == "::1"
    with pytest.raises(argparse.ArgumentTypeError):
        bind_address("example.org")
    warn_if_exposed("127.0.0.1", "x")
    warn_if_exposed("::1", "x")
    assert caplog.text == ""
    warn_if_exposed("0.0.0.0", "the server")
    assert "every network this machine is on" in caplog.text
    warn_if_exposed("192.168.1.5", "the server")
    assert "the network of 192.168.1.5" in caplog.text


# -- Dask ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("processes", [False, True])
def test_local_dask_cluster_listens_on_loopback(processes):
    pytest.importorskip("distributed")
    from vio.eval.batch import _client, dashboard_url

    before = listening()
    client, cluster = _client(None, 1, processes)
    try:
        new = listening() - before
        assert new, "the dashboards (and, with processes, scheduler and workers) listen somewhere"
        assert all(is_loopback(a) for a, _ in new), new
        url = dashboard_url(cluster, "127.0.0.1")
        assert url.startswith("http://127.0.0.1:")
        _get(url)
        assert client.submit(sum, [1, 2]).result(timeout=60) == 3
    finally:
        client.close()
        cluster.close()
