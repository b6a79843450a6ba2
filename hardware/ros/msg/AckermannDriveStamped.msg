# ackermann_msgs/AckermannDriveStamped (ROS 1): a drive command with its time stamp and frame.
Header          header
AckermannDrive  drive
