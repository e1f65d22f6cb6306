"""Topic names and message types of the stack (ROS-free constants; QoS lives in t2s_common.ros.qos).

See docs/interfaces.md for the field-by-field layout of every message.
"""
from __future__ import annotations

NAMESPACE = '/t2s'

CLOCK = '/clock'                                   # rosgraph_msgs/msg/Clock, once per control step
STATE = NAMESPACE + '/state'                       # nav_msgs/msg/Odometry
ESTIMATE = NAMESPACE + '/estimate'                 # nav_msgs/msg/Odometry, with covariance
CMD = NAMESPACE + '/cmd'                           # sensor_msgs/msg/JointState (effort = [T1, T2])
APPLIED_CMD = NAMESPACE + '/sim/applied_cmd'       # sensor_msgs/msg/JointState, as applied by the sim
DISTURBANCE = NAMESPACE + '/disturbance'           # geometry_msgs/msg/Vector3Stamped (planar)
DISTURBANCE_WRENCH = NAMESPACE + '/disturbance_wrench'  # geometry_msgs/msg/WrenchStamped (quad3d)
DISTURBANCE_ESTIMATE = NAMESPACE + '/estimate/disturbance_wrench'  # geometry_msgs/msg/WrenchStamped
GROUND_TRUTH = NAMESPACE + '/sim/ground_truth'     # nav_msgs/msg/Odometry, the true state
SIM_STATUS = NAMESPACE + '/sim/status'             # diagnostic_msgs/msg/DiagnosticArray
EPISODE = NAMESPACE + '/episode'                   # std_msgs/msg/String (JSON), transient-local
REFERENCE = NAMESPACE + '/reference'               # geometry_msgs/msg/PointStamped
MPC_CONFIG = NAMESPACE + '/mpc/config'             # std_msgs/msg/String (JSON of the parameters)
MPC_DIAGNOSTICS = NAMESPACE + '/mpc/diagnostics'   # diagnostic_msgs/msg/DiagnosticArray
WEIGHTS_FAST = NAMESPACE + '/learner/weights/fast'  # std_msgs/msg/Float32MultiArray
WEIGHTS_SLOW = NAMESPACE + '/learner/weights/slow'  # std_msgs/msg/Float32MultiArray
LEARNER_DIAGNOSTICS = NAMESPACE + '/learner/diagnostics'  # diagnostic_msgs/msg/DiagnosticArray
# Drawn by a viewer (docs/visualization.md): the MPC's plan and the vehicle.
PREDICTED_PATH = NAMESPACE + '/mpc/predicted_path'  # nav_msgs/msg/Path, x_pred of every solve
REFERENCE_PATH = NAMESPACE + '/mpc/reference_path'  # nav_msgs/msg/Path, reference over the horizon
VEHICLE_MARKERS = NAMESPACE + '/viz/vehicle'        # visualization_msgs/msg/MarkerArray
WIND_MARKER = NAMESPACE + '/viz/wind'               # visualization_msgs/msg/Marker (arrow)
TRACKING_ERROR = NAMESPACE + '/viz/tracking_error'  # geometry_msgs/msg/Vector3Stamped, p - p_ref

#: Frame ids.
WORLD_FRAME = 'world'
BODY_FRAME = 'base_link'
