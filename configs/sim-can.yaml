# The emulated cell with the real CANopen drivers for the heater (CiA 404) and both grippers
# (CiA 401). They talk CANopen on python-can's virtual bus, where `simulate: true` starts the
# device simulators in-process (canopen LocalNodes with the same EDS files): the drivers run
# exactly the code they run on hardware. Robots and camera are PyBullet fakes.
# docs/canopen.md lists the objects used; configs/cell.example.yaml shows a real bus.
version: 1
name: sim-can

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
    driver: canopen.gripper
    mounted_on: grasp_robot_left
    limits: {max_air_pulse_s: 1.0, motion_timeout_s: 2.0}
    options:
      interface: virtual
      channel: layup-sim-can
      node_id: 0x11
      eds: layup-gripper-cia401.eds     # shipped in drivers/canopen/eds/
      heartbeat_consumer_s: 0.2
      simulate: true

  gripper_right:
    kind: gripper
    driver: canopen.gripper
    mounted_on: grasp_robot_right
    limits: {max_air_pulse_s: 1.0, motion_timeout_s: 2.0}
    options:
      interface: virtual
      channel: layup-sim-can
      node_id: 0x12
      eds: layup-gripper-cia401.eds
      heartbeat_consumer_s: 0.2
      simulate: true

  heater:
    kind: heater
    driver: canopen.heater
    limits: {min_setpoint_c: 15, max_setpoint_c: 60}
    options:
      interface: virtual
      channel: layup-sim-can
      node_id: 0x10
      eds: layup-heater-cia404.eds
      heartbeat_consumer_s: 0.2
      simulate: true
      simulator: {time_constant_s: 8.0, ambient_c: 21.0}

  camera:
    kind: camera
    driver: pybullet.camera
    T_world_camera: {xyz_m: [0.0, 0.0, 1.4], rpy_deg: [180, 0, 0]}
    intrinsics: {width: 640, height: 480, hfov_deg: 65}
