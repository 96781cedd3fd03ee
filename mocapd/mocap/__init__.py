"""Live motion capture: tracker sensors on body segments drive the humanoid's DOF.

The method is the orientation-driven one of Molet, Boulic and Thalmann (1999): each
sensed segment's world orientation is its sensor's reading times a constant
sensor-to-segment offset found at calibration; each joint's rotation is the parent
segment's inverse times the child's, decomposed onto that joint's own DOF axes.

``placement`` (which sensor rides on which segment), ``alignment`` (tracker frame to
world), ``calibration`` (sensor-to-segment offsets from a still reference posture),
``solver`` (segment orientations to joint DOF), ``one_euro`` (smoothing),
``time_alignment`` (every sensor's readings brought to one sample time) and
``availability`` (lost sensors fading out). Imports the animation core and the leaf
modules only; the evaluation against ground truth lives in ``mocapd.evaluation``.
"""
