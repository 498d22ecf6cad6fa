"""Rerun viewers the monitor talks to: the ``rerun`` executable, a display check, viewer
URLs, the web viewer server of ``--rerun serve``, and a headless native viewer (for the
tests, the docs' screenshots and ``zflock view --screenshot``).

The viewer processes started here listen on 127.0.0.1 only, get a memory limit, and are
stopped with SIGINT first (their clean shutdown removes their temporary files).
"""
from __future__ import annotations

import ctypes.util
import glob
import os
import signal
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from urllib.parse import urlsplit

from orchestrator.monitor.derive import MonitorError
from orchestrator.run.procgroup import stop_groups
from zflock.net.ports import free_port, port_open

VIEWER_STOP = ((signal.SIGINT, 5.0), (signal.SIGTERM, 5.0), (signal.SIGKILL, 10.0))
"""How a viewer is stopped: SIGINT is its clean shutdown (it removes its temporary files), then harder."""
DEFAULT_SPAWN_PORT = 9876
VIEWER_MEMORY_LIMIT = "2GB"
"""The native viewer's memory limit (``--memory-limit``): beyond it, it drops the oldest
data, so a long live run cannot take the machine's memory."""
SERVER_MEMORY_LIMIT = "1GB"
"""The web viewer's gRPC server's buffer for late-arriving viewers (``--server-memory-limit``)."""


def rerun_executable() -> str | None:
    """The rerun binary itself (rerun-sdk ships it inside ``rerun_cli``), so a process we
    start is the viewer, not a pyenv shim and a Python wrapper around it; else PATH."""
    try:
        import rerun_cli

        exe = Path(rerun_cli.__file__).with_name("rerun.exe" if sys.platform == "win32" else "rerun")
        if exe.is_file() and os.access(exe, os.X_OK):
            return str(exe)
    except ImportError:
        pass
    return shutil.which("rerun")


def display_problem() -> str | None:
    """Why a native viewer window cannot open here, or None if a display looks usable."""
    if sys.platform in ("darwin", "win32"):
        return None
    wl = os.environ.get("WAYLAND_DISPLAY")
    if wl:
        sock = Path(wl) if wl.startswith("/") else Path(os.environ.get("XDG_RUNTIME_DIR", "/nonexistent")) / wl
        if sock.exists():
            return None
    disp = os.environ.get("DISPLAY")
    if not disp:
        return "no display (neither DISPLAY nor WAYLAND_DISPLAY is set); use rerun='save' or rerun='serve'"
    host, _, rest = disp.rpartition(":")
    num = rest.split(".")[0]
    if host in ("", "unix") and num.isdigit():
        if not Path(f"/tmp/.X11-unix/X{num}").exists():
            return f"DISPLAY={disp} but no X server socket /tmp/.X11-unix/X{num}; use rerun='save' or rerun='serve'"
    return None


def normalise_url(url: str | None) -> str:
    """A viewer's gRPC URL: ``rerun+http://HOST:PORT/proxy``; a bare port or HOST:PORT is
    expanded.  Raises MonitorError for anything else."""
    if url is None or not str(url).strip():
        raise MonitorError.about("rerun", "needs the viewer's URL too, e.g. rerun+http://127.0.0.1:9876/proxy",
                                 value="connect")
    url = str(url).strip()
    if url.isdigit():
        url = f"rerun+http://127.0.0.1:{url}/proxy"
    elif "://" not in url:
        url = f"rerun+http://{url}/proxy"
    parts = urlsplit(url)
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or parts.path != "/proxy":
        raise MonitorError(f"viewer URL {url!r}: need rerun://, rerun+http:// or rerun+https:// and path /proxy")
    return url


def spawn_native(url: str | None) -> str:
    """``--rerun spawn``: a native viewer on ``DEFAULT_SPAWN_PORT`` (or ``url``'s port),
    reused if one already listens there; returns its gRPC URL."""
    why = display_problem()
    if why:
        raise MonitorError.about("rerun", why, value="spawn")
    exe = rerun_executable()
    if exe is None:
        raise MonitorError.about("rerun", "no `rerun` executable (pip install rerun-sdk)", value="spawn")
    port = DEFAULT_SPAWN_PORT if url is None else int(urlsplit(normalise_url(url)).port or DEFAULT_SPAWN_PORT)
    if not port_open("127.0.0.1", port):
        import rerun as rr

        try:
            rr.spawn(port=port, connect=False, hide_welcome_screen=True, detach_process=True,
                     executable_path=exe, memory_limit=VIEWER_MEMORY_LIMIT)
        except Exception as err:  # noqa: BLE001 - rerun raises what it likes
            raise MonitorError.about("rerun", str(err), value="spawn") from None
    if not port_open("127.0.0.1", port, 2.0):
        raise MonitorError.about("rerun", f"the viewer did not come up on port {port}", value="spawn")
    return f"rerun+http://127.0.0.1:{port}/proxy"


