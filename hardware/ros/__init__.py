"""The ROS 1 side of pushjax: the car's actuator node (:mod:`hardware.ros.node`) and the message
classes it publishes (:mod:`hardware.ros.messages`); the control loop's pose node
(:mod:`hardware.ros.pose_node`), which forwards ``geometry_msgs/PoseStamped`` topics.

These modules run under the ROS interpreter (the system's ``python3`` with rospy: Debian's
``python3-rospy``, or ROS Noetic's ``/opt/ros/noetic``), not in the project's virtual environment;
the ``ros`` adapter (:mod:`hardware.adapters.ros`) and the ``ros`` pose source
(:mod:`hardware.mocap.ros`) start their node as a child process. Standard
library and ROS packages only, in Python 3.8 syntax (Noetic's Python). This package module imports
nothing.
"""
