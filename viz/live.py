"""Live viewing: a native viewer process, or a web viewer served on localhost.

Both return a problem string instead of raising when the live view cannot be
had (no display, port taken, viewer binary missing): a recording to a file must
never fail because nobody can watch it live.

The native viewer is started with ``CI=1`` in its environment, which is how
Rerun 0.41 turns its usage analytics off for that process (the only switch
besides the per-user ``rerun analytics disable``).
"""

from __future__ import annotations

import importlib.util
import logging
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import rerun as rr

__all__ = [
    "LiveStatus",
    "ServedViewer",
    "connect_native_viewer",
    "free_port",
    "has_display",
    "port_is_free",
    "port_is_listening",
    "rerun_executable",
    "serve_web_viewer",
]

logger = logging.getLogger(__name__)

LOCALHOST = "127.0.0.1"


@dataclass(frozen=True)
class LiveStatus:
    """What live viewing a :class:`viz.SwarmRecorder` got.

    Attributes
    ----------
    viewer_url : str or None
        gRPC URL of the native viewer the recording streams to (``spawn=True``).
    viewer_pid : int or None
        Process id of the viewer this recorder started (None if it reused a
        running viewer or started none). The viewer outlives the recording.
    grpc_url : str or None
        URL of the recorder's own gRPC server (``serve=True``); any viewer can
        connect with ``rerun <grpc_url>``.
    web_url : str or None
        Open this in a browser to see the recording live (``serve=True``).
    problems : tuple of str
        Why a requested live view is missing or degraded; empty when all went well.
    """

    viewer_url: str | None = None
    viewer_pid: int | None = None
    grpc_url: str | None = None
    web_url: str | None = None
    problems: tuple[str, ...] = ()


@dataclass(frozen=True)
class ServedViewer:
    """A gRPC server sink plus the web viewer pointing at it."""

    sink: rr.GrpcServerSink
    grpc_url: str
    web_url: str | None