def start_web_server(log_path: Path, timeout_s: float = 15.0) -> tuple[subprocess.Popen, str, str]:
    """``--rerun serve``: ``rerun --serve-web`` bound to 127.0.0.1 on free ports;
    returns (process, gRPC URL, the web viewer's http address)."""
    from urllib.parse import quote

    exe = rerun_executable()
    if exe is None:
        raise MonitorError.about("rerun", "no `rerun` executable (pip install rerun-sdk)", value="serve")
    grpc_port, web_port = free_port(), free_port()
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "wb") as logf:
        server = subprocess.Popen([exe, "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
                                   "--web-viewer-port", str(web_port), "--server-memory-limit", SERVER_MEMORY_LIMIT],
                                  stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                  start_new_session=True)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if server.poll() is not None:
            lines = log_path.read_text(errors="replace").strip().splitlines()
            raise MonitorError.about("rerun", f"rerun exited ({lines[-1] if lines else 'no output'})", value="serve")
        if port_open("127.0.0.1", grpc_port) and port_open("127.0.0.1", web_port):
            grpc = f"rerun+http://127.0.0.1:{grpc_port}/proxy"
            return server, grpc, f"http://127.0.0.1:{web_port}/?url={quote(grpc, safe='')}"
        time.sleep(0.05)
    stop_groups([server], VIEWER_STOP)
    raise MonitorError.about("rerun", f"rerun did not listen within {timeout_s:.0f} s", value="serve")


def stop_viewer(proc: subprocess.Popen | None) -> None:
    if proc is not None:
        stop_groups([proc], VIEWER_STOP)


# --------------------------------------------------------------------------- headless viewer


def headless_problem() -> str | None:
    """Why a headless native viewer cannot run here (no rerun, no Vulkan driver), or None."""
    if rerun_executable() is None:
        return "no `rerun` executable (pip install rerun-sdk)"
    if ctypes.util.find_library("vulkan") is None:
        return "no Vulkan loader (libvulkan1); run .ci/install-viewer-deps.sh"
    if not (glob.glob("/usr/share/vulkan/icd.d/*.json") + glob.glob("/etc/vulkan/icd.d/*.json")):
        return "no Vulkan driver (mesa-vulkan-drivers); run .ci/install-viewer-deps.sh"
    return None


