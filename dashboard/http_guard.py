"""The HTTP rules both of the dashboard's servers keep (live: server.py,
replay: replay.py). See docs/SAFETY.md.

- One guarded entrance (:class:`Entrance`): with a token (always when the
  server binds beyond loopback; on loopback only when one is given), every
  route, WebSocket and the proxied 3D scene needs it: the HttpOnly cookie the
  page gets from ``/?token=...``, or ``Authorization: Bearer TOKEN``. Missing
  or wrong: 401 and nothing runs. Request bodies over ``max_body`` bytes are
  refused (413) before anything reads them.
- Only loopback Host headers unless the operator binds elsewhere on purpose
  (DNS rebinding: a page on another site must not reach 127.0.0.1 by name);
  beyond loopback any Host is answered, but only with the token.
- A POST whose Origin is another site is refused (403); the live server also
  needs an ``X-Client-Id`` header on every POST, a custom header that a
  cross-site page cannot send without a CORS preflight, which is never granted.
- Errors are JSON ``{"ok": false, "detail": ...}``; a request that fails
  validation gets a 422 whose detail names each bad field, for the page to show.

:func:`run_server` is how both are served: uvicorn until Ctrl-C, the URL
announced once it listens.
"""

from __future__ import annotations

import asyncio
import hmac
import ipaddress
import json
import os
import secrets
from collections.abc import Callable
from typing import Any
from urllib.parse import parse_qsl, urlencode

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.middleware.trustedhost import TrustedHostMiddleware

from .requests import valid_client

__all__ = [
    "LOOPBACK_HOSTS",
    "MAX_BODY",
    "ConnectionLimits",
    "TOKEN_ENV",
    "Entrance",
    "guard",
    "is_loopback",
    "allowed_hosts_for",
    "validation_message",
    "run_server",
    "add_entrance_args",
    "entrance_from_args",
]

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1", "[::1]")
MAX_BODY = 1 << 20  # bytes of a request body (1 MiB)
TOKEN_ENV = "CROPNAV_TOKEN"
TOKEN_COOKIE = "cropnav_token"


def _send_json(send, status: int, detail: str, headers: list[tuple[bytes, bytes]] = ()):
    body = json.dumps({"ok": False, "detail": detail}).encode()
    return _send_raw(send, status, body, [(b"content-type", b"application/json"), *headers])


async def _send_raw(send, status: int, body: bytes, headers: list[tuple[bytes, bytes]]) -> None:
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [*headers, (b"content-length", str(len(body)).encode()), (b"cache-control", b"no-store")],
        }
    )
    await send({"type": "http.response.body", "body": body})


class Entrance:
    """ASGI middleware: the token (when there is one) and the body limit, for
    HTTP and WebSocket alike, before any route sees the request."""

    def __init__(self, app, *, token: str | None = None, max_body: int = MAX_BODY, secure: bool = False):
        self.app = app
        self.token = token.encode() if token else None
        self.max_body = max_body
        self.secure = secure

    def cookie_name(self, scope) -> str:
        server = scope.get("server") or ("", 0)
        return f"{TOKEN_COOKIE}_{server[1] if len(server) > 1 else 0}"  # cookies ignore ports: one name per server

    def _given(self, scope, headers: dict[bytes, bytes]) -> list[bytes]:
        out = []
        auth = headers.get(b"authorization", b"")
        if auth[:7].lower() == b"bearer ":
            out.append(auth[7:].strip())
        name = self.cookie_name(scope).encode()
        for part in headers.get(b"cookie", b"").split(b";"):
            k, _, v = part.strip().partition(b"=")
            if k == name:
                out.append(v)
        return out

    def valid(self, value: bytes | str | None) -> bool:
        if self.token is None or value is None:
            return False
        if isinstance(value, str):
            value = value.encode()
        return hmac.compare_digest(value, self.token)

    async def __call__(self, scope, receive, send):
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers: dict[bytes, bytes] = {}
        for k, v in scope.get("headers", ()):
            headers[k.lower()] = (
                headers[k.lower()] + b"; " + v if k.lower() == b"cookie" and k.lower() in headers else v
            )
        if self.token is not None and not any(self.valid(v) for v in self._given(scope, headers)):
            query = parse_qsl(scope.get("query_string", b"").decode("latin-1"), keep_blank_values=True)
            offered = [v for k, v in query if k == "token"]
            if kind == "http" and scope.get("method") == "GET" and offered and self.valid(offered[-1]):
                # the printed URL: set the cookie, and send the page on without the token in its address
                rest = urlencode([(k, v) for k, v in query if k != "token"])
                location = (scope.get("root_path", "") + scope["path"]) + (f"?{rest}" if rest else "")
                cookie = f"{self.cookie_name(scope)}={offered[-1]}; HttpOnly; SameSite=Strict; Path=/" + (
                    "; Secure" if self.secure else ""
                )
                return await _send_raw(
                    send, 303, b"", [(b"location", location.encode()), (b"set-cookie", cookie.encode())]
                )
            detail = "this dashboard needs its token: open the URL it printed (…/?token=…) or send Authorization: Bearer TOKEN"
            if kind == "http":
                return await _send_json(send, 401, detail, [(b"www-authenticate", b"Bearer")])
            return await _deny_websocket(scope, receive, send, 401, detail)
        if kind == "http":
            length = headers.get(b"content-length")
            if length is not None:
                try:
                    n = int(length)
                except ValueError:
                    return await _send_json(send, 400, "malformed Content-Length header")
                if n > self.max_body:
                    return await _send_json(send, 413, f"request body of {n} bytes: the limit is {self.max_body}")
            elif scope.get("method") not in ("GET", "HEAD"):
                # no length given (chunked): read it here, up to the limit, and hand it on
                body, more = b"", True
                while more:
                    message = await receive()
                    if message["type"] != "http.request":
                        return
                    body += message.get("body", b"")
                    more = message.get("more_body", False)
                    if len(body) > self.max_body:
                        return await _send_json(send, 413, f"request body over {self.max_body} bytes")
                receive = _replay(body, receive)
        return await self.app(scope, receive, send)


