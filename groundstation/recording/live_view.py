"""The live view: the flight's Rerun recording streamed to a viewer while flight.rrd is written.

Targets (``--live`` / the mission's ``logging.live``, parsed by
``groundstation.flight.mission_config.parse_live_view``, whose LiveViewConfig the CLI hands over;
here it is anything with the fields of :class:`LiveTarget`):

    spawn                          start a local Rerun viewer (needs a display) and stream to it
    serve | serve:PORT             host a gRPC server (default port 9876) that viewers connect to:
                                   ``rerun --connect rerun+http://127.0.0.1:PORT/proxy``; it keeps
                                   the whole flight (up to 512 MiB), so a late viewer sees it all
    rerun+http://HOST:PORT/proxy   connect to a viewer (or ``rerun --serve-grpc``) already running

Binding: ``serve`` and ``spawn`` bind loopback (127.0.0.1) unless the mission's
``logging.live_bind`` / ``--live-bind`` says otherwise; another interface is printed at start.

Why a second RecordingStream, not a second sink on the file's stream: a sink that cannot reach its
viewer makes ``flush()`` raise after a few seconds (rerun-sdk 0.41), and the file's flushes would
fail with it: measured, 100 of 500 rows reached the file. The live stream shares the file's
recording id (one recording, two destinations) and receives the same column batches; it is never
flushed on the writer's path, only at close (bounded), and any error on it stops the live view
(counted, said once in the event log), never the file.

A viewer that cannot be started or reached is found before the flight begins
(:class:`LiveViewError`, exit 11): the recorder starts before the link opens, so nothing has been
sent to a vehicle. A viewer that goes away in flight costs only the live view.
"""

from __future__ import annotations

import os
import socket
import subprocess
import time
from pathlib import Path
from typing import Protocol
from urllib.parse import urlsplit

from groundstation.exit_codes import ExitCode

LOOPBACK = "127.0.0.1"
# How long a spawned viewer has to open its port, and then to stay alive (it opens the port
# before it looks for a display: the window's failure comes ~15 ms later on this machine).
_SPAWN_READY_S = 20.0
_SPAWN_GRACE_S = 1.0
_CONNECT_TIMEOUT_S = 2.0
_SERVE_READY_S = 10.0


class LiveViewError(Exception):
    """The live view asked for cannot be set up (one-line message)."""

    exit_code = ExitCode.LIVE_VIEW


class LiveTarget(Protocol):
    """Where the live view goes (the mission's ``LiveViewConfig``). kind: spawn | serve | connect;
    port for spawn/serve (0 for spawn: a free one); url for connect; bind: the address serve and
    spawn listen on."""

    kind: str
    port: int
    url: str | None
    bind: str


def has_display(env=None) -> bool:
    """Can a viewer window open here (X11 or Wayland)?"""
    env = os.environ if env is None else env
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def _host_port(url: str) -> tuple[str, int]:
    parts = urlsplit(url)
    return str(parts.hostname), int(parts.port)


def _reachable(host: str, port: int, timeout: float) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def _bind_refusal(bind: str, port: int) -> str | None:
    """Why (bind, port) cannot be listened on now, or None."""
    family = socket.AF_INET6 if ":" in bind else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as a server would: TIME_WAIT is no refusal
        try:
            s.bind((bind, port))
        except OSError as exc:
            return exc.strerror or str(exc)
    return None


def _dial(bind: str) -> str:
    """Where to reach a server bound to ``bind`` from this machine."""
    return LOOPBACK if bind in ("0.0.0.0", "::") else bind


