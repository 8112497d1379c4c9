"""The arm and its tools for planning: kinematics, limits, collision spheres, IK, TCP choice.

Modules: ``model`` (iiwa 14 kinematics, Jacobians, gravity; datasheet limits), ``tools``
(roller, gripper), ``spheres`` (collision spheres vs a distance field), ``ik`` (constrained
IK of Sec. 7.7.2), ``tcp_assignment`` (Sec. 7.6), ``capability`` (Sec. 7.3). Pure
computation: no PyBullet, no I/O beyond the capability map's cache file.
"""
