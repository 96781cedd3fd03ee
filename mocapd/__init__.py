"""mocapd: a live motion-capture server after the AGENTlib framework of EPFL's VRlab.

One package per concept (``docs/architecture.md`` draws the tree and its import rules):

- ``mocapd.animation``: the paper's animation model: skeleton, kinematics, action, scope,
  weights, Equation 1 and GM blending, the agent, action plugins;
- ``mocapd.models``: the humanoid of Table 1 and the object agents;
- ``mocapd.actions``: the specialised actions shipped (keyframe, live mocap, ...);
- ``mocapd.mocap``: live motion capture: placement, calibration, solver, filters;
- ``mocapd.io``: BVH read/write and retargeting, JSON lines, posture recordings;
- ``mocapd.scenario``: scenario files and their rendering;
- ``mocapd.evaluation``: ground truth through the simulators (rigs, motions, comparison);
- ``mocapd.daemon``: the real-time loop, publishing, control;
- ``mocapd.apps``: the demo and the relay, built on the daemon and the protocol;
- ``mocapd.cli``: the ``mocapd`` command.

Three leaf modules serve every room and import nothing of mocapd: ``mocapd.rotations``
(quaternion and matrix algebra), ``mocapd.faults`` (counted, logged faults) and
``mocapd.tomlsource`` (TOML with located errors). ``mocapd.drivers``,
``mocapd.protocol`` and ``mocapd.simulators`` live in their own top-level folders: the
hardware side, the wire format and virtual devices.
"""

__version__ = "0.1.0"
