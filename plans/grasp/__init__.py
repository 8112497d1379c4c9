"""Grasp planning (paper Sec. 6): where the grasping robots hold the ply at every stage."""

#: Default wall-time limit of each grasping robot's search, s. A safety net, not a budget:
#: the searches stop when nothing improves (mold D's in about 9 s each on two cores), and a
#: search cut by the clock gives a plan that depends on the machine's speed and load.
GRASP_TIME_LIMIT_S = 60.0
