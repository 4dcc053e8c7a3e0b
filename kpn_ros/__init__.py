"""kpn_ros: the ROS 2 Jazzy keypoint node for kpn (see docs/ros.md).

Modules: conversions (ROS messages <-> numpy, pure functions), config (the node's
parameters), pipeline (newest-frame slot, relative-pose reference), stats
(diagnostics bookkeeping), keypoint_node (the node), ament (ros2run registration
for pip installs).
"""
