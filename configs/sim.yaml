# The emulated cell: every device is a PyBullet fake on one emulated world.
# `layup cell check configs/sim.yaml` connects and self-tests each of them.
version: 1
name: sim

# KUKA LBR iiwa 14 R820 datasheet; a robot's own `limits:` may tighten any of these.
robot_limits:
  model: iiwa14_r820
  joint_range_deg: [170, 120, 170, 120, 170, 120, 175]
  max_speed_deg_s: [85, 85, 100, 75, 130, 135, 135]
  max_torque_nm: [320, 320, 176, 176, 110, 40, 40]
  workspace_m: {lower: [-1.0, -1.0, 0.0], upper: [1.0, 1.0, 1.35]}
  stiffness_n_m: [1500, 3000]
  max_contact_force_n: 35

devices:
  drape_robot:
    kind: robot
    role: draping
    driver: pybullet.robot
    T_world_robot: {xyz_m: [0.0, -0.75, 0.0], yaw_deg: 90}

  grasp_robot_left:
    kind: robot
    role: grasping
    driver: pybullet.robot
    T_world_robot: {xyz_m: [-0.7, 0.55, 0.0], yaw_deg: -40}

  grasp_robot_right:
    kind: robot
    role: grasping
    driver: pybullet.robot
    T_world_robot: {xyz_m: [0.7, 0.55, 0.0], yaw_deg: -140}

  gripper_left:
    kind: gripper
    driver: pybullet.gripper
    mounted_on: grasp_robot_left
    limits: {max_air_pulse_s: 1.0, motion_timeout_s: 2.0}

  gripper_right:
    kind: gripper
    driver: pybullet.gripper
    mounted_on: grasp_robot_right
    limits: {max_air_pulse_s: 1.0, motion_timeout_s: 2.0}

  heater:
    kind: heater
    driver: pybullet.heater
    limits: {min_setpoint_c: 15, max_setpoint_c: 60}

  camera:
    kind: camera
    driver: pybullet.camera
    # Looking straight down from 1.4 m: the optical z axis points along world -z.
    T_world_camera: {xyz_m: [0.0, 0.0, 1.4], rpy_deg: [180, 0, 0]}
    intrinsics: {width: 640, height: 480, hfov_deg: 65}  # RealSense D415-like depth stream
