"""Live mocap against ground truth: the one core package that drives simulators.

``motions`` (the truth: a clip or a generated motion), ``segment_poses`` (the world poses
of the segments the sensors ride on), ``rigs`` (each device family's simulated rig and
mounts) and ``ground_truth`` (a run through the real decoders and solver, compared joint
by joint with the motion that made the sensor readings).
"""
