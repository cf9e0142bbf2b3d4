# Reading logs into streams (`loctool info`, `loctool ingest`, and every stage that reads a log).
# Units in brackets. `loctool config show STAGE` prints the same with every section.
ingest:
  time_source: header  # stamp of each record: the message header's, or the log's receive time
  topics:  # topic overrides
    scan: null  # sensor_msgs/LaserScan topic
    pointcloud: null  # sensor_msgs/PointCloud2 topic
    odometry: null  # nav_msgs/Odometry topic
    wheels: null  # sensor_msgs/JointState topic with the wheel joints
    imu: null  # sensor_msgs/Imu topic
    ground_truth: null  # PoseStamped / PoseWithCovarianceStamped / Odometry topic of the reference
  carmen:  # CARMEN log defaults
    fov: 3.141592653589793  # FLASER field of view [rad]
    angle_min: -1.5707963267948966  # angle of the first FLASER beam [rad]
    max_range: 81.0  # ranges at or above this are no-return beams [m]
    nominal_rate_hz: 10.0  # stamp rate given to lines without timestamps [Hz]
  max_interpolation_gap_s: 0.5  # longest odometry/ground-truth gap a scan stamp may be interpolated across [s]
  gap_warning_s: 1.0  # a stream gap longer than this is reported [s]
  strict: false  # treat a truncated or partly unreadable log as an error
