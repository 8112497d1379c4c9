# A real layup cell. Copy this file, measure your poses, and run
#     layup cell check my-cell.yaml
# before anything else: it connects to, activates and self-tests every device.
#
# Units: metres, seconds, newtons, degrees Celsius; angles in degrees (converted once on load).
version: 1
name: layup-cell-1

# Limits every robot command is checked against before anything moves. The numbers are the
# KUKA LBR iiwa 14 R820 datasheet; a configuration may tighten them (per robot under its own
# `limits:`), never loosen them: a looser value is refused on load.
robot_limits:
  model: iiwa14_r820
  joint_range_deg: [170, 120, 170, 120, 170, 120, 175]   # +- per joint
  max_speed_deg_s: [85, 85, 100, 75, 130, 135, 135]
  max_torque_nm: [320, 320, 176, 176, 110, 40, 40]
  # Box, in each robot's base frame, that the flange must stay in. Keep z >= 0 above the table.
  workspace_m: {lower: [-1.0, -1.0, 0.0], upper: [1.0, 1.0, 1.35]}
  stiffness_n_m: [1500, 3000]      # Cartesian impedance range per axis (process: 1500-3000)
  max_contact_force_n: 35          # drape force is 15-30 N; margin for force-control overshoot

devices:
  # Robot and camera drivers for real hardware ship as separate packages that register their
  # names under the `layup.drivers` entry points; `fri.robot` and `realsense.camera` below stand
  # for those names: replace them with what your driver package registers.
  drape_robot:
    kind: robot
    role: draping                   # presses the ply with the roller
    driver: fri.robot
    # Base pose in the world (mold table) frame: position in m, rotation about z in degrees.
    # A full 4x4 matrix (4 lists of 4 numbers) is accepted too.
    T_world_robot: {xyz_m: [0.0, -0.75, 0.0], yaw_deg: 90}
    options: {host: 172.31.1.147, port: 30200}
    limits:
      max_contact_force_n: 30       # tighter than the shared block, for this robot only

  grasp_robot_left:
    kind: robot
    role: grasping                  # holds the undraped part of the ply
    driver: fri.robot
    T_world_robot: {xyz_m: [-0.7, 0.55, 0.0], yaw_deg: -40}
    options: {host: 172.31.1.148, port: 30200}

  grasp_robot_right:
    kind: robot
    role: grasping
    driver: fri.robot
    T_world_robot: {xyz_m: [0.7, 0.55, 0.0], yaw_deg: -140}
    options: {host: 172.31.1.149, port: 30200}

  # Grippers and heater are CANopen devices on one SocketCAN bus (docs/canopen.md): the
  # grippers are pneumatic parallel grippers with an air-jet valve on a CiA 401 I/O node, the
  # heater a CiA 404 temperature controller. Bring the bus up at the devices' bit rate first:
  #     sudo ip link set can0 up type can bitrate 500000
  # Each device needs its own node id (1..127), set on the device (switches or LSS). `eds:` is
  # the device's EDS file from its vendor (a path); the names below are the profiles' EDS files
  # shipped in drivers/canopen/eds/, which the simulators use too.
  gripper_left:
    kind: gripper
    driver: canopen.gripper
    mounted_on: grasp_robot_left
    limits:
      max_air_pulse_s: 0.5          # a longer jet lifts the ply off the mold
      motion_timeout_s: 1.5
    options:
      interface: socketcan          # or pcan, kvaser, ixxat, ... (python-can interfaces)
      channel: can0
      bitrate: 500000               # used by interfaces that set it; SocketCAN takes it from ip
      node_id: 0x11
      eds: layup-gripper-cia401.eds # or /etc/layup/eds/your-valve-terminal.eds
      heartbeat_consumer_s: 0.5     # a device silent this long is reported lost
      response_timeout_s: 0.1       # SDO answer and PDO confirmation timeout
      connect_timeout_s: 2.0        # boot-up after NMT reset, then OPERATIONAL

  gripper_right:
    kind: gripper
    driver: canopen.gripper
    mounted_on: grasp_robot_right
    limits: {max_air_pulse_s: 0.5, motion_timeout_s: 1.5}
    options: {interface: socketcan, channel: can0, bitrate: 500000, node_id: 0x12,
              eds: layup-gripper-cia401.eds, heartbeat_consumer_s: 0.5}

  heater:
    kind: heater
    driver: canopen.heater
    limits:
      min_setpoint_c: 15
      max_setpoint_c: 60            # prepreg resin cures quickly above this
    options: {interface: socketcan, channel: can0, bitrate: 500000, node_id: 0x10,
              eds: layup-heater-cia404.eds, heartbeat_consumer_s: 0.5}

  camera:
    kind: camera
    driver: realsense.camera        # a separately installed driver package
    # Pose of the optical frame (x right, y down, z forward) from the hand-eye calibration.
    T_world_camera:
      - [1.0,  0.0,  0.0, 0.0]
      - [0.0, -1.0,  0.0, 0.0]
      - [0.0,  0.0, -1.0, 1.4]
      - [0.0,  0.0,  0.0, 1.0]
    intrinsics: {width: 640, height: 480, fx: 596.3, fy: 596.3, cx: 319.5, cy: 239.5}
    options: {serial: "000000000000"}
