"""Applications built on the daemon and the protocol: the demo and the relay.

``demo`` runs the daemon on the embedded default (a simulated 12-sensor tracker replayed
or driven by a virtual performer); ``relay`` is the XSUB/XPUB proxy that relays many
daemons to many subscribers.
"""
