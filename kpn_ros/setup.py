"""colcon / ament_python build of kpn_ros (``colcon build`` in a workspace holding this folder).

This folder is the Python package itself (the repository root's pip install ships it as
``kpn_ros`` too), hence ``package_dir={"kpn_ros": "."}``; setuptools leaves this script
out of the package. kpn_core must be installed beforehand (``pip install kpn``).
"""
from setuptools import setup

PACKAGE = "kpn_ros"

if __name__ == "__main__":  # the root pip install ships this file as kpn_ros.setup: importing it does nothing
    setup(
        name=PACKAGE,
        version="0.1.0",
        description="KeypointNet ROS 2 node: keypoints, relative pose and markers from a camera stream",
        license="Apache-2.0",
        packages=[PACKAGE],
        package_dir={PACKAGE: "."},
        data_files=[
            ("share/ament_index/resource_index/packages", ["resource/" + PACKAGE]),
            ("share/" + PACKAGE, ["package.xml"]),
            ("share/" + PACKAGE + "/config", ["config/keypoint_node.yaml", "config/keypoint_node.rviz"]),
        ],
        install_requires=["setuptools"],
        zip_safe=True,
        entry_points={"console_scripts": ["keypoint_node = kpn_ros.keypoint_node:main"]},
    )
