"""The HTTP rules both of the dashboard's servers keep (live: server.py,
replay: replay.py).

- Only loopback Host headers unless the operator binds elsewhere on purpose
  (DNS rebinding: a page on another site must not reach 127.0.0.1 by name).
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
import ipaddress
from collections.abc import Callable
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.middleware.trustedhost import TrustedHostMiddleware

from .requests import valid_client

__all__ = ["LOOPBACK_HOSTS", "guard", "is_loopback", "allowed_hosts_for", "validation_message", "run_server"]

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1", "[::1]")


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


def guard(app: FastAPI, *, allowed_hosts: list[str] | None = None, require_client_id: bool = False) -> None:
    """Install the rules above on ``app``."""
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=allowed_hosts or list(LOOPBACK_HOSTS))

    @app.middleware("http")
    async def same_origin_only(request: Request, call_next):
        if request.method == "POST":
            origin = request.headers.get("origin")
            if origin and origin.split("://", 1)[-1] != request.headers.get("host", ""):
                return JSONResponse({"ok": False, "detail": f"cross-origin request from {origin} refused"}, status_code=403)
            if require_client_id and valid_client(request.headers.get("x-client-id")) is None:
                return JSONResponse(
                    {"ok": False, "detail": "missing or malformed X-Client-Id header (4-64 letters, digits, - or _)"}, status_code=400
                )
        return await call_next(request)

    @app.exception_handler(RequestValidationError)
    async def on_invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        message, errors = validation_message(exc)
        return JSONResponse({"ok": False, "detail": message, "errors": errors}, status_code=422)

    @app.exception_handler(HTTPException)
    async def on_http(request: Request, exc: HTTPException) -> JSONResponse:
        return JSONResponse({"ok": False, "detail": exc.detail}, status_code=exc.status_code)


def run_server(app: FastAPI, *, host: str, port: int, log_level: str, on_started: Callable[[str], None],
               **uvicorn_config: Any) -> int:
    """Serve ``app`` with uvicorn until it stops or Ctrl-C; ``on_started(url)`` once it
    listens. Exit status 0, or 1 when it never started (the port was taken, say)."""
    import uvicorn

    server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level=log_level, **uvicorn_config))
    url = f"http://{'127.0.0.1' if host in ('127.0.0.1', '0.0.0.0') else host}:{port}"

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
