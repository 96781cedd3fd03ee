"""Addresses: whether a host stays on this machine (loopback by default, everywhere), and
the ``HOST:PORT`` reading of an HTTP address (here, not in the viewer's server, so that a
command checks its arguments without importing aiohttp)."""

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


def parse_http(text: str) -> tuple[str, int]:
    """``(host, port)`` of ``HOST:PORT``, ``[V6]:PORT``, ``:PORT`` or ``PORT`` (loopback).

    ValueError with the accepted forms for anything else.
    """
    value = text.strip()
    host, sep, port = value.rpartition(":")
    if not sep:
        host, port = "", value
    host = host.strip("[]") or "127.0.0.1"
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--http {text!r}: expected HOST:PORT (e.g. 127.0.0.1:8080) or a port")
    return host, int(port)
