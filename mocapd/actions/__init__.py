"""The specialised actions shipped with mocapd (entry-point group ``mocapd.actions``).

Motion generators of the paper: ``keyframe`` (a BVH clip), ``live-mocap`` (tracker
sensors, a frame consumer), ``walk`` (procedural gait with a speed regulator), ``reach``
(two-bone arm IK and grasp), ``fall`` (an object under gravity); test signals and small
motions: ``oscillate`` (a sinusoid on chosen DOF, the paper's Table 2), ``breathing``
(added-mode chest motion), ``nod`` (head nod), ``spin`` (turn the agent about a world
axis). ``docs/actions.md`` lists their parameters.
"""
