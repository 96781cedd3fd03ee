"""Files of motion: reading and writing postures, never a device.

``bvh`` (BVH reader with located errors, the humanoid's writer, retargeting by joint
map), ``jsonl`` (postures as JSON lines) and ``posture_recording`` (published postures
turned into a BVH file as they arrive).
"""