def has_display() -> bool:
    """Whether a native window can open (always true off Linux/BSD)."""
    if not sys.platform.startswith(("linux", "freebsd", "openbsd", "netbsd")):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def port_is_listening(port: int, host: str = LOCALHOST, timeout_s: float = 0.2) -> bool:
    """Whether something accepts TCP connections on ``host:port``."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def port_is_free(port: int, host: str = LOCALHOST) -> bool:
    """Whether ``host:port`` can be bound now (Rerun's server only logs a bind failure)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(host: str = LOCALHOST) -> int:
    """A TCP port nothing is bound to on ``host`` now (the OS's pick for port 0).

    Rerun's servers take a port number, not a socket, so the port is released
    before they bind it: another process could take it in between, which the
    caller sees as a bind failure (reported as a problem, never raised).
    """
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def rerun_executable() -> str | None:
    """Path of the ``rerun`` binary (viewer and CLI) shipped with rerun-sdk, or on PATH."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        bundled = Path(spec.origin).with_name("rerun.exe" if sys.platform == "win32" else "rerun")
        if bundled.is_file() and os.access(bundled, os.X_OK):
            return str(bundled)
    return shutil.which("rerun")


def _tail(path: Path, lines: int = 3) -> str:
    try:
        text = path.read_text(errors="replace")
    except OSError:
        return ""
    # The viewer's own log lines carry ANSI colour codes; keep the plain error lines.
    kept = [ln.strip() for ln in text.splitlines() if ln.strip() and "\x1b[" not in ln]
    return " | ".join(kept[-lines:])


def connect_native_viewer(
    *, port: int, timeout_s: float, memory_limit: str = "75%"
) -> tuple[str | None, str | None, int | None]:
    """Find or start a native Rerun viewer listening on ``127.0.0.1:port``.

    An already running viewer on that port is reused (``port=0``: a free port,
    so always a new viewer). Otherwise one is started
    (detached, in its own session so Ctrl-C of the caller leaves it open) and
    given ``timeout_s`` to open its port.

    Returns
    -------
    url : str or None
        ``rerun+http://127.0.0.1:<port>/proxy`` to stream to, or None.
    problem : str or None
        Why there is no viewer (or why it may not be reachable yet).
    pid : int or None
        Process id of the viewer started here, if one was and is still running.
    """
    if port == 0:
        port = free_port()
    url = f"rerun+http://{LOCALHOST}:{port}/proxy"
    if port_is_listening(port):
        logger.info("reusing the Rerun viewer already listening on port %d", port)
        return url, None, None
    if not has_display():
        return (
            None,
            (
                "native viewer not started: no display (DISPLAY and WAYLAND_DISPLAY are unset); "
                "use serve=True for a web viewer, or open the .rrd later with `rerun FILE.rrd`"
            ),
            None,
        )
    exe = rerun_executable()
    if exe is None:
        return None, "native viewer not started: no `rerun` executable found", None
    env = dict(os.environ)
    env.setdefault("CI", "1")  # Rerun's analytics switch, for this child only
    with tempfile.NamedTemporaryFile(
        "w+b", prefix="rerun-viewer-", suffix=".log", delete=False
    ) as err:
        err_path = Path(err.name)
        try:
            proc = subprocess.Popen(
                [exe, "--port", str(port), "--memory-limit", memory_limit, "--hide-welcome-screen"],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=err,
                env=env,
                start_new_session=True,
            )
        except OSError as exc:
            err_path.unlink(missing_ok=True)
            return None, f"native viewer not started: {exc}", None
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            code = proc.poll()
            if code is not None:
                detail = _tail(err_path) or "no output"
                return None, f"native viewer exited with status {code} at start: {detail}", None
            if port_is_listening(port):
                logger.info("spawned Rerun viewer pid %d on port %d", proc.pid, port)
                return url, None, proc.pid
            time.sleep(0.1)
        return (
            url,
            f"native viewer (pid {proc.pid}) did not open port {port} within {timeout_s:g} s; "
            "streaming to it anyway",
            proc.pid,
        )
    finally:
        if proc.poll() is not None:
            err_path.unlink(missing_ok=True)


def serve_web_viewer(
    *,
    grpc_port: int,
    web_port: int | None,
    open_browser: bool,
    server_memory_limit: str = "1GiB",
) -> tuple[ServedViewer | None, str | None]:
    """A gRPC server sink on ``127.0.0.1:grpc_port`` and a web viewer for it.

    Parameters
    ----------
    grpc_port : int
        Port of the gRPC server that buffers the recording for viewers; 0 = a free one.
    web_port : int or None
        Port of the HTTP server of the web viewer, 0 = a free one; None = no web
        viewer (gRPC only). The ports chosen are in the returned URLs.
    open_browser : bool
        Open the system browser on the viewer page.
    server_memory_limit : str
        How much the gRPC server buffers for late viewers (oldest dropped first).

    Returns
    -------
    served : ServedViewer or None
    problem : str or None

    Notes
    -----
    Rerun 0.41's HTTP server for the web viewer binds all interfaces and has no
    stop call: it lives until the process exits. It serves only the viewer's
    HTML/Wasm; the recording itself is on the gRPC server, bound to 127.0.0.1.
    """
    if grpc_port == 0:
        grpc_port = free_port()
    if web_port == 0:
        web_port = free_port("0.0.0.0")
    if not port_is_free(grpc_port):
        return None, f"web viewer not served: gRPC port {grpc_port} is already in use"
    sink = rr.GrpcServerSink(LOCALHOST, grpc_port, server_memory_limit=server_memory_limit)
    grpc_url = sink.uri
    if web_port is None:
        return ServedViewer(sink, grpc_url, None), None
    if not port_is_free(web_port, host="0.0.0.0"):
        return ServedViewer(sink, grpc_url, None), (
            f"web viewer not served: HTTP port {web_port} is already in use; "
            f"connect a viewer with `rerun {grpc_url}`"
        )
    try:
        rr.serve_web_viewer(web_port=web_port, open_browser=open_browser, connect_to=grpc_url)
    except RuntimeError as exc:
        return ServedViewer(sink, grpc_url, None), f"web viewer not served: {exc}"
    web_url = f"http://{LOCALHOST}:{web_port}/?url={quote(grpc_url, safe='')}"
    return ServedViewer(sink, grpc_url, web_url), None
