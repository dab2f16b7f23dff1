"""Cross-site protection of ``vfmpc serve``: the server has no login, so it must not do what
another web site's page asks of the visitor's browser.

- **DNS rebinding.** A foreign site can point its own name at 127.0.0.1 and then read this
  server as if it were its own; its requests carry its name in ``Host``. Every request's
  ``Host`` must name this server: the host it listens on, ``localhost``, a loopback address,
  or a name given with ``--allow-host``. When it listens on every interface (``0.0.0.0``,
  ``::``), also any IP address and the machine's host name: a rebinding attack always carries
  a domain name, so an address is safe.
- **Cross-site requests.** A foreign page can make a browser POST here (a form, ``fetch``
  with ``mode: "no-cors"``), but only as a "simple" request: a ``Content-Type`` other than
  ``application/json`` needs a CORS preflight, which this server never grants. So every
  POST must say ``Content-Type: application/json``, and one whose ``Origin`` is not this
  server (``http://`` + its ``Host``) is refused; a request without ``Origin`` (curl, scripts)
  is fine.

Starlette's ``TrustedHostMiddleware`` does the first check but answers 400 in plain text;
this middleware answers every refusal as the API's JSON ``{"error": "<field>: <why>"}``.
"""
from __future__ import annotations

import ipaddress
import socket
from typing import Any, Iterable

from starlette.datastructures import Headers
from starlette.responses import JSONResponse

from vfmpc.serve.errors import shown

__all__ = ["CrossSiteGuard", "LOCAL_HOSTS", "WILDCARD_HOSTS", "host_name"]

LOCAL_HOSTS = ("localhost", "127.0.0.1", "::1")
WILDCARD_HOSTS = ("0.0.0.0", "::", "")
_SAFE_METHODS = ("GET", "HEAD", "OPTIONS")


def host_name(host: str) -> str:
    """The name in a ``Host`` header, without its port or IPv6 brackets, lower case ("" for
    a malformed header: a port that is not a number)."""
    host = host.strip().lower()
    if host.startswith("["):
        name, _, port = host[1:].partition("]")
        port = port.removeprefix(":") if port.startswith(":") else port
    elif host.count(":") == 1:
        name, _, port = host.partition(":")
    else:
        name, port = host, ""  # a name, or a bare IPv6 address
    if port and not port.isdigit():
        return ""
    return name.rstrip(".")


def _is_address(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


class CrossSiteGuard:
    """ASGI middleware: 403 for a foreign ``Host`` or ``Origin``, 415 for a POST whose body
    is not declared ``application/json``."""

    def __init__(self, app: Any, bound_host: str = "127.0.0.1", allowed_hosts: Iterable[str] = ()):
        self.app = app
        self.wildcard = bound_host in WILDCARD_HOSTS
        names = {*LOCAL_HOSTS, *(host_name(h) for h in allowed_hosts)}
        if self.wildcard:
            names.add(socket.gethostname().lower())
        else:
            names.add(host_name(bound_host))
        self.hosts = frozenset(names - {""})

    def host_allowed(self, host: str) -> bool:
        name = host_name(host)
        return name in self.hosts or (self.wildcard and _is_address(name))

    def refusal(self, method: str, headers: Headers) -> tuple[int, str] | None:
        """(status, message) of a request this server must not answer, else None."""
        host = headers.get("host")
        if host is None:
            return 403, "host: missing Host header"
        if not self.host_allowed(host):
            return 403, (
                f"host: {shown(host)} is not this server (allowed: {', '.join(sorted(self.hosts))}; "
                "`vfmpc serve --allow-host NAME` adds one)"
            )
        if method in _SAFE_METHODS:
            return None
        origin = headers.get("origin")
        if origin is not None and origin.lower() != f"http://{host}".lower():
            return 403, f"origin: a request from {shown(origin)} is not same-origin (this server is http://{host})"
        kind = headers.get("content-type")
        if kind is None or kind.partition(";")[0].strip().lower() != "application/json":
            got = "none" if kind is None else shown(kind)
            return 415, f"content-type: a {method} must send Content-Type: application/json, got {got}"
        return None

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] == "http":
            refused = self.refusal(scope["method"], Headers(scope=scope))
            if refused is not None:
                status, message = refused
                await JSONResponse({"error": message}, status_code=status)(scope, receive, send)
                return
        await self.app(scope, receive, send)