class ConnectionLimits:
    """At most ``total`` WebSockets at once, ``per_address`` from one client address."""

    def __init__(self, *, total: int = 32, per_address: int = 8):
        import collections
        import threading

        self.total, self.per_address = total, per_address
        self.open: collections.Counter[str] = collections.Counter()
        self.lock = threading.Lock()
        self.refused = 0

    def admit(self, websocket) -> Callable[[], None] | None:
        """A function that gives the place back, or None: no room."""
        address = websocket.client.host if websocket.client else "?"
        with self.lock:
            if sum(self.open.values()) >= self.total or self.open[address] >= self.per_address:
                self.refused += 1
                return None
            self.open[address] += 1
        done = False

        def release() -> None:
            nonlocal done
            with self.lock:
                if not done:
                    done = True
                    self.open[address] -= 1
                    if self.open[address] <= 0:
                        del self.open[address]

        return release


def _replay(body: bytes, receive):
    sent = False

    async def wrapped():
        nonlocal sent
        if not sent:
            sent = True
            return {"type": "http.request", "body": body, "more_body": False}
        return await receive()

    return wrapped


async def _deny_websocket(scope, receive, send, status: int, detail: str) -> None:
    """Refuse a WebSocket at its handshake: an HTTP answer where the server can
    send one (the ASGI websocket.http.response extension), else a plain 403."""
    message = await receive()
    if message["type"] != "websocket.connect":
        return
    if "websocket.http.response" in scope.get("extensions", {}):
        body = json.dumps({"ok": False, "detail": detail}).encode()
        await send(
            {
                "type": "websocket.http.response.start",
                "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())],
            }
        )
        await send({"type": "websocket.http.response.body", "body": body})
    else:
        await send({"type": "websocket.close", "code": 1008, "reason": detail[:120]})


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def allowed_hosts_for(bind_host: str) -> list[str] | None:
    """The Host headers to accept when serving on ``bind_host`` (None: loopback names only)."""
    if is_loopback(bind_host):
        return None
    return ["*"] if bind_host in ("0.0.0.0", "::") else [*LOOPBACK_HOSTS, bind_host]


def validation_message(exc: RequestValidationError) -> tuple[str, list[dict[str, Any]]]:
    parts, errors = [], []
    for err in exc.errors():
        loc = [str(p) for p in err.get("loc", ()) if p not in ("body",)]
        msg = str(err.get("msg", "invalid"))
        msg = msg.removeprefix("Value error, ")
        where = ".".join(loc)
        parts.append(f"{where}: {msg}" if where else msg)
        errors.append({"loc": loc, "msg": msg})
    return "; ".join(parts) or "invalid request", errors


