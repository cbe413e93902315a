"""`colcon build` (colcon from PyPI) puts the node executables where `ros2 run` looks, installs
the launch file and the Foxglove layout, and writes install/setup.bash (colcon-bash); once that
is sourced the installed executables, run by the path the docs give, import the installed copy,
not the source tree (docs/node_stack.md, "colcon": every install/... path its commands name)."""
from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys

import pytest

from stack_support import ROOT

NODES = ("plant_node", "actuator_node", "controller_node", "fault_injector_node",
         "recorder_node", "foxglove_bridge_node")


@pytest.mark.timeout(240)
def test_colcon_install_tree_has_ros2_run_layout(tmp_path):
    if importlib.util.find_spec("colcon_core") is None:
        pytest.skip("colcon-core is not installed (pip install colcon-core colcon-ros "
                    "colcon-python-setup-py; they are in requirements.txt)")
    for plugin in ("colcon_ros", "colcon_python_setup_py", "colcon_bash"):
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
    assert (share / "hyst_adaptive" / "launch" / "stack.launch.py").is_file()
    assert (share / "hyst_adaptive" / "foxglove" / "hyst_adaptive_layout.json").is_file()
    assert (share / "hyst_adaptive" / "config" / "paper_stuck.yaml").is_file()
    # every install/... path the docs' colcon commands name is there (they are run from the
    # directory holding install/, as here)
    doc = (ROOT / "docs" / "node_stack.md").read_text()
    block = re.search(r"\n## colcon\n.*?```bash\n(.*?)```", doc, re.S).group(1)
    named = set(re.findall(r"(?<![\w<>/])install/[\w/.-]*\w", block))
    assert {"install/setup.bash", "install/setup.sh",
            "install/hyst_adaptive/lib/hyst_adaptive/hyst-adaptive"} <= named, named
    for rel in named:
        assert (tmp_path / rel).exists(), f"docs/node_stack.md names {rel}, the build has not"
    # which copy the installed executables import: sourced, the built one; not sourced, the
    # venv's editable source tree (the pitfall the docs warn about)
    assert (install / "setup.bash").is_file() and (install / "setup.sh").is_file()
    site = install / "hyst_adaptive" / "lib" / f"python{sys.version_info[0]}.{sys.version_info[1]}"
    clean = {k: v for k, v in os.environ.items() if k not in (
        "PYTHONPATH", "AMENT_PREFIX_PATH", "COLCON_PREFIX_PATH", "FASTRTPS_DEFAULT_PROFILES_FILE",
        "FASTDDS_DEFAULT_PROFILES_FILE")}
    for setup in ("setup.bash", "setup.sh"):
        shell = "bash" if setup.endswith("bash") else "sh"
        probe = (f". {install / setup} && install/hyst_adaptive/lib/hyst_adaptive/hyst-adaptive "
                 f"--version && "
                 f"{sys.executable} -c 'import os, hyst_adaptive.stack.plant_node as m; "
                 f"print(m.__file__); print(os.environ[\"FASTRTPS_DEFAULT_PROFILES_FILE\"])'")
        p = subprocess.run([shell, "-c", probe], capture_output=True, text=True, timeout=60,
                           env=clean, cwd=tmp_path)
        assert p.returncode == 0, p.stderr
        lines = p.stdout.splitlines()
        assert lines[0].startswith("hyst-adaptive ") and str(site) in lines[0], (setup, lines)
        assert lines[1].startswith(str(site)), (setup, lines)
        # the installed copy names its own Fast DDS profile (package data), which is there
        assert lines[2].startswith(str(site)) and os.path.isfile(lines[2]), (setup, lines)
    p = subprocess.run([str(lib / "hyst-adaptive"), "--version"], capture_output=True,
                       text=True, timeout=60, env=clean, cwd=tmp_path)
    assert p.returncode == 0 and str(ROOT / "hyst_adaptive") in p.stdout, p.stdout
