"""Motion-capture pose sources of the control loop: OptiTrack NatNet (direct), ROS ``PoseStamped``
topics (``vrpn_client_ros`` and the like, through a rospy child process), and the ``motioncapture``
package (Vicon, Qualisys, VRPN, OptiTrack), over one shared layer:

* :mod:`hardware.mocap.frames`: a capture system's 3-D world frame (Y-up or Z-up, any axis mapping)
  to the project's planar ``(x m, y m, theta rad)``, and each rigid body's pivot offset;
* :mod:`hardware.mocap.filter`: freshness, outlier (jump) rejection with re-acquisition, and per-body
  statistics (rate, latency, counts) that the control loop writes into its cycle log;
* :mod:`hardware.mocap.source`: the base every source shares (``read(wall_now)`` as
  :class:`hardware.poses.MocapSource` has it) and the body configuration.

Beside them, :mod:`hardware.mocap.natnet_server` is the other end of the NatNet stream: an encoder and
server of its own, through which the simulator plays OptiTrack Motive.

Standard library (numpy only through the optional ``motioncapture`` package); no JAX. This package
module imports nothing.
"""
