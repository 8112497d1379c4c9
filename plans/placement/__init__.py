"""Where the robots stand around the mold (paper Sec. 7.2-7.8), verified by constrained IK.

Modules: ``types`` (Placement, Evaluation), ``tasks`` (drape strokes and grasp locations as
waypoints with TCPs and tolerance cones), ``layer1`` (feasible set, capability-map scores,
local search), ``exact`` (layer 2), ``anytime`` (both cores), ``baselines`` (Table 5's
baseline 2), ``cell`` (all three robots), ``output`` (files and the layout picture). Pure
computation plus the files ``output`` is asked to write; no PyBullet, no CLI.
"""
