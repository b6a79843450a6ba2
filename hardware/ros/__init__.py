"""The ROS 1 side of the car: the actuator node (:mod:`hardware.ros.node`) and the message classes
it publishes (:mod:`hardware.ros.messages`).

These modules run under the ROS interpreter (the system's ``python3`` with rospy: Debian's
``python3-rospy``, or ROS Noetic's ``/opt/ros/noetic``), not in the project's virtual environment;
the ``ros`` adapter (:mod:`hardware.adapters.ros`) starts the node as a child process. Standard
library and ROS packages only, in Python 3.8 syntax (Noetic's Python). This package module imports
nothing.
"""
