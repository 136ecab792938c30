"""Screenshots of the 3D viewer for stored runs (the paper cases), into docs/img/.

    .venv/bin/python benchmarks/screenshot_cases.py runs/case1.zarr runs/case2.zarr ...

Opens each store in `pipebed.viewer.start_viewer`, loads the page in headless Chromium (Debian's
package, software WebGL), waits for the scene to settle on the last frame and saves
docs/img/view_<store name>.png.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from playwright.sync_api import sync_playwright

from pipebed.viewer import start_viewer

ROOT = Path(__file__).resolve().parents[1]
ARGS = ["--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
        "--disable-background-networking"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("stores", nargs="+", type=Path)
    ap.add_argument("--wait", type=float, default=15.0, help="seconds for the scene to settle")
    args = ap.parse_args()
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path="/usr/bin/chromium", args=ARGS)
        for store in args.stores:
            viewer, url = start_viewer(store)
            try:
                viewer.frame_slider.value = viewer.n_frames - 1
                page = browser.new_page(viewport={"width": 1400, "height": 800})
                page.goto(url)
                time.sleep(args.wait)
                out = ROOT / "docs" / "img" / f"view_{store.stem}.png"
                page.screenshot(path=str(out))
                page.close()
                print(out)
            finally:
                viewer.close()
        browser.close()


if __name__ == "__main__":
    main()
