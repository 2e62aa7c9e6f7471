"""The wheel ships the MJCF models and every package: a non-editable install finds them and runs the command."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_ships_the_models_and_a_plain_install_loads_them(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path), str(ROOT)],
        check=True,
        capture_output=True,
    )
    (wheel,) = tmp_path.glob("safe_suite-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "safe_suite/assets/cartpole.xml" in names and "safe_suite/assets/acrobot.xml" in names
    assert {"safe_suite/cli/__init__.py", "safe_suite/cli/envs.py", "safe_suite/bench/data.py"} <= set(names)
    target = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        check=True,
        capture_output=True,
    )
    code = (
        "import safe_suite, gymnasium\n"
        "from safe_suite.envs.base import asset_path\n"
        "print(safe_suite.__file__)\n"
        "print(asset_path('cartpole.xml'))\n"
        "gymnasium.make('SafeAcrobot-v0').reset(seed=0)\n"
    )
    # python -S skips the .pth files, so the editable install of this checkout is out of the way;
    # the dependencies still come from this environment's site-packages, after the plain install.
    site_packages = sysconfig.get_paths()["purelib"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(target), site_packages])}
    result = subprocess.run([sys.executable, "-S", "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    package_file, model_file = result.stdout.split()
    assert package_file.startswith(str(target)) and model_file.startswith(str(target))
    # The command runs from the plain install and reports the wheel's version.
    version = re.search(r'^version = "([^"]+)"$', (ROOT / "pyproject.toml").read_text(), re.MULTILINE).group(1)
    result = subprocess.run([sys.executable, "-S", "-m", "safe_suite", "--version"], capture_output=True, text=True,
                            env=env, cwd=tmp_path)
    assert result.returncode == 0 and result.stdout.strip() == f"safe-suite {version}", result.stderr
