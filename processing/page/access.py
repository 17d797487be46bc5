"""Who may look at the page: the address it binds and the access token off loopback.

On a loopback address (the default, 127.0.0.1) only this machine can connect, and requests must
name a loopback host (a page elsewhere cannot reach it by DNS rebinding). Any other address needs
an access token, given or generated; every request must then carry it: as ``?token=`` (the page is
then redirected to itself without it, with the token set as a cookie), in the
``lightrig_token_<port>`` cookie, or as ``Authorization: Bearer <token>``. Browsers keep cookies by
host, not by port: the port in the name keeps two pages on one machine from overwriting each
other's token (every service on that host is still sent it, as cookies go).
"""
from __future__ import annotations

import hmac
import ipaddress
import re
import secrets
from urllib.parse import parse_qs

from processing.errors import InputError

COOKIE = "lightrig_token"
TOKEN_RE = re.compile(r"[A-Za-z0-9_.~-]{16,256}")
LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})


def parse_bind(text: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``[ADDR:]PORT`` as (address, port): ``8765``, ``0.0.0.0:8765``, ``[::1]:8765``. Port 0 picks a
    free port. The address must be an IP address or ``localhost`` (a name could resolve elsewhere)."""
    text = str(text).strip()
    m = re.fullmatch(r"(?:\[(?P<v6>[0-9A-Fa-f:.]+)\]:|(?P<host>[^:\[\]]+):)?(?P<port>\d{1,5})", text)
    if m is None:
        raise InputError(f"--http {text!r}: expected [ADDR:]PORT, e.g. 8765, 127.0.0.1:8765, 0.0.0.0:8765 or [::1]:8765")
    port = int(m.group("port"))
    if not 0 <= port <= 65535:
        raise InputError(f"--http {text!r}: the port must be in 0..65535")
    host = m.group("v6") or m.group("host") or default_host
    if host == "localhost":
        host = "127.0.0.1"
    try:
        ipaddress.ip_address(host)
    except ValueError:
        raise InputError(f"--http {text!r}: {host!r} is not an IP address (give one, e.g. 0.0.0.0 for every "
                         "interface, or 127.0.0.1)") from None
    return host, port


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def resolve_token(host: str, given: str | None) -> tuple[str | None, bool]:
    """The token the server will demand (None: none needed, loopback without one) and whether it
    was generated here (then it is printed once, with the page's address)."""
    if given is not None:
        if not TOKEN_RE.fullmatch(given):
            raise InputError("--token must be 16-256 characters of A-Z a-z 0-9 _ . ~ - "
                             "(or leave it out off loopback to have one generated)")
        return given, False
    if is_loopback(host):
        return None, False
    return secrets.token_urlsafe(24), True


def cookie_name(port: int) -> str:
    return f"{COOKIE}_{int(port)}"


def request_token(path_query: str, headers, cookie: str = COOKIE) -> tuple[str | None, bool]:
    """The token a request carries, and whether it came in the query (then the page sets the cookie
    named ``cookie``)."""
    if "?" in path_query:
        try:
            q = parse_qs(path_query.split("?", 1)[1], max_num_fields=16)
        except ValueError:  # more fields than any address of the page has: no token from it
            q = {}
        if q.get("token"):
            return q["token"][0], True
    auth = headers.get("Authorization", "")
    if auth.startswith("Bearer "):
        return auth[7:].strip(), False
    # Parsed here, not with http.cookies: its unquoting is quadratic in backslashes (CVE-2024-7592,
    # 0.4 s of CPU for an 8 KB header on Python 3.11.7), and it ran before the token was checked.
    # A token is never quoted (TOKEN_RE): name=value pairs split on ";" are all there is to read.
    for part in (headers.get("Cookie") or "").split(";"):
        name, eq, value = part.strip().partition("=")
        if eq and name == cookie:
            return value.strip(), False
    return None, False


def redact(text: str) -> str:
    """``text`` (a request line, a path) with any token in it masked, for the logs."""
    return re.sub(r"(token=)[^&\s\"']*", r"\1...", text)


def token_ok(expected: str | None, got: str | None) -> bool:
    if expected is None:
        return True
    return got is not None and hmac.compare_digest(expected.encode(), got.encode("utf-8", "replace"))


def host_ok(host_header: str | None, bound_host: str, token_required: bool) -> bool:
    """Off loopback the token guards the page; on loopback without one, the Host header must name
    a loopback host, so a web page elsewhere cannot reach the page through DNS rebinding."""
    if token_required:
        return True
    if not host_header:
        return False
    h = host_header.strip().lower()
    m = re.fullmatch(r"\[([0-9a-f:.]+)\](?::\d+)?|([^:]+)(?::\d+)?", h)
    if m is None:
        return False
    name = m.group(1) or m.group(2)
    return name in LOOPBACK_NAMES or is_loopback(name)
