"""The package installs the way `./kites` installs it, quietly."""

from __future__ import annotations

import json
import subprocess
import sys
import venv

from tests.rig import ROOT

PACKAGES = ("kite", "sim", "router", "viewer", "deploy", "piece", "bench", "tape", "cave")
WHERE = "import json, sys, importlib.util as u; print(json.dumps([u.find_spec(n).origin for n in sys.argv[1:]]))"


def test_an_editable_install_prints_nothing_under_quiet_and_finds_the_packages_here(tmp_path):
    # A bare environment (no pip, no dependencies): only the build of the editable wheel is exercised, with
    # build isolation as in `./kites`. A flat layout left implicit made setuptools warn here, through --quiet.
    env = tmp_path / "env"
    venv.create(env, with_pip=False)
    python = str(env / "bin" / "python")
    done = subprocess.run([sys.executable, "-m", "pip", "--python", python, "install", "--quiet", "--no-deps",
                           "--disable-pip-version-check", "-e", str(ROOT)],
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout + done.stderr == ""
    found = subprocess.run([python, "-c", WHERE, *PACKAGES], cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert found.returncode == 0, found.stderr
    assert json.loads(found.stdout) == [str(ROOT / name / "__init__.py") for name in PACKAGES]
