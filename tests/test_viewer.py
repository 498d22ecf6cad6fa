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

import io
import os
import time

import numpy as np
import pytest

from conftest_viewer import ROUNDS, synthetic_meta, synthetic_records

pytestmark = [pytest.mark.viewer, pytest.mark.slow]

STARTUP_TIMEOUT_S = 20.0


def _unavailable(reason: str):
    if os.environ.get("ZFLOCK_REQUIRE_VIEWER") == "1":
        pytest.fail(f"viewer test required but: {reason}")
    pytest.skip(reason)


@pytest.fixture(scope="module")
def headless():
    """A headless native viewer on a free loopback port (orchestrator/monitor/viewers.py)."""
    from orchestrator.monitor import HeadlessViewer, MonitorError, headless_problem

    why = headless_problem()
    if why is None:
        try:
            from PIL import Image  # noqa: F401  (matplotlib's dependency)
        except ImportError:
            why = "no PIL to decode the screenshot"
    if why:
        _unavailable(why)
    v = HeadlessViewer(startup_timeout_s=STARTUP_TIMEOUT_S)
    try:
        v.start()
    except MonitorError as exc:
        if "graphics adapter" in str(exc):
            _unavailable(str(exc))
        pytest.fail(str(exc))
    try:
        yield v
    finally:
        v.stop()


@pytest.fixture(scope="module")
def viewer(headless):
    """(client, url, log path) of the headless viewer."""
    return headless.client, headless.url, headless.log_path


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

    # the blueprint was applied: the 3-D view, the time series, the status, the event log, no errors
    classes = sorted(v.view_class for v in state.views)
    assert classes.count("TimeSeries") >= 12 and {"3D", "TextLog", "TextDocument", "Tensor"} <= set(classes), classes
    assert all(not v.reports for v in state.views), [(v.name, v.reports) for v in state.views if v.reports]
    flock = _view(state, "3D")
    assert flock.name.startswith("the flock") and flock.origin == "/world"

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


# --------------------------------------------------------------------------- the layout, per flock size


def _size_run(n: int, out):
    """A short in-process run with the monitor saving: paper-case-3 (N = 4), swarm-16 with
    10 % of the measurements lost (N = 16), the bench's 8 × 8 grid (N = 64)."""
    import zflock
    from orchestrator.bench import scaled_scenario

    if n == 4:
        sc = zflock.load("paper-case-3", duration_s=4.0)
    elif n == 16:
        sc = zflock.load("swarm-16", duration_s=3.0, overrides={"network.drop_probability": 0.1, "network.seed": 1})
    else:
        sc = scaled_scenario(n, 200)
    with zflock.run(sc, mode="inproc", out=out, rerun="save") as result:
        assert result.ok, result.error
    return sc


