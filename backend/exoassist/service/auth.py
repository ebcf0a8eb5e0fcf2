"""Who may change things (the control token) and which pages may open websockets (Origin).

With ``EXOASSIST_TOKEN`` set, every change (POST, PATCH, PUT, DELETE under ``/api/``, and
``patch``/``reset``/``step`` messages on a websocket) needs the token: HTTP as
``Authorization: Bearer <token>``, websocket messages in their ``token`` field (or the
handshake's Authorization header).  Watching (GET, the stream) stays open.  Tokens are
compared in constant time.
"""

from __future__ import annotations

import hmac
import ipaddress
from collections.abc import Mapping
from urllib.parse import urlsplit

from fastapi import HTTPException, Request
from fastapi.security import HTTPBearer

from .config import ServiceConfig

#: Documents the scheme in the OpenAPI page (the check itself is :func:`check_request`).
bearer = HTTPBearer(auto_error=False, description="EXOASSIST_TOKEN, needed for changes when the server has one")

CHANGING_METHODS = frozenset({"POST", "PUT", "PATCH", "DELETE"})


def token_matches(expected: str | None, given: str | None) -> bool:
    """True if no token is required, or ``given`` equals it (constant-time comparison)."""
    if expected is None:
        return True
    if given is None:
        return False
    return hmac.compare_digest(given.encode("utf-8", "surrogatepass"), expected.encode("utf-8"))


def bearer_token(authorization: str | None) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header value, else None."""
    if not authorization:
        return None
    scheme, _, value = authorization.strip().partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        return None
    return value.strip()


def needs_token(method: str, path: str) -> bool:
    return method.upper() in CHANGING_METHODS and path.startswith("/api/")


def check_request(config: ServiceConfig, method: str, path: str, authorization: str | None) -> str | None:
    """None if the request may proceed, else why not (-> 401)."""
    if config.token is None or not needs_token(method, path):
        return None
    given = bearer_token(authorization)
    if given is None:
        return "this server needs a token for changes: send 'Authorization: Bearer <token>'"
    if not token_matches(config.token, given):
        return "wrong token"
    return None


def require_token(request: Request) -> None:
    """FastAPI dependency: 401 unless the request carries the control token (when one is set)."""
    config: ServiceConfig = request.app.state.config
    why = check_request(config, request.method, request.url.path, request.headers.get("authorization"))
    if why is not None:
        raise HTTPException(status_code=401, detail=why, headers={"WWW-Authenticate": "Bearer"})


def origin_allowed(config: ServiceConfig, headers: Mapping[str, str]) -> bool:
    """A websocket handshake's Origin is the server's own page (same host:port), one of
    ``allowed_origins``, or absent (not a browser).  ``null`` and anything else is refused."""
    origin = headers.get("origin")
    if origin is None:
        return True
    origin = origin.strip().rstrip("/")
    if origin in config.allowed_origins:
        return True
    try:
        parts = urlsplit(origin)
    except ValueError:
        return False
    if parts.scheme not in ("http", "https") or not parts.netloc:
        return False
    host = (headers.get("host") or "").strip().lower()
    return bool(host) and parts.netloc.lower() == host


def is_loopback(host: str) -> bool:
    """Whether binding to ``host`` only reaches this machine."""
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False
