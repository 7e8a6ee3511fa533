"""What a ground station needs besides the code, shipped inside the package: the trained policies, the
example configs (with bebop.sdp), the systemd unit and the docs (docs/*.md, the unit's Documentation=).

These folders are links to the repository's top-level policies/, configs/, systemd/ and docs/, which stay the
one copy (the README's commands use those paths); building the wheel copies what the links point to
(pyproject.toml, [tool.setuptools.package-data]). The policies are package data rather than a download
so that an installed daemon flies with no network and the same policies its version was tested with;
`[policies] dir` left out of a config means these.
"""

from __future__ import annotations

from pathlib import Path

HERE = Path(__file__).resolve().parent
POLICIES = HERE / "policies"
CONFIGS = HERE / "configs"
SYSTEMD_UNIT = HERE / "systemd" / "follower.service"
OPERATIONS = HERE / "docs" / "operations.md"
