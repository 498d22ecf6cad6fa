"""The recording opens in a real Rerun viewer and shows the flock.

A native viewer runs headless (``rerun --headless``, bound to 127.0.0.1) on a software
Vulkan driver (Mesa lavapipe, ``WGPU_BACKEND=vulkan``); ``rerun.experimental.ViewerClient``
opens the .rrd / receives a live stream, moves the time cursor and takes PNG screenshots
of the 3D view, which must hold the flock's colours, not just the grey background.

Needs: the ``rerun`` executable (rerun-sdk), libvulkan1 and mesa-vulkan-drivers
(``.ci/install-viewer-deps.sh`` installs them).  Without them the tests skip with the
reason; with ``ZFLOCK_REQUIRE_VIEWER=1`` (set it in CI after installing) they fail instead.
The viewer gets a private HOME with analytics disabled and its HTTP(S) proxy set to a
dead loopback port (it would ask api.github.com for a newer release), so nothing leaves
the machine; it listens on 127.0.0.1 only.
"""
from __future__ import annotations

import ctypes.util
import glob
import io
import os
import subprocess
import time

import numpy as np
import pytest

from conftest_viewer import ROUNDS, synthetic_meta, synthetic_records
from orchestrator.monitor import VIEWER_STOP, _free_port, _port_open
from orchestrator.procgroup import stop_groups

pytestmark = pytest.mark.viewer

STARTUP_TIMEOUT_S = 20.0


def _unavailable(reason: str):
    if os.environ.get("ZFLOCK_REQUIRE_VIEWER") == "1":
        pytest.fail(f"viewer test required but: {reason}")
    pytest.skip(reason)


def _machine_problem() -> str | None:
    from orchestrator.monitor import rerun_executable

    if rerun_executable() is None:
        return "no `rerun` executable (pip install rerun-sdk)"
    if ctypes.util.find_library("vulkan") is None:
        return "no Vulkan loader (libvulkan1); run .ci/install-viewer-deps.sh"
    icds = glob.glob("/usr/share/vulkan/icd.d/*.json") + glob.glob("/etc/vulkan/icd.d/*.json")
    if not icds:
        return "no Vulkan driver (mesa-vulkan-drivers); run .ci/install-viewer-deps.sh"
    try:
        from PIL import Image  # noqa: F401  (matplotlib's dependency)
    except ImportError:
        return "no PIL to decode the screenshot"
    return None