class HeadlessViewer:
    """A native Rerun viewer without a window (``rerun --headless``, software Vulkan),
    bound to 127.0.0.1 on a free port, driven by ``rerun.experimental.ViewerClient``:
    open a recording, move the time cursor, read the layout back, save screenshots of
    the whole window (``size``) or of one view.

    It gets a private HOME with analytics disabled and its HTTP(S) proxy set to a dead
    loopback port (it would ask api.github.com for a newer release), so nothing leaves
    the machine.  ``with HeadlessViewer() as v: v.client ...``; MonitorError if it cannot
    start (the reason in one line)."""

    def __init__(self, *, size: str = "1920x1080", memory_limit: str = VIEWER_MEMORY_LIMIT,
                 startup_timeout_s: float = 20.0):
        self.size = size
        self.memory_limit = memory_limit
        self.startup_timeout_s = startup_timeout_s
        self.proc: subprocess.Popen | None = None
        self.client = None
        self.url: str | None = None
        self._home: str | None = None
        self.log_path: Path | None = None

    def __enter__(self) -> HeadlessViewer:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        why = headless_problem()
        if why:
            raise MonitorError(f"headless viewer: {why}")
        from rerun.experimental import ViewerClient

        self._home = home = tempfile.mkdtemp(prefix="zflock-viewer-")
        run = Path(home) / "run"
        run.mkdir(mode=0o700)
        env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
        env.update(HOME=home, XDG_RUNTIME_DIR=str(run), XDG_CONFIG_HOME=f"{home}/.config",
                   XDG_DATA_HOME=f"{home}/.local/share", XDG_CACHE_HOME=f"{home}/.cache",
                   WGPU_BACKEND="vulkan", RERUN_APP_ONLY="true")
        dead = f"http://127.0.0.1:{free_port()}"
        env.update({k: dead for k in ("HTTPS_PROXY", "https_proxy", "HTTP_PROXY", "http_proxy", "ALL_PROXY")})
        env.update(NO_PROXY="127.0.0.1,localhost", no_proxy="127.0.0.1,localhost")
        exe = rerun_executable()
        subprocess.run([exe, "analytics", "disable"], env=env, capture_output=True, timeout=30, check=False)
        port = free_port()
        self.log_path = Path(home) / "viewer.log"
        with open(self.log_path, "wb") as logf:
            self.proc = subprocess.Popen(
                [exe, "--headless", "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen",
                 "--memory-limit", self.memory_limit, "--window-size", self.size],
                env=env, stdin=subprocess.DEVNULL, stdout=logf, stderr=subprocess.STDOUT, start_new_session=True)
        self.url = f"rerun+http://127.0.0.1:{port}/proxy"
        deadline = time.monotonic() + self.startup_timeout_s
        try:
            while self.client is None:
                # the gRPC server listens before the renderer is up; the viewer has started when
                # it answers, and it may still die of "no graphics adapter" in between
                if self.proc.poll() is not None:
                    text = self.log_path.read_text(errors="replace")
                    if "No graphics adapter" in text:
                        raise MonitorError("headless viewer: no graphics adapter (Vulkan); "
                                           "run .ci/install-viewer-deps.sh")
                    raise MonitorError(f"headless viewer exited ({self.proc.returncode}): {text[-300:]}")
                if time.monotonic() > deadline:
                    raise MonitorError(f"headless viewer not answering after {self.startup_timeout_s:g} s")
                if port_open("127.0.0.1", port, timeout=0.2):
                    try:
                        candidate = ViewerClient.connect(self.url)
                        candidate.get_state()
                        time.sleep(0.3)  # and is still alive a moment later
                        if self.proc.poll() is None:
                            self.client = candidate
                            continue
                    except ConnectionError:
                        pass
                time.sleep(0.1)
        except BaseException:
            self.stop()
            raise

    def stop(self) -> None:
        stop_viewer(self.proc)
        self.proc = None
        if self._home is not None:
            shutil.rmtree(self._home, ignore_errors=True)
            self._home = None

    # ----------------------------------------------------------------- driving it

    def show(self, rrd: str | Path, *, timeline: str = "sim_time", at: float | int | None = None,
             rounds: int | None = None, deadline_s: float = 30.0):
        """Open ``rrd``, make it the active recording once it is loaded (with ``rounds``:
        once its round timeline reaches that round), put the time cursor at its end (or at
        ``at``: seconds on ``sim_time``, a round on ``round``), paused; return
        ``(store_id, state)``."""
        c = self.client
        sid = c.open(str(rrd)).store_ids[0]
        end = time.monotonic() + deadline_s
        while True:
            recs = {r.store_id: r for r in c.get_state().recordings}
            rec = recs.get(sid)
            if rec is not None and rec.timelines and (rounds is None or any(
                    tl.name == "round" and tl.end == rounds for tl in rec.timelines)):
                break
            if time.monotonic() > end:
                raise MonitorError(f"recording {rrd} not (fully) loaded in the viewer")
            time.sleep(0.2)
        c.set_location(rec.location)
        self.set_time(sid, timeline, at)
        while True:  # the state follows the switch a frame later
            state = c.get_state()
            if state.active_recording == sid and state.views:
                return sid, state
            if time.monotonic() > end:
                raise MonitorError(f"viewer does not show {rrd}")
            time.sleep(0.1)

    def set_time(self, store_id, timeline: str = "sim_time", at: float | int | None = None) -> None:
        c = self.client
        rec = {r.store_id: r for r in c.get_state().recordings}[store_id]
        tl = {t.name: t for t in rec.timelines}[timeline]
        if timeline == "round":
            c.set_time("round", sequence=int(tl.end if at is None else at), play_state="paused", recording=store_id)
        else:
            ns = int(tl.end) if at is None else int(round(float(at) * 1e9))
            c.set_time(timeline, duration=ns / 1e9, play_state="paused", recording=store_id)

    def screenshot(self, path: str | Path, *, settle_s: float = 3.0) -> Path:
        """The whole window as a PNG (what a person sees, panels and legends included)."""
        time.sleep(settle_s)
        self.client.save_screenshot(str(path))
        return Path(path)
