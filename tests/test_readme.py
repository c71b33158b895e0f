"""The README says what the code does: its skip reasons are exactly the code's, its layout names the
package's folders."""

import re
from pathlib import Path

import shelfscan
from shelfscan.errors import SkipReason

ROOT = Path(shelfscan.__file__).parent.parent.parent
README = (ROOT / "README.md").read_text()


def test_readme_lists_exactly_the_skip_reasons():
    section = README[README.index("Skip reasons (") :]
    section = section[: section.index("\n\n", section.index("| reason |"))]
    named = set(re.findall(r"`([a-z_]+)`", section.split("\n", 1)[1]))
    assert named == {reason.value for reason in SkipReason}


def test_readme_layout_names_every_package_folder():
    layout = README[README.index("## Layout") :]
    package = Path(shelfscan.__file__).parent
    folders = {p.parent.relative_to(package).as_posix() for p in package.rglob("__init__.py")} - {"."}
    for folder in folders:
        assert f"{folder}/" in layout, folder
