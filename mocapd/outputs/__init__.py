"""Outputs: the published postures sent on to other tools in their own protocols.

An output is a plugin (entry-point group ``mocapd.outputs``, like actions and
simulators) configured by an ``[[outputs]]`` table of the daemon config; the daemon loop
hands it every posture of its agent (``hub.OutputHub``). Shipped: ``vmc``, the VMC
protocol over OSC/UDP for VSeeFace, EVMC4U, VMC4UE and VMC4B (``docs/outputs.md``).
An output never blocks the loop: a receiver that is slow or gone costs a counted error.
"""
