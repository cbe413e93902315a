from glob import glob

from setuptools import find_packages, setup

package_name = "hyst_adaptive"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*", "bench"]),
    # the Fast DDS profile the stack names for its processes (hyst_adaptive/stack/dds.py)
    package_data={"hyst_adaptive.stack": ["fastdds.xml"]},
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", glob("config/*.yaml")),
        # ros2 launch hyst_adaptive stack.launch.py (generated: hyst-adaptive launch-file)
        ("share/" + package_name + "/launch", glob("launch/*.launch.py")),
        # the Foxglove layout (generated: hyst-adaptive foxglove-layout)
        ("share/" + package_name + "/foxglove", glob("foxglove/*.json")),
    ],
    # Versions are pinned in requirements.txt only.
    install_requires=["numpy", "sympy", "PyYAML", "matplotlib", "mcap", "mcap-ros2-support",
                      "rosbags", "foxglove-sdk", "dask[distributed]", "distributed", "pyarrow"],
    zip_safe=True,
    maintainer="hyst_adaptive developers",
    maintainer_email="hyst-adaptive@example.invalid",
    description="Robust adaptive failure compensation of hysteretic actuators for parametric "
                "strict-feedback systems: control core, ROS 2 node stack, MCAP analysis.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "hyst-adaptive = hyst_adaptive.cli:main",
            "plant_node = hyst_adaptive.stack.plant_node:main",
            "actuator_node = hyst_adaptive.stack.actuator_node:main",
            "controller_node = hyst_adaptive.stack.controller_node:main",
            "fault_injector_node = hyst_adaptive.stack.fault_injector_node:main",
            "recorder_node = hyst_adaptive.stack.recorder_node:main",
            "foxglove_bridge_node = hyst_adaptive.stack.foxglove_bridge_node:main",
        ],
    },
)
