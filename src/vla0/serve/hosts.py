"""Where ``vla0 serve`` listens and who may connect: the address to bind (an IPv6 literal may be
written in brackets, as in a URL), ``host:port`` and the ``ws://`` URL, the rule that only loopback
is served without a token, the token check of a connection's ``Authorization`` header, and one
bind-and-release of the address before minutes of loading weights.
"""

from __future__ import annotations

import hmac
import ipaddress
import socket

from vla0.errors import UserError


def listen_host(host: str) -> str:
    """The address to bind: an IPv6 literal may be written as in a URL, in brackets ([::1])."""
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False


def host_port(host: str, port: int) -> str:
    """host:port, an IPv6 literal in brackets ([::1]:8000)."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


def ws_url(host: str, port: int) -> str:
    """The address a client connects to (ws://[::1]:8000 for IPv6)."""
    return f"ws://{host_port(host, port)}"


def check_bind(host: str, token: str | None) -> None:
    """Only loopback may be served without a token."""
    if token is None and not is_loopback(host):
        raise UserError(
            f"refusing to listen on {host} without a token: anyone who can reach it could drive the "
            "robot; give --token or --token-file (or bind 127.0.0.1)"
        )


def authorized(header: str | None, token: str) -> bool:
    """Whether an ``Authorization`` header carries ``Bearer <token>`` (compared in constant time)."""
    return header is not None and hmac.compare_digest(header.encode(), f"Bearer {token}".encode())


def check_listen(host: str, port: int) -> None:
    """Bind and release the address once (as the server will, SO_REUSEADDR): a taken port or a
    foreign address is refused before minutes of loading weights."""
    try:
        infos = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        for family, kind, proto, _, address in infos:
            with socket.socket(family, kind, proto) as sock:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                if family == socket.AF_INET6 and hasattr(socket, "IPPROTO_IPV6"):
                    sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)  # as asyncio binds
                sock.bind(address)
    except OSError as e:
        raise UserError(f"cannot listen on {host_port(host, port)}: {e.strerror or e}") from None
