"""Live monitoring as a user sees it: the Rerun web viewer (``rerun --serve-web``) in a real
headless Chromium, while the services, each its own process, stream a run into it.

The viewer draws on one canvas, so the panels are read from the screenshot's pixels
(:mod:`devtools.viewer_shot`): the 3D view and the time series must show colour (data;
the UI is grey), and the picture must change while the run streams (live, not a still).
Skipped, with the reason, where Chromium or playwright is missing.
"""

from __future__ import annotations

import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from devtools.viewer_shot import DRAWS_DATA, ViewerPage, browser_available, panel_stats, viewer_url
from grasp_stabilizer.apps.system import free_port
from tests.conftest import start_process_group, stop_process_group

WHY = browser_available()


def _wait_listening(port: int, proc: subprocess.Popen, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the viewer server exited with {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.2)
    raise TimeoutError(f"nothing listens on {port} after {timeout_s:.0f} s")


def _png(rgb: np.ndarray) -> bytes:
    import io

    from matplotlib import image as mpimg

    buf = io.BytesIO()
    mpimg.imsave(buf, rgb.astype(np.uint8), format="png")
    return buf.getvalue()


def test_panel_figures_tell_data_from_a_grey_ui():
    # what the browser test relies on, with known answers: grey UI -> 0, coloured lines -> their share
    grey = np.full((100, 200, 3), 240)
    grey[:, 100:] = 60
    assert panel_stats(_png(grey))["series"] == 0.0 and panel_stats(_png(grey))["3d"] == 0.0
    drawn = grey.copy()
    drawn[40:42, 110:190] = (30, 120, 230)  # a blue series line in the right half
    s = panel_stats(_png(drawn))
    assert s["series"] > 0.01 and s["3d"] == 0.0


@pytest.mark.skipif(bool(WHY), reason=WHY or "")
def test_the_viewer_draws_the_live_run_in_a_real_browser(tmp_path):
    from grasp_stabilizer.apps.system import SystemClient, client_config, launch
    from grasp_stabilizer.shared.monitor import new_recording_id

    web, grpc = free_port(), free_port()
    rerun = Path(sys.executable).with_name("rerun")
    server = start_process_group(
        [str(rerun), "--serve-web", "--web-viewer-port", str(web), "--port", str(grpc)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        _wait_listening(grpc, server)
        _wait_listening(web, server)
        base = {
            "data_dir": str(tmp_path / "data"),
            "bus.hand_id": "viewer",
            "monitor.sink": "grpc",
            "monitor.url": f"rerun+http://127.0.0.1:{grpc}/proxy",
            "monitor.recording_id": new_recording_id(),
        }
        sysp = launch(base, topology="router", log_dir=tmp_path / "logs")
        client = SystemClient(client_config(sysp, base))
        stop, errors = threading.Event(), []

        def stream() -> None:  # lockstep trials, one after another, until the test has its pictures
            seed = 0
            try:
                while not stop.is_set():
                    client.trial(100, "feedforward", seed=seed)
                    seed += 1
            except Exception as err:  # reported below: a streaming failure fails the test
                if not stop.is_set():
                    errors.append(err)

        try:
            client.wait_up(timeout_s=90)
            with ViewerPage(viewer_url(web, grpc)) as page:
                t = threading.Thread(target=stream, daemon=True)
                t.start()
                # the wasm viewer takes ~30-40 s to start on a software rasteriser
                first = page.wait_for_data(timeout_s=240, min_fraction=DRAWS_DATA)
                png_a, _ = page.shot(tmp_path / "a.png")
                time.sleep(3.0)  # two pictures some frames apart: the picture must move while data streams
                png_b, second = page.shot(tmp_path / "b.png")
                stop.set()
            t.join(timeout=60)
        finally:
            stop.set()
            client.close()
            sysp.stop()
        assert not errors, errors
        assert first["3d"] >= DRAWS_DATA["3d"] and first["series"] >= DRAWS_DATA["series"], first
        assert second["3d"] >= DRAWS_DATA["3d"] and second["series"] >= DRAWS_DATA["series"], second
        import io

        from matplotlib import image as mpimg

        a = mpimg.imread(io.BytesIO(png_a), format="png")
        b = mpimg.imread(io.BytesIO(png_b), format="png")
        changed = float((np.abs(a - b).max(axis=2) > 0.05).mean())
        assert changed > 0.001, f"the viewer did not move while the run streamed ({changed:.5f} of the pixels changed)"
    finally:
        stop_process_group(server)  # the script and the server it started
