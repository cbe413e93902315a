"""The ROS 2 node stack: thin rclpy adapters around the control core.

One node class per file (``ros2 run hyst_adaptive <name>``):

- :class:`~hyst_adaptive.stack.plant_node.PlantNode` integrates the plant, publishes the state (and
  owns ``/clock`` in lockstep);
- :class:`~hyst_adaptive.stack.actuator_node.ActuatorNode` one per actuator: hysteresis (eq. 2) +
  failure (eq. 4);
- :class:`~hyst_adaptive.stack.controller_node.ControllerNode` reference, control law and update laws;
- :class:`~hyst_adaptive.stack.fault_injector_node.FaultInjectorNode` the single place faults enter;
- :class:`~hyst_adaptive.stack.recorder_node.RecorderNode` writes the recording (MCAP).

Importing this package does not import rclpy; the node modules do. It names the stack's Fast DDS
profile in the environment (``dds.use_profile``: heartbeats every 100 ms), before any node,
launcher or client of ours creates its first DDS participant, unless a profile is named already.
"""
from hyst_adaptive.stack.dds import use_profile

use_profile()

NODE_NAMES = ("plant_node", "actuator_node", "controller_node", "fault_injector_node",
              "recorder_node")