def guard(
    app: FastAPI,
    *,
    allowed_hosts: list[str] | None = None,
    require_client_id: bool = False,
    token: str | None = None,
    max_body: int = MAX_BODY,
    secure: bool = False,
) -> None:
    """Install the rules above on ``app`` (``token``: the entrance's secret, None = open on loopback)."""
    app.state.token = token
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=allowed_hosts or list(LOOPBACK_HOSTS))

    @app.middleware("http")
    async def same_origin_only(request: Request, call_next):
        # a page on another site may not make the browser fetch the API (an <img> of a
        # clip renders one): browsers say so in Sec-Fetch-Site; following a link to the
        # page itself (a document navigation, not under /api) stays possible
        fetch_site = request.headers.get("sec-fetch-site")
        if fetch_site == "cross-site" and (
            request.url.path.startswith("/api") or request.headers.get("sec-fetch-mode") != "navigate"
        ):
            return JSONResponse({"ok": False, "detail": "cross-site request refused"}, status_code=403)
        if request.method == "POST":
            origin = request.headers.get("origin")
            if origin and origin.split("://", 1)[-1] != request.headers.get("host", ""):
                return JSONResponse(
                    {"ok": False, "detail": f"cross-origin request from {origin} refused"}, status_code=403
                )
            if require_client_id and valid_client(request.headers.get("x-client-id")) is None:
                return JSONResponse(
                    {"ok": False, "detail": "missing or malformed X-Client-Id header (4-64 letters, digits, - or _)"},
                    status_code=400,
                )
        return await call_next(request)

    @app.exception_handler(RequestValidationError)
    async def on_invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        message, errors = validation_message(exc)
        return JSONResponse({"ok": False, "detail": message, "errors": errors}, status_code=422)

    @app.exception_handler(HTTPException)
    async def on_http(request: Request, exc: HTTPException) -> JSONResponse:
        return JSONResponse(
            {"ok": False, "detail": exc.detail}, status_code=exc.status_code, headers=getattr(exc, "headers", None)
        )

    @app.exception_handler(Exception)
    async def on_error(
        request: Request, exc: Exception
    ) -> JSONResponse:  # a bug: say so in one line, never a bare 500 page
        import logging

        logging.getLogger(__name__).exception("unhandled error in %s %s", request.method, request.url.path)
        return JSONResponse({"ok": False, "detail": f"internal error: {type(exc).__name__}"}, status_code=500)

    # outermost: nothing runs before the token and the body limit
    app.add_middleware(Entrance, token=token, max_body=max_body, secure=secure)


# --- the command line's side ------------------------------------------------------------


def add_entrance_args(p) -> None:
    p.add_argument(
        "--token",
        default=None,
        help=f"the entrance's secret (default ${TOKEN_ENV}; generated when --host is beyond loopback; "
        "on loopback none unless given)",
    )
    p.add_argument("--tls-cert", default=None, help="serve HTTPS with this certificate (PEM; needs --tls-key)")
    p.add_argument("--tls-key", default=None, help="the certificate's private key (PEM)")


def entrance_from_args(args, prog: str) -> tuple[str | None, dict[str, Any]]:
    """(token or None, uvicorn's TLS settings) from the parsed arguments; raises
    SystemExit(2) with one line for a bad combination."""
    from cropnav.planner.cli_args import usage_error

    token = args.token if args.token is not None else os.environ.get(TOKEN_ENV) or None
    if token is not None and (
        len(token) < 16 or not token.isascii() or not token.isprintable() or any(c in token for c in " ;,&=")
    ):
        raise SystemExit(
            usage_error(
                prog, "--token must be at least 16 printable ASCII characters without spaces, ';', ',', '&' or '='"
            )
        )
    if token is None and not is_loopback(args.host):
        token = secrets.token_urlsafe(24)
    tls: dict[str, Any] = {}
    if bool(args.tls_cert) != bool(args.tls_key):
        raise SystemExit(usage_error(prog, "--tls-cert and --tls-key go together"))
    if args.tls_cert:
        for name, path in (("--tls-cert", args.tls_cert), ("--tls-key", args.tls_key)):
            if not os.path.isfile(path):
                raise SystemExit(usage_error(prog, f"argument {name}: {path}: no such file"))
        tls = {"ssl_certfile": args.tls_cert, "ssl_keyfile": args.tls_key}
    return token, tls


def run_server(
    app: FastAPI,
    *,
    host: str,
    port: int,
    log_level: str,
    on_started: Callable[[str], None],
    token: str | None = None,
    **uvicorn_config: Any,
) -> int:
    """Serve ``app`` with uvicorn until it stops or Ctrl-C; ``on_started(url)`` once it
    listens (with ``?token=`` when there is one, as Jupyter prints it). Exit status 0,
    or 1 when it never started (the port was taken, say)."""
    import uvicorn

    server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level=log_level, **uvicorn_config))
    scheme = "https" if uvicorn_config.get("ssl_certfile") else "http"
    shown = "127.0.0.1" if host in ("127.0.0.1", "0.0.0.0") else (f"[{host}]" if ":" in host else host)
    url = f"{scheme}://{shown}:{port}/" + (f"?token={token}" if token else "")

    async def run() -> None:
        task = asyncio.create_task(server.serve())
        while not server.started and not task.done():
            await asyncio.sleep(0.05)
        if server.started:
            on_started(url)
        await task

    try:
        asyncio.run(run())
    except KeyboardInterrupt:
        pass
    return 0 if server.started else 1
