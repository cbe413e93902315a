"""`colcon build` (colcon from PyPI) puts the node executables where `ros2 run` looks."""
from __future__ import annotations

import importlib.util
import os
import subprocess
import sys

import pytest

from stack_support import ROOT

NODES = ("plant_node", "actuator_node", "controller_node", "fault_injector_node",
         "recorder_node")


@pytest.mark.timeout(240)
def test_colcon_install_tree_has_ros2_run_layout(tmp_path):
    if importlib.util.find_spec("colcon_core") is None:
        pytest.skip("colcon-core is not installed (pip install colcon-core colcon-ros "
                    "colcon-python-setup-py; they are in requirements.txt)")
    for plugin in ("colcon_ros", "colcon_python_setup_py"):
        if importlib.util.find_spec(plugin) is None:
            pytest.skip(f"{plugin} is not installed")
    install = tmp_path / "install"
    cmd = [sys.executable, "-m", "colcon", "build", "--base-paths", str(ROOT),
           "--build-base", str(tmp_path / "build"), "--install-base", str(install),
           "--event-handlers", "console_direct-"]
    env = dict(os.environ, COLCON_LOG_PATH=str(tmp_path / "log"), COLCON_HOME=str(tmp_path))
    p = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=200)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    lib = install / "hyst_adaptive" / "lib" / "hyst_adaptive"
    for exe in NODES:
        path = lib / exe
        assert path.is_file(), f"{path} missing (ros2 run looks in lib/<package>/)"
        assert os.access(path, os.X_OK)
        text = path.read_text()
        assert f"hyst_adaptive.stack.{exe}" in text or "load_entry_point" in text or \
            "importlib" in text
    share = install / "hyst_adaptive" / "share"
    assert (share / "ament_index" / "resource_index" / "packages" / "hyst_adaptive").is_file()
    assert (share / "hyst_adaptive" / "package.xml").is_file()
