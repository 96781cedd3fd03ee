"""Agent models built on the animation core: the 128-DOF humanoid and object agents.

``humanoid`` builds the skeleton of the paper's Table 1 (19 body parts, 68 + 2 x 30 DOF)
with its rest posture and display geometry; ``objects`` builds rigid object agents (a box,
a balloon, a horizontal bar) from shipped or user TOML files.
"""
