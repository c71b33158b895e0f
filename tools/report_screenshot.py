"""A report's whole page as one PNG (docs/report-*.png): Debian's headless Chromium, cropped to the
page's content, 256 colours. Run: .venv/bin/python tools/report_screenshot.py REPORT/index.html OUT.png"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image  # matplotlib's own dependency

# flags as the report's page test: no network, no first-run or background work
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
]
WINDOW = (1280, 16000)  # taller than any report page: cropped below


def main(page: str, out: str) -> int:
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run(
            [
                "chromium",
                *CHROMIUM_FLAGS,
                f"--user-data-dir={profile}",
                f"--screenshot={out}",
                f"--window-size={WINDOW[0]},{WINDOW[1]}",
                Path(page).resolve().as_uri(),
            ],
            capture_output=True,
            timeout=300,
            check=True,
        )
    image = Image.open(out).convert("RGB")
    content = np.flatnonzero((np.asarray(image) < 250).any(axis=(1, 2)))
    image = image.crop((0, 0, image.width, min(image.height, int(content[-1]) + 40)))
    image.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(out, optimize=True)
    print(f"{out}: {image.width}x{image.height}")
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:3]))