@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    """A headless native viewer on a free loopback port; yields (client, url, log path)."""
    why = _machine_problem()
    if why:
        _unavailable(why)
    from rerun.experimental import ViewerClient

    home = tmp_path_factory.mktemp("viewer-home")
    run = home / "run"
    run.mkdir(mode=0o700)
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(HOME=str(home), XDG_RUNTIME_DIR=str(run), XDG_CONFIG_HOME=str(home / ".config"),
               XDG_DATA_HOME=str(home / ".local/share"), XDG_CACHE_HOME=str(home / ".cache"),
               WGPU_BACKEND="vulkan", RERUN_APP_ONLY="true")
    # the viewer asks api.github.com for a newer release: send any outgoing HTTP(S) to a
    # dead loopback port, so it fails at once and no DNS query leaves the machine
    dead = f"http://127.0.0.1:{_free_port()}"
    env.update({k: dead for k in ("HTTPS_PROXY", "https_proxy", "HTTP_PROXY", "http_proxy", "ALL_PROXY")})
    env.update(NO_PROXY="127.0.0.1,localhost", no_proxy="127.0.0.1,localhost")
    from orchestrator.monitor import rerun_executable

    exe = rerun_executable()
    subprocess.run([exe, "analytics", "disable"], env=env, capture_output=True, timeout=30, check=False)
    port = _free_port()
    log_path = home / "viewer.log"
    with open(log_path, "wb") as logf:
        proc = subprocess.Popen(
            [exe, "--headless", "--bind", "127.0.0.1", "--port", str(port), "--hide-welcome-screen",
             "--memory-limit", "2GB"],
            env=env, stdin=subprocess.DEVNULL, stdout=logf, stderr=subprocess.STDOUT,
            start_new_session=True)
    try:
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        client = None
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while client is None:
            # the gRPC server listens before the renderer is up; the viewer has started
            # when it answers, and it may still die of "no graphics adapter" in between
            if proc.poll() is not None:
                text = log_path.read_text(errors="replace")
                if "No graphics adapter" in text:
                    _unavailable("headless viewer found no graphics adapter (Vulkan); "
                                 "run .ci/install-viewer-deps.sh")
                pytest.fail(f"headless viewer exited ({proc.returncode}): {text[-800:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"headless viewer not answering after {STARTUP_TIMEOUT_S} s")
            if _port_open("127.0.0.1", port, timeout=0.2):
                try:
                    candidate = ViewerClient.connect(url)
                    candidate.get_state()
                    client = candidate
                    time.sleep(0.3)  # and is still alive a moment later
                    if proc.poll() is not None:
                        client = None
                        continue
                except ConnectionError:
                    pass
            time.sleep(0.1)
        yield client, url, log_path
    finally:
        # SIGINT first: on it the viewer removes its /tmp/rerun-data-<pid> (not on SIGTERM)
        stop_groups([proc], VIEWER_STOP)


def flock_pixels(png: bytes) -> tuple[float, int]:
    """(fraction of saturated pixels, number of distinct hue bins with >= 50 of them).
    The 3D view's background and grid are grey, so an empty view gives (≈0, 0); the
    flock adds the leader's gold, four follower colours and the magenta of added edges."""
    from PIL import Image

    img = Image.open(io.BytesIO(png))
    rgb = np.asarray(img.convert("RGB")).astype(int)
    hue = np.asarray(img.convert("HSV"))[..., 0].astype(int)
    saturated = (rgb.max(axis=2) - rgb.min(axis=2)) > 60
    bins = np.bincount(hue[saturated] // 16, minlength=16)
    return float(saturated.mean()), int((bins >= 50).sum())


def _view(state, view_class: str):
    views = [v for v in state.views if v.view_class == view_class]
    assert views, f"no {view_class} view in {[v.view_class for v in state.views]}"
    return views[0]


def _show(client, store_id: str, *, rounds: int | None = ROUNDS, deadline_s: float = 15.0):
    """Make ``store_id`` active (all ``rounds`` + 1 rounds loaded), put the cursor on the
    last round, and return the viewer's state once it shows that recording."""
    end = time.monotonic() + deadline_s
    while True:
        recs = {r.store_id: r for r in client.get_state().recordings}
        rec = recs.get(store_id)
        if rec is not None and (rounds is None or any(
                tl.name == "round" and tl.end == rounds for tl in rec.timelines)):
            break
        assert time.monotonic() < end, f"recording {store_id} not (fully) in the viewer: {recs}"
        time.sleep(0.1)
    client.set_location(rec.location)
    if rounds is not None:
        client.set_time("round", sequence=rounds, play_state="paused", recording=store_id)
    while True:  # the state follows the switch a frame later
        state = client.get_state()
        if state.active_recording == store_id and state.views:
            return state
        assert time.monotonic() < end, f"viewer does not show {store_id}: {state}"
        time.sleep(0.1)


def _screenshot(client, store_id: str, view_class: str = "3D", deadline_s: float = 15.0) -> bytes:
    """PNG of the first ``view_class`` view of ``store_id``'s layout; the view ids of a
    layout the viewer has just switched to can lag a frame, so a stale id is retried."""
    end = time.monotonic() + deadline_s
    while True:
        state = client.get_state()
        try:
            if state.active_recording != store_id:
                raise ConnectionError(f"active recording is {state.active_recording}")
            return client.take_screenshot(_view(state, view_class).view_id)
        except ConnectionError:
            if time.monotonic() > end:
                raise
            time.sleep(0.1)


def test_saved_recording_opens_and_shows_the_flock(viewer, tmp_path):
    from orchestrator.monitor import Monitor

    client, _, _ = viewer
    t0 = time.perf_counter()
    with Monitor("save", tmp_path, synthetic_meta("viewer-save")) as mon:
        mon.log_records(synthetic_records())
    opened = client.open(str(mon.rrd_path))
    assert len(opened.store_ids) == 1, opened
    state = _show(client, opened.store_ids[0])

    # the blueprint was applied: our 3D view, seven time series, the event log, no errors
    classes = sorted(v.view_class for v in state.views)
    assert classes.count("TimeSeries") == 7 and "3D" in classes and "TextLog" in classes, classes
    assert all(not v.reports for v in state.views), [(v.name, v.reports) for v in state.views if v.reports]
    flock = _view(state, "3D")
    assert flock.name == "flock" and flock.origin == "/world"

    png = _screenshot(client, opened.store_ids[0])
    (tmp_path / "flock.png").write_bytes(png)
    frac, hues = flock_pixels(png)
    assert frac > 0.005 and hues >= 4, f"3D view looks blank: {frac:.4f} saturated, {hues} hue bins"
    frac_all, hues_all = flock_pixels(client.take_screenshot())  # the whole window, plots too
    assert frac_all > frac / 10 and hues_all >= hues, (frac_all, hues_all)
    print(f"viewer: saved recording opened and shot in {time.perf_counter() - t0:.1f} s")


def test_connect_mode_streams_into_the_viewer(viewer, tmp_path):
    from orchestrator.monitor import Monitor

    client, url, _ = viewer
    t0 = time.perf_counter()
    records = synthetic_records()
    with Monitor("connect", tmp_path, synthetic_meta("viewer-live"), url=url, flush_interval_s=0) as mon:
        for i in range(0, len(records), 10):  # as telemetry batches would come
            mon.log_records(records[i:i + 10])
        mon.event("follower 2 timed out", "warn")
    end = time.monotonic() + 15
    while True:
        ids = [r.store_id for r in client.get_state().recordings if r.store_id.endswith(":viewer-live")]
        if ids:
            break
        assert time.monotonic() < end, "the live recording never reached the viewer"
        time.sleep(0.2)
    _show(client, ids[0])
    schema = client.get_recording_schema(ids[0], paths_only=True)
    paths = {e.entity_path for e in schema.entities}
    assert {"/world/leader", "/world/followers", "/world/edges/added", "/events"} <= paths, paths

    png = _screenshot(client, ids[0])
    (tmp_path / "live.png").write_bytes(png)
    frac, hues = flock_pixels(png)
    assert frac > 0.005 and hues >= 4, f"3D view looks blank: {frac:.4f} saturated, {hues} hue bins"
    print(f"viewer: live stream received and shot in {time.perf_counter() - t0:.1f} s")


def test_a_flockless_view_counts_as_blank(viewer, tmp_path):
    """The blank check itself: a 3D view of grey points only fails it."""
    import rerun as rr
    import rerun.blueprint as rrb

    client, _, _ = viewer
    path = tmp_path / "grey.rrd"
    rec = rr.RecordingStream("zflock-blank", recording_id="grey")
    rec.save(str(path), default_blueprint=rrb.Blueprint(rrb.Spatial3DView(origin="/world", name="grey")))
    rec.set_time("round", sequence=0)
    rec.log("/world/grey", rr.Points3D(np.random.default_rng(0).normal(size=(50, 3)), colors=[128, 128, 128],
                                       radii=0.1))
    rec.disconnect()
    sid = client.open(str(path)).store_ids[0]
    _show(client, sid, rounds=None)
    frac, hues = flock_pixels(_screenshot(client, sid))
    assert frac < 0.005 and hues < 4, (frac, hues)


def test_spawn_reuses_a_viewer_already_on_the_port(viewer, tmp_path, monkeypatch):
    """``--rerun spawn`` where a viewer already listens on the port streams to it (the
    path of a second run on a desktop); the display check is satisfied by a stand-in."""
    from orchestrator.monitor import Monitor

    client, url, _ = viewer
    fake_display = tmp_path / "wayland-0"
    fake_display.touch()
    monkeypatch.setenv("WAYLAND_DISPLAY", str(fake_display))
    with Monitor("spawn", tmp_path, synthetic_meta("viewer-spawn"), url=url, flush_interval_s=0) as mon:
        assert mon.address == url
        mon.log_records(synthetic_records())
    end = time.monotonic() + 15
    while not any(r.store_id.endswith(":viewer-spawn") for r in client.get_state().recordings):
        assert time.monotonic() < end, "the spawn-mode recording never reached the viewer"
        time.sleep(0.2)