def wait_listening(host: str, port: int, timeout: float, proc: subprocess.Popen | None = None) -> bool:
    """Wait until something accepts TCP connections at (host, port): True; False after
    ``timeout`` s, or as soon as ``proc`` (the process that should listen there) has exited."""
    deadline = time.monotonic() + timeout
    while not _reachable(host, port, 0.2):
        if (proc is not None and proc.poll() is not None) or time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def free_port(bind: str = LOOPBACK) -> int:
    """A TCP port free on ``bind`` now (the kernel's pick)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((bind, 0))
        return s.getsockname()[1]


def _last_line(path: Path) -> str:
    try:
        lines = [ln for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return "no output"
    return lines[-1].strip()[-300:] if lines else "no output"


class LiveView:
    """One open live view: a RecordingStream (``.stream``) with the one sink the target names.

    ``open`` raises LiveViewError when the viewer cannot be started or reached. ``lost()`` is the
    reason the view went away in flight (a spawned viewer that exited, an error on the stream), or
    None. ``close()`` flushes (bounded) and disconnects; a spawned viewer is left running for the
    operator, and a served one ends with the process."""

    def __init__(self, target: LiveTarget, stream, url: str, viewer: subprocess.Popen | None, viewer_log: Path | None):
        self.target = target
        self.stream = stream
        self.url = url
        self.viewer = viewer
        self.viewer_log = viewer_log
        self.errors = 0
        self.first_error: str | None = None
        self._closed = False

    @property
    def description(self) -> str:
        t = self.target
        where = "" if t.bind == LOOPBACK else f" (listening on {t.bind}, not loopback: logging.live_bind)"
        if t.kind == "serve":
            return f"live view: serving {self.url}{where}; connect a viewer with: rerun --connect {self.url}"
        if t.kind == "spawn":
            return f"live view: Rerun viewer started (pid {self.viewer.pid}) at {self.url}{where}"
        return f"live view: streaming to the viewer at {self.url}"

    @classmethod
    def open(
        cls,
        target: LiveTarget,
        *,
        application_id: str,
        recording_id: str,
        blueprint,
        folder: Path,
        rerun_executable: str,
    ) -> LiveView:
        import rerun as rr

        stream = rr.RecordingStream(application_id, recording_id=recording_id)
        viewer = viewer_log = None
        if target.kind == "serve":
            # rerun-sdk's server only logs a port it cannot listen on: find out first, then see it up.
            why = _bind_refusal(target.bind, target.port)
            if why is None:
                try:
                    sink = rr.GrpcServerSink(bind_ip=target.bind, port=target.port, server_memory_limit="512MiB")
                    stream.set_sinks(sink, default_blueprint=blueprint)
                except Exception as exc:
                    why = f"{type(exc).__name__}: {exc}"
            if why is None and not wait_listening(_dial(target.bind), target.port, _SERVE_READY_S):
                why = f"the server did not come up in {_SERVE_READY_S:g} s"
            if why is not None:
                stream.disconnect()
                raise LiveViewError(f"live view: cannot serve on {target.bind}:{target.port} ({why})")
            return cls(target, stream, sink.uri, None, None)
        if target.kind == "connect":
            host, port = _host_port(target.url)
            if not _reachable(host, port, _CONNECT_TIMEOUT_S):
                raise LiveViewError(
                    f"live view: no viewer answers at {target.url} (start one with: rerun --port {port})"
                )
            stream.connect_grpc(target.url, default_blueprint=blueprint)
            return cls(target, stream, target.url, None, None)
        # spawn
        if os.name == "posix" and not has_display():
            raise LiveViewError(
                "live view: cannot start a viewer here, there is no display (DISPLAY and WAYLAND_DISPLAY "
                "are unset); use --live serve and connect a viewer to it"
            )
        port = target.port or free_port(target.bind)
        viewer_log = Path(folder) / "live_viewer.log"
        with open(viewer_log, "wb") as log:
            viewer = subprocess.Popen(
                [rerun_executable, "--port", str(port), "--bind", target.bind, "--expect-data-soon"],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # the operator's viewer outlives the flight and its Ctrl-C
            )
        listening = wait_listening(_dial(target.bind), port, _SPAWN_READY_S, viewer)
        time.sleep(_SPAWN_GRACE_S)
        if viewer.poll() is not None:
            raise LiveViewError(
                f"live view: the Rerun viewer exited at start (code {viewer.returncode}): {_last_line(viewer_log)}"
            )
        if not listening:
            raise LiveViewError(
                f"live view: the Rerun viewer (pid {viewer.pid}) did not open port {port} in {_SPAWN_READY_S:g} s"
            )
        url = f"rerun+http://{_dial(target.bind)}:{port}/proxy"
        stream.connect_grpc(url, default_blueprint=blueprint)
        return cls(target, stream, url, viewer, viewer_log)

    def note_error(self, exc: BaseException) -> None:
        self.errors += 1
        if self.first_error is None:
            self.first_error = f"{type(exc).__name__}: {exc}"

    def lost(self) -> str | None:
        if self.first_error is not None:
            return f"an error on the live stream ({self.first_error})"
        if self.viewer is not None and self.viewer.poll() is not None:
            return f"the viewer exited (code {self.viewer.returncode})"
        return None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.stream.flush(timeout_sec=2.0)
        except Exception as exc:
            self.note_error(exc)
        try:
            self.stream.disconnect()
        except Exception as exc:
            self.note_error(exc)

    def summary(self) -> dict:
        return {
            "target": self.target.kind,
            "url": self.url,
            "bind": self.target.bind,
            "errors": self.errors,
            "lost": self.lost(),
        }