def _series_per_entity(rrd) -> dict[str, int]:
    """How many series each time-series entity of the recording draws (its static SeriesLines names)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    (store,) = reader.recordings()
    out = {}
    for ch in reader.stream(store=store).to_chunks():
        if not ch.is_static:
            continue
        rb = ch.to_record_batch()
        names = [c for c in rb.schema.names if c.endswith("SeriesLines:names")]
        if names:
            out[ch.entity_path] = len(rb.column(names[0]).to_pylist()[0])
    return out


def _contents(blueprint: dict, view) -> list[str]:
    q = blueprint.get(f"/view/{view.view_id}/ViewContents", {}).get("ViewContents", {}).get("query", [])
    q = [q] if isinstance(q, str) else list(q)
    return [e.replace("$origin", view.origin.rstrip("/")) for e in q]


def _matches(expr: str, path: str) -> bool:
    return path == expr or (expr.endswith("/**") and (path + "/").startswith(expr[:-2]))


@pytest.mark.parametrize("n", [4, 16, 64])
def test_the_layout_read_back_from_the_viewer(headless, tmp_path, n):
    """Per flock size, as a person would open it: the layout the viewer holds (read back
    from it) has a 3-D flock, a control view and a health view; no time-series view draws
    more than 16 series; the estimator's adaptation view draws θ̂ on a scale where it
    moves; the default timeline is simulated time; no view reports an error; and the
    whole window, saved, shows the flock's colours."""
    t0 = time.perf_counter()
    _size_run(n, tmp_path / "run")
    rrd = tmp_path / "run" / "monitor.rrd"
    c = headless.client
    sid = c.open(str(rrd)).store_ids[0]
    end = time.monotonic() + 30
    while not any(r.store_id == sid and r.timelines for r in c.get_state().recordings):
        assert time.monotonic() < end, "the recording did not load"
        time.sleep(0.2)
    c.set_location({r.store_id: r for r in c.get_state().recordings}[sid].location)
    while True:
        bp = c.get_blueprint(store_id=sid).blueprint
        if any(k.startswith("/view/") for k in bp):
            break
        assert time.monotonic() < end, "no layout for the recording"
        time.sleep(0.2)
    assert bp["/time_panel"]["TimePanelBlueprint"]["timeline"] == "sim_time"  # before anyone moves the cursor
    sid2, state = headless.show(rrd)
    views = state.views
    assert all(not v.reports for v in views), [(v.name, v.reports) for v in views if v.reports]
    by_class: dict[str, list] = {}
    for v in views:
        by_class.setdefault(v.view_class, []).append(v)
    assert len(by_class["3D"]) == 1 and by_class["3D"][0].origin == "/world"
    names = [v.name for v in views]
    assert any(nm.startswith("‖u_i‖ [N]") for nm in names), names  # control
    assert any(nm.startswith("rounds/s") for nm in names) and any(nm.startswith("CPU") for nm in names), names  # health

    schema = {e.entity_path for e in c.get_recording_schema(sid, paths_only=True).entities}
    series = _series_per_entity(rrd)
    counts = {}
    for v in by_class["TimeSeries"]:
        exprs = _contents(bp, v)
        counts[v.name] = sum(series.get(path, 1) for path in schema if any(_matches(e, path) for e in exprs))
    assert counts and max(counts.values()) <= 16, {k: v for k, v in counts.items() if v > 16}
    if n > 8:
        assert any("(band)" in nm for nm in names) and any("F1–F16" in nm for nm in names), names

    # the adaptation view: θ̂_i − θ̂_i(0) from 0, each follower's line spanning a good part
    # of the view's own range (the old view drew θ̂ on the true masses' axis, flat)
    from test_monitor import _column

    path = "/series/theta_drift/followers" if n <= 8 else "/series/theta_drift/band"
    _, vals = _column(rrd, path, "Scalars:scalars")
    vals = np.asarray(vals, dtype=float)
    assert np.allclose(vals[0], 0.0)
    lo, hi = np.nanmin(vals), np.nanmax(vals)
    assert hi > lo
    spans = np.nanmax(vals, axis=0) - np.nanmin(vals, axis=0)
    assert (spans >= 0.1 * (hi - lo)).sum() >= (min(2, vals.shape[1]) if n <= 8 else 1), spans  # band: its max

    shot = tmp_path / f"window-{n}.png"
    headless.screenshot(shot, settle_s=2.0)
    frac, hues = flock_pixels(shot.read_bytes())
    assert frac > 0.005 and hues >= 4, f"the window looks blank: {frac:.4f} saturated, {hues} hue bins"
    print(f"viewer: N = {n} run, opened, read back and shot in {time.perf_counter() - t0:.1f} s")


def test_two_layouts_in_one_viewer_each_keep_their_own(headless, tmp_path):
    """A viewer keeps one layout per application id: a 16-follower run opened after a
    4-follower one must get its own (bands), not the first one's (it did, with one app id
    shared by every run)."""
    import zflock

    for name, out in (("paper-case-3", "a"), ("swarm-16", "b")):
        with zflock.run(zflock.load(name, duration_s=0.5), mode="inproc", out=tmp_path / out, rerun="save") as r:
            assert r.ok, r.error
    _, state_a = headless.show(tmp_path / "a" / "monitor.rrd")
    names_a = {v.name for v in state_a.views}
    headless.show(tmp_path / "b" / "monitor.rrd")
    end = time.monotonic() + 15
    while True:
        names_b = {v.name for v in headless.client.get_state().views}
        if any("(band)" in nm for nm in names_b):
            break
        assert time.monotonic() < end, f"the second run shows the first one's layout: {sorted(names_b)}"
        time.sleep(0.2)
    assert not any("(band)" in nm for nm in names_a)
