"""The animation model of the paper (sections 2-3): what every agent is made of.

``skeleton`` (node types, parents-first arrays, direct and inverse transforms),
``kinematics`` (forward kinematics of one posture or a batch), ``joint_decomposition``
(a rotation onto a joint's own DOF axes), ``action`` (the generic action and its life
cycle, specialised actions and their parameters), ``scope`` and ``weights`` (what an
action drives and how strongly), ``blending`` (Equation 1, reference and fast path),
``gm_blending`` (matrix blending of the Global Motion node), ``agent`` (the
meta-controller), ``plugins`` (action kinds found by entry point) and
``frame_consumer`` (actions fed by devices). Section 4, versatile tuning: ``location``
(location modes), ``correction`` (the hook after blending), ``motion_flow`` (the
simulated motion-flow root), ``attachment`` (agents carried by agents), ``floor_contact``,
``collision`` (self-collision of the segment geometry) and ``buffer`` (buffer actions
between colliding sequences).

Imports numpy and the leaf modules only: never a driver, a simulator, the daemon or the
command line.
"""
