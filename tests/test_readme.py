"""The README and the manual say what the code does: the README's quick start and examples run as
written, the skip reasons listed are exactly the code's, the layout names the package's folders,
and nothing points outside the repository."""

import os
import re
import subprocess
import sys
from pathlib import Path

import shelfscan
from shelfscan.errors import SkipReason

ROOT = Path(shelfscan.__file__).parent.parent.parent
README = (ROOT / "README.md").read_text()
DOCS = ROOT / "docs"


def test_docs_list_exactly_the_skip_reasons():
    text = (DOCS / "outputs.md").read_text()
    section = text[text.index("Skip reasons (") :]
    section = section[: section.index("\n\n", section.index("| reason |"))]
    named = set(re.findall(r"`([a-z_]+)`", section.split("\n", 1)[1]))
    assert named == {reason.value for reason in SkipReason}


def test_layout_names_every_package_folder():
    layout = (DOCS / "layout.md").read_text()
    package = Path(shelfscan.__file__).parent
    folders = {p.parent.relative_to(package).as_posix() for p in package.rglob("__init__.py")} - {"."}
    for folder in folders:
        assert f"{folder}/" in layout, folder


def test_readme_links_resolve_and_nothing_points_outside_the_repository():
    assert "../shared" not in README
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", README):
        assert (ROOT / target).exists(), target
    for path in re.findall(r"`((?:bench/results|examples|docs)/[\w./-]+)`", README):
        assert (ROOT / path).exists(), path


def test_readme_examples_run_as_written(tmp_path):
    block = README[README.index("## Examples, on the smoke set") :]
    block = block[block.index("```sh\n") + 6 :]
    commands = block[: block.index("```")].strip().splitlines()
    assert len(commands) >= 8
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    for command in commands:
        proc = subprocess.run(["bash", "-c", command], cwd=tmp_path, env=env, capture_output=True, text=True)
        assert proc.returncode == 0, f"{command}\n{proc.stderr[-2000:]}"
    for made in (
        "run/shelf_1_c2/boxes.json",
        "run/shelf_1_c2/metrics.json",
        "run-stacks/shelf_1_c2/trajectory.png",
        "run-drift/shelf_1_c2/summary.json",
        "results.csv",
        "report/index.html",
    ):
        assert (tmp_path / made).stat().st_size > 0, made


def test_quick_start_make_demo_as_written():
    """`make demo` in the checkout, as the README says (`make test`, the other command, is what runs
    this); its outputs are the ones the README lists."""
    proc = subprocess.run(["make", "demo"], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "warning" not in (proc.stdout + proc.stderr).lower(), proc.stderr
    demo = ROOT / "demo_out"
    for name in re.findall(r"`(\w+\.\w+)`", README[README.index("It makes `demo_out/`") :].split("\n\n")[0]):
        if name != "results.sqlite":
            assert (demo / "run" / "shelf_1_c2" / name).exists() or (demo / "report" / name).exists(), name
    assert (demo / "results.sqlite").exists()
    table = proc.stdout[proc.stdout.index("mean scores over") :]
    rows = {line.split("  ")[0].strip() for line in table.splitlines()[3:] if line.strip()}
    assert rows >= {"assisted (binary)", "assisted (hits)", "kinfu", "fused"}, table
