# ackermann_msgs/AckermannDrive (ROS 1), field for field as the upstream package defines it, so
# its MD5 sum (computed from the field types and names alone) is upstream's.
# pushjax sets steering_angle and speed; it leaves the three limits at 0 (no limit requested).
float32 steering_angle          # front-axle centre steering angle, rad, positive left
float32 steering_angle_velocity # steering rate limit, rad/s (0: none)
float32 speed                   # signed speed at the rear axle, m/s (negative: reverse)
float32 acceleration            # acceleration limit, m/s^2 (0: none)
float32 jerk                    # jerk limit, m/s^3 (0: none)
