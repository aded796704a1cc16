"""The Rerun web viewer seen in a real browser: headless Chromium (driven by playwright) opens
``rerun --serve-web``'s page, waits for the wasm viewer to draw, and takes a screenshot; the
picture's panels are measured, so a test can tell a viewer that draws data from a blank one.

Rerun's viewer draws everything on one canvas (egui), so there is no DOM to query: what the panels
show is read from the pixels. The UI itself is grey; data is colour (series lines, the hand's
tendons, the tool, contact arrows), so the share of coloured pixels in each panel of the project's
blueprint (the 3D view on the left half, the time series on the right) says whether it draws data.

    python -m devtools.viewer_shot --web-port 9090 --grpc-port 9876 -o viewer.png
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any
from urllib.parse import quote

#: Chromium flags that make WebGL work with no GPU (SwiftShader, the software rasteriser).
CHROMIUM_ARGS = ["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]
#: A pixel is "coloured" when its channels spread by more than this (0-255): grey UI spreads by ~0.
COLOUR_SPREAD = 60
#: The blueprint's panels as fractions of the picture (x0, y0, x1, y1), below the top bar and above the timeline.
PANELS = {
    "3d": (0.02, 0.08, 0.48, 0.80),
    "series": (0.52, 0.08, 0.98, 0.80),
    # the fourth of the five series panels: L_eval and L_opt, drawn only while stabilizing
    "loss": (0.52, 0.63, 0.98, 0.75),
}


def chromium_path() -> str | None:
    """The Chromium to drive: $GS_CHROMIUM, else ``chromium`` / ``chromium-browser`` / ``google-chrome`` on PATH."""
    env = os.environ.get("GS_CHROMIUM")
    if env:
        return env if Path(env).exists() else None
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    return None


def browser_available() -> str:
    """Empty when a browser can be driven here, else why not (for a skip reason)."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install playwright; its own browser download is not needed)"
    if chromium_path() is None:
        return "no Chromium on PATH (apt-get install chromium, or set GS_CHROMIUM)"
    return ""


def viewer_url(web_port: int, grpc_port: int, host: str = "127.0.0.1") -> str:
    """The page of ``rerun --serve-web``, pointed at its gRPC proxy."""
    return f"http://{host}:{web_port}/?url={quote(f'rerun+http://{host}:{grpc_port}/proxy', safe='')}"


def panel_stats(png: bytes) -> dict[str, float]:
    """The share of coloured pixels in each panel of a screenshot."""
    import io

    import numpy as np
    from matplotlib import image as mpimg

    img = mpimg.imread(io.BytesIO(png), format="png")[..., :3]
    rgb = (img * 255).astype(np.int16) if img.dtype != np.uint8 else img.astype(np.int16)
    h, w = rgb.shape[:2]
    spread = rgb.max(axis=2) - rgb.min(axis=2)
    out = {}
    for name, (x0, y0, x1, y1) in PANELS.items():
        region = spread[int(y0 * h) : int(y1 * h), int(x0 * w) : int(x1 * w)]
        out[name] = float((region > COLOUR_SPREAD).mean())
    out["all"] = float((spread > COLOUR_SPREAD).mean())
    return out


class ViewerPage:
    """A headless Chromium tab on the viewer; ``shot()`` returns the picture and its panel figures."""

    def __init__(self, url: str, size: tuple[int, int] = (1600, 900)):
        from playwright.sync_api import sync_playwright

        self._pw = sync_playwright().start()
        try:
            self.browser = self._pw.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
            self.page = self.browser.new_page(viewport={"width": size[0], "height": size[1]})
            self.page.goto(url, wait_until="load", timeout=60_000)
        except Exception:
            self._pw.stop()
            raise

    def shot(self, path: str | Path | None = None) -> tuple[bytes, dict[str, float]]:
        png = self.page.screenshot(path=str(path) if path else None)
        return png, panel_stats(png)

    def wait_for_data(self, timeout_s: float, min_fraction: dict[str, float], poll_s: float = 2.0) -> dict[str, float]:
        """Screenshot until every panel's coloured share reaches its minimum; the last figures."""
        deadline = time.monotonic() + timeout_s
        stats: dict[str, float] = {}
        while time.monotonic() < deadline:
            _, stats = self.shot()
            if all(stats.get(k, 0.0) >= v for k, v in min_fraction.items()):
                return stats
            time.sleep(poll_s)
        raise TimeoutError(f"the viewer's panels did not draw data within {timeout_s:.0f} s: {stats}")

    def close(self) -> None:
        try:
            self.browser.close()
        finally:
            self._pw.stop()

    def __enter__(self) -> "ViewerPage":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


#: What "the panels draw data" means for a screenshot of the project's blueprint.
DRAWS_DATA = {"3d": 0.01, "series": 0.005}
#: ... and that it draws a stabilized trial (the loss panel has lines).
DRAWS_STABILIZING = {**DRAWS_DATA, "loss": 0.001}


def screenshot_viewer(
    web_port: int, grpc_port: int, out: str | Path, host: str = "127.0.0.1", settle_s: float = 40.0, timeout_s: float = 150.0
) -> dict[str, Any]:
    """Open the viewer, wait until its panels draw data (at least ``settle_s`` for the wasm to
    start and the data to stream), save the screenshot at ``out``; its figures."""
    t0 = time.monotonic()
    with ViewerPage(viewer_url(web_port, grpc_port, host)) as page:
        stats = page.wait_for_data(timeout_s, DRAWS_DATA)
        rest = settle_s - (time.monotonic() - t0)
        if rest > 0:
            time.sleep(rest)  # more of the run streamed in: a fuller picture, not a condition
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        _, stats = page.shot(out)
    return {"colored_fraction": stats["all"], "panels": stats, "after_s": round(time.monotonic() - t0, 1)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Screenshot the Rerun web viewer in headless Chromium")
    ap.add_argument("--web-port", type=int, default=9090)
    ap.add_argument("--grpc-port", type=int, default=9876)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--settle", type=float, default=40.0, help="s to let the viewer start and data stream in")
    ap.add_argument("-o", "--out", default="viewer.png")
    args = ap.parse_args(argv)
    why = browser_available()
    if why:
        raise SystemExit(f"viewer_shot: {why}")
    print(json.dumps(screenshot_viewer(args.web_port, args.grpc_port, args.out, args.host, args.settle), indent=2))


if __name__ == "__main__":
    main()
