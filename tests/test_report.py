"""The report page, rendered by a real headless Chromium: tables and images load."""

import base64
import html
import os
import re
import shutil
import subprocess

import pytest

from shelfscan.sweep.runner import run_sweep

CHROMIUM = shutil.which("chromium")


@pytest.fixture(scope="module")
def report(smoke_dir, tmp_path_factory):
    from conftest import run_cli

    out = tmp_path_factory.mktemp("report")
    grid = out / "grid.yaml"
    grid.write_text(
        "tf_drift_z_m_per_s: [0.0, 0.02]\n"
        "approaches:\n  assisted: {voxel_size_m: [0.01]}\n"
        "  kinfu: {voxel_size_m: [0.01], icp_iterations: [[10, 6, 4]]}\n"
    )
    run_sweep(smoke_dir, out / "r.sqlite", grid, workers=2, progress=False)
    run_cli("report", out / "r.sqlite", "--out", out / "page", check_rc=0)
    return out / "page" / "index.html"


def test_report_has_every_thesis_table_and_figure(report):
    page = report.read_text()
    for number in ("4.1", "4.2", "4.3", "4.4", "4.5", "4.6", "4.7", "4.8", "4.9"):
        assert f"Table {number}:" in page
    assert page.count("<table>") == 12  # Tables 4.1-4.9, the drift table, pick success and its ATE classes
    pick = page[page.index("Box detection and pick success") :]
    assert "pick success, faces, map alone [%]" in pick and "ATE &lt; 5 cm class predict" in pick
    assert "pick success, faces, with articles [%]" in pick
    assert "<th>ATE &lt; 5 cm</th>" in pick  # the class row, escaped
    assert all(
        f"<tr class='pick'><th>{a}, subvoxel</th><td>10 mm</td>" in pick for a in ("assisted (hits)", "kinfu")
    )  # the grid's approaches
    for figure in (
        "fig4_1_mismatch.png",
        "fig4_4_ate_bands.png",
        "fig4_6_ate_histograms.png",
        "fig4_2_kinfu_best.png",
        "fig4_3_kinfu_worst.png",
        "fig4_7_drift_ate.png",
        "fig4_7_drift_mismatch.png",
        "fig4_7_assisted_drift.png",
        "fig4_7_kinfu_drift.png",
    ):
        # embedded: the page is one file
        embedded = re.search(rf"<img src='data:image/png;base64,([A-Za-z0-9+/=]+)' alt='{figure}'>", page)
        assert embedded and base64.b64decode(embedded.group(1)).startswith(b"\x89PNG"), figure
    assert list(report.parent.iterdir()) == [report]
    assert "0.467" in page  # a published number of Table 4.1 (Empty, 2 mm, KinFu)
    # the store's 10 mm runs fit no table over 2-5 mm: the thesis's columns alone, and why
    assert "No run in this store fits this table (it takes realistic recordings at 2 mm, 3 mm" in page
    # provenance: the code, the command, the machine
    assert "by shelfscan 0.1.0+" in page and "<code>shelfscan report " in page and " cores, Python " in page
    assert "a smoke test, not a verdict" in page  # 4 KinectFusion runs decide nothing
    assert "thesis 7.1 %" in page
    assert "Fig. 4.7: the thesis saw" in page and "20 mm/s" in page
    # the drift table comes from the runs: Assisted's error grows with the drift, KinectFusion's does not
    ate = {
        name: [float(x) for x in re.findall(r"<td>([\d.]+) mm / ", row)]
        for name, row in re.findall(r"<tr><th>(assisted|kinfu)</th>(.*?)</tr>", page)
    }
    assert ate["assisted"][1] > ate["assisted"][0] + 3 and ate["kinfu"][1] == ate["kinfu"][0]


@pytest.mark.skipif(CHROMIUM is None and not os.environ.get("CI"), reason="Debian chromium not installed")
def test_report_renders_in_headless_chromium(report, tmp_path):
    assert CHROMIUM, "CI must have Debian's chromium (make test installs it)"
    proc = subprocess.run(
        [
            CHROMIUM,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={tmp_path / 'profile'}",
            "--dump-dom",
            report.as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    body = re.search(r"<body[^>]*>", proc.stdout)
    assert body, proc.stderr[-2000:]
    expected = int(re.search(r'data-images="(\d+)"', body.group(0)).group(1))
    loaded = re.search(r'data-images-loaded="(\d+)"', body.group(0))
    assert expected >= 5 and loaded and int(loaded.group(1)) == expected
    assert proc.stdout.count("<table>") == 12
    # every column group has its header: in each two-row table head, the second row has one header
    # per column the first row's groups span
    for head1, head2 in re.findall(r"<table><tr><th rowspan=\"2\"></th>(.*?)</tr><tr>(.*?)</tr>", proc.stdout):
        spans = sum(int(n) for n in re.findall(r'colspan="(\d+)"', head1))
        assert spans == head2.count("<th>") and spans > 0
    captions = re.findall(r"<figcaption>(.*?)</figcaption>", proc.stdout)
    assert captions and all(len(html.unescape(c)) <= 80 for c in captions), captions
