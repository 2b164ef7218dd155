"""The two ways ``ghcli control`` talks to a greenhouse: standard streams and HTTP.

Protocol 1 over stdio: a first line ``{"hello": ...}``, then one JSON answer per request line; logs go to
stderr only; end of input ends the run (exit 0) after the log is flushed.

Protocol 1 over HTTP (FastAPI on uvicorn: a maintained ASGI stack whose request parsing, limits and
keep-alive are well tested, with the same JSON bodies): ``POST /v1/step``, ``GET /v1/plan``,
``GET /v1/health``; the grower's page at ``GET /``, which polls ``GET /v1/live`` (with a token, both take it
as ``?token=`` too, since a browser sends no header).  It binds to 127.0.0.1 by default; any other address
needs a token file, and then every request without ``Authorization: Bearer <token>`` gets 401 and changes
nothing.  Bodies over 64 kB get 413.  No endpoint reads or writes a path a request names.
"""

# no ``from __future__ import annotations`` here: FastAPI reads the endpoints' annotations as objects
import hmac
import json
import sys
import threading
from typing import IO, Any

from ghcli.control.protocol import MAX_REQUEST_BYTES, hello


def serve_stdio(runtime: Any, stdin: "IO[str] | None" = None, stdout: "IO[str] | None" = None,
                facts: "dict[str, Any] | None" = None) -> int:
    """Answer every request line of ``stdin`` on ``stdout``; 0 at the end of input."""
    from ghcli import __version__

    stdin = sys.stdin if stdin is None else stdin
    stdout = sys.stdout if stdout is None else stdout
    quiet_gc()
    write = stdout.write

    def stop(_signum: int, _frame: Any) -> None:  # a service manager's stop: write the log, then exit
        raise KeyboardInterrupt

    import signal

    signal.signal(signal.SIGTERM, stop)
    write(json.dumps(hello(__version__, **(facts or {}))) + "\n")
    stdout.flush()
    try:
        for line in stdin:
            if not line.strip():
                continue
            write(json.dumps(runtime.step(line)) + "\n")
            stdout.flush()
            runtime.after()  # the log, once the answer is out
    finally:
        runtime.close()
    return 0


def quiet_gc() -> None:
    """Move everything loaded at start (solvers, libraries, modules) out of the collector's view, so that a
    full collection during a step walks only what the steps made (milliseconds otherwise)."""
    import gc

    gc.collect()
    gc.freeze()


def read_token(path: str) -> str:
    from ghcli.errors import GhcliError

    try:
        token = open(path, encoding="utf-8").read().strip()
    except OSError as exc:
        raise GhcliError(f"--token-file {path}: cannot read it ({exc.strerror})") from None
    if len(token) < 16:
        raise GhcliError(f"--token-file {path}: the token must have at least 16 characters")
    return token


def make_app(runtime: Any, token: str | None) -> Any:
    """The FastAPI application serving ``runtime`` (one step at a time)."""
    from fastapi import FastAPI, Request
    from fastapi.responses import JSONResponse
    from starlette.background import BackgroundTask

    app = FastAPI(title="ghcli control", version="1", docs_url=None, redoc_url=None, openapi_url=None)
    lock = threading.Lock()

    def authorised(request: Request, page: bool = False) -> bool:
        if token is None:
            return True
        given = request.headers.get("authorization", "")
        if page and not given:  # a browser opening the page: ?token=... (its script passes it on)
            given = f"Bearer {request.query_params.get('token', '')}"
        return hmac.compare_digest(given.encode(), f"Bearer {token}".encode())

    def denied() -> JSONResponse:
        return JSONResponse({"error": "missing or wrong bearer token"}, status_code=401,
                            headers={"WWW-Authenticate": "Bearer"})

    @app.post("/v1/step")
    async def step(request: Request) -> JSONResponse:
        if not authorised(request):
            return denied()
        length = request.headers.get("content-length")
        if length is not None and (not length.isdigit() or int(length) > MAX_REQUEST_BYTES):
            return JSONResponse({"error": f"request body over {MAX_REQUEST_BYTES} bytes"}, status_code=413)
        body = b""
        async for chunk in request.stream():
            body += chunk
            if len(body) > MAX_REQUEST_BYTES:
                return JSONResponse({"error": f"request body over {MAX_REQUEST_BYTES} bytes"}, status_code=413)
        with lock:
            out = runtime.step(body)
        return JSONResponse(out, background=BackgroundTask(after))

    def after() -> None:  # the log, once the answer is sent
        with lock:
            runtime.after()

    @app.get("/v1/plan")
    def plan(request: Request) -> JSONResponse:
        if not authorised(request):
            return denied()
        with lock:
            return JSONResponse(runtime.plan_json())

    @app.get("/")
    def page(request: Request) -> Any:
        from fastapi.responses import HTMLResponse

        from ghcli.control.page import render

        if not authorised(request, page=True):
            return denied()
        with lock:
            view = runtime.page_view()
        return HTMLResponse(render(view, live=True), headers={"Cache-Control": "no-store"})

    @app.get("/v1/live")
    def live(request: Request) -> Any:
        from fastapi.responses import Response

        from ghcli.control.page import live_json

        if not authorised(request, page=True):
            return denied()
        with lock:
            view = runtime.page_view()
        return Response(live_json(view), media_type="application/json", headers={"Cache-Control": "no-store"})

    @app.get("/v1/health")
    def health(request: Request) -> JSONResponse:
        if not authorised(request):
            return denied()
        return JSONResponse(runtime.health())

    return app


def serve_http(runtime: Any, host: str, port: int, token: str | None, ready: Any = None) -> int:
    """Serve until SIGINT/SIGTERM; the log is flushed on the way out."""
    import uvicorn

    from ghcli import __version__

    config = uvicorn.Config(make_app(runtime, token), host=host, port=port, log_level="warning", access_log=False,
                            lifespan="off", timeout_graceful_shutdown=2)
    server = uvicorn.Server(config)
    quiet_gc()
    sys.stderr.write(json.dumps(hello(__version__, http=f"http://{host}:{port}")) + "\n")
    sys.stderr.flush()
    try:
        server.run()
    finally:
        runtime.close()
    return 0
