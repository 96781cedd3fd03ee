"""Whether a host name or address stays on this machine (loopback by default, everywhere)."""

from __future__ import annotations

import ipaddress


def is_loopback_host(host: str) -> bool:
    """Whether ``host`` names this machine only (``localhost``, 127.0.0.0/8, ``::1``;
    brackets around an IPv6 address allowed). ``*``, interface and host names are not
    provably local and give False."""
    host = host.strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False
