"""``launch/stack.launch.py`` (for ``ros2 launch`` on a full ROS 2 install) is generated from the
launcher's own node list, so the two cannot drift: the shipped file is what ``hyst-adaptive
launch-file`` writes now, and run against stand-ins for ``launch``/``launch_ros`` (not on PyPI,
so the real ones cannot run here) it starts every node of ``launcher.node_specs`` with the ROS
arguments ``launch`` gives it: the one ``/**`` parameter file with the common parameters, the
actuators' namespace remaps and indices, the recorder's output; with the ``namespace`` launch
argument, the namespaces ``launch --namespace`` gives them."""
from __future__ import annotations

import ast
import sys
import types
from pathlib import Path

import pytest
import yaml

from hyst_adaptive.core.config import load_scenario
from hyst_adaptive.stack.launch_file import launch_file_text
from hyst_adaptive.stack.launcher import common_params, node_specs

from stack_support import CONFIG, ROOT

SHIPPED = ROOT / "launch" / "stack.launch.py"


def test_shipped_launch_file_is_freshly_generated():
    text = launch_file_text(CONFIG, load_scenario(CONFIG))
    assert SHIPPED.read_text() == text, ("regenerate: hyst-adaptive launch-file "
                                         "config/paper_stuck.yaml --out launch/stack.launch.py")
    ast.parse(text)


class _Recorder:
    def __init__(self, *args, **kw):
        self.args, self.kw = args, kw


@pytest.fixture
def fake_launch(monkeypatch, tmp_path):
    """Minimal stand-ins for launch, launch.actions and launch_ros.actions."""
    launch = types.ModuleType("launch")
    launch.LaunchDescription = lambda entities: list(entities)
    actions = types.ModuleType("launch.actions")
    actions.DeclareLaunchArgument = type("DeclareLaunchArgument", (_Recorder,), {})
    actions.OpaqueFunction = type("OpaqueFunction", (_Recorder,), {})
    ros_actions = types.ModuleType("launch_ros.actions")
    ros_actions.Node = type("Node", (_Recorder,), {})
    launch_ros = types.ModuleType("launch_ros")
    for name, mod in (("launch", launch), ("launch.actions", actions),
                      ("launch_ros", launch_ros), ("launch_ros.actions", ros_actions)):
        monkeypatch.setitem(sys.modules, name, mod)
    share = tmp_path / "share"
    (share / "hyst_adaptive").mkdir(parents=True)
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path))
    (share / "ament_index" / "resource_index" / "packages").mkdir(parents=True)
    (share / "ament_index" / "resource_index" / "packages" / "hyst_adaptive").write_text("")
    return tmp_path


@pytest.mark.parametrize("namespace, stack_ns", [("", "/"), ("rig1", "/rig1"),
                                                 ("/lab/rig_2", "/lab/rig_2")])
def test_launch_file_starts_what_the_launcher_starts(fake_launch, tmp_path, namespace, stack_ns):
    ns: dict = {}
    exec(compile(SHIPPED.read_text(), str(SHIPPED), "exec"), ns)
    entities = ns["generate_launch_description"]()
    declared = {e.args[0]: e.kw["default_value"] for e in entities
                if type(e).__name__ == "DeclareLaunchArgument"}
    (opaque,) = [e for e in entities if type(e).__name__ == "OpaqueFunction"]
    sc = load_scenario(CONFIG)
    common = common_params(CONFIG, sc)
    assert set(declared) == set(common) | {"output", "namespace"}
    assert declared["namespace"] == ""
    assert declared["scenario"].endswith("share/hyst_adaptive/config/paper_stuck.yaml")
    cfg = dict(declared, scenario=str(CONFIG), output=str(tmp_path / "run.mcap"),
               namespace=namespace)
    context = types.SimpleNamespace(launch_configurations=cfg)
    nodes = opaque.kw["function"](context)
    specs = node_specs(sc, tmp_path / "run.mcap", namespace=stack_ns)
    assert len(nodes) == len(specs)
    for node, spec in zip(nodes, specs):
        assert node.kw["package"] == "hyst_adaptive"
        assert node.kw["executable"] == spec.module.rsplit(".", 1)[1]
        ros_args = node.kw["ros_arguments"]
        assert ros_args[0] == "--params-file"
        params = yaml.safe_load(Path(ros_args[1]).read_text())
        # the same /** parameter file as the launcher writes (values as in the launch args)
        assert params == {"/**": {"ros__parameters": common}}
        want = spec.argv("python", ros_args[1])
        assert ros_args == want[want.index("--ros-args") + 1:], spec.role
    roles = {s.role for s in specs}
    assert roles == {"plant", "controller", "actuator_1", "actuator_2", "fault_injector",
                     "recorder"}
    text = SHIPPED.read_text()
    for s in specs:                                # every executable is a console script
        assert s.module.rsplit(".", 1)[1] in (ROOT / "setup.py").read_text()
    assert "'actuator_1'" in text and "'actuator_2'" in text and "output:=" in text
    if stack_ns != "/":
        assert {s.namespace for s in specs} == {stack_ns, f"{stack_ns}/actuator_1",
                                                f"{stack_ns}/actuator_2"}


def test_launch_file_for_another_shape(tmp_path):
    third = ROOT / "config" / "third_order.yaml"
    text = launch_file_text(third, load_scenario(third))
    assert "'actuator_3'" in text and "'third_order.yaml'" in text
