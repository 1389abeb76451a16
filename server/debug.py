"""GET /debug: a plain HTML page of the robots this server answered recently, and their views.

No JavaScript, no external assets: the page refreshes itself with a meta tag. It sits behind
--token like the API; a browser cannot send an Authorization header from the address bar, so
`/debug?token=T` sets an HttpOnly, SameSite=Strict cookie scoped to /debug (an HMAC of the
token, not the token) and redirects to the bare address (the token leaves the address bar and
the history). Views
(`/debug/robots/<id>/view.png`) are drawn on demand from the robot's last frame, which the
server keeps only with --debug-views.
"""

from __future__ import annotations

import html
import time
from typing import TYPE_CHECKING
from urllib.parse import quote

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, RedirectResponse, Response

from .authorization import header_token
from .robot_log import LastRequest, RobotLog
from .service import InferenceService

if TYPE_CHECKING:
    from ..model.inference import Pipeline
    from ..protocol.wire import ModelMetadata

COOKIE = "rise_debug_token"
WINDOW_S = 300.0  # robots seen in the last 5 minutes
VIEW_DPI = 60
STAGES = ("queue_wait", "decode", "preprocess", "encoder", "transformer", "diffusion", "encode")


def debug_router(service: InferenceService, robots: RobotLog) -> APIRouter:
    router = APIRouter(include_in_schema=False)

    def refused(request: Request) -> Response | None:
        # a page opened in a browser has no bearer header: the link's token, then the cookie it set
        token = header_token(request.headers.get("authorization")) or request.query_params.get("token")
        cookie = request.cookies.get(COOKIE)
        if service.authorized(token) or (token is None and cookie is not None and service.debug_pass_matches(cookie)):
            return None
        reason = "missing" if token is None and cookie is None else "wrong"
        return HTMLResponse(
            f"<!doctype html><title>rise-serve: {reason} token</title><p>{reason} access token: open "
            "<code>/debug?token=&lt;the server's --token&gt;</code> once; a cookie keeps it for this page.</p>",
            status_code=401,
        )

    @router.get("/debug")
    async def page(request: Request) -> Response:
        if (denied := refused(request)) is not None:
            return denied
        if "token" in request.query_params:  # move the token from the address into a cookie
            response: Response = RedirectResponse("/debug", status_code=303)
            # not the token itself: a cookie that leaks opens this page, not the API
            response.set_cookie(COOKIE, service.debug_pass() or "", httponly=True, samesite="strict", path="/debug")
            return response
        return HTMLResponse(render_page(service, robots.recent(WINDOW_S), robots.keep_views))

    @router.get("/debug/robots/{robot_id:path}/view.png")
    async def view(robot_id: str, request: Request) -> Response:
        if (denied := refused(request)) is not None:
            return denied
        last = robots.get(robot_id)
        if last is None or last.frame is None or last.actions is None:
            why = "start rise-serve with --debug-views" if not robots.keep_views else "no frame kept for this robot"
            return Response(f"no view for robot {robot_id!r}: {why}\n", status_code=404, media_type="text/plain")
        if service.engine is None:
            return Response("the model is still loading\n", status_code=503, media_type="text/plain")
        png = await run_in_threadpool(draw, last, service.engine.pipeline)  # seconds of CPU: off the event loop
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    return router


def draw(last: LastRequest, pipeline: Pipeline) -> bytes:
    from ..export.view_render import render_png
    from ..export.view_scene import build_scene

    assert last.frame is not None and last.actions is not None
    processing = pipeline.processing
    frame = last.frame
    cloud = pipeline.prepare(frame)  # the same preprocessing the request had
    tokens = last.diagnostics.tokens if last.diagnostics else None
    age = time.time() - last.seen_at
    scene = build_scene(
        frame,
        cloud,
        last.actions,
        tokens,
        processing,
        pipeline.config,
        title=f"robot {last.robot_id}, request {last.request_id} ({age:.0f} s ago)",
        diagnostics=last.diagnostics,
    )
    return render_png(scene, dpi=VIEW_DPI)


def render_page(service: InferenceService, recent: list[LastRequest], keep_views: bool) -> str:
    meta, engine = service.metadata, service.engine
    rows = "\n".join(_row(last, keep_views) for last in recent) or (
        f'<tr><td colspan="{8 + len(STAGES)}">no robot in the last {WINDOW_S / 60:.0f} minutes</td></tr>'
    )
    stage_heads = "".join(f"<th>{s}</th>" for s in STAGES)
    views_note = (
        "Views are drawn on demand from each robot's last frame"
        if keep_views
        else "Start rise-serve with --debug-views to see each robot's latest view"
    )
    e = html.escape
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><meta http-equiv="refresh" content="5">
<title>rise-serve debug: {e(meta.model_name if meta else "starting")}</title>
<style>
body {{ font-family: sans-serif; margin: 1.5em; color: #222; }}
table {{ border-collapse: collapse; font-size: 14px; }}
th, td {{ border: 1px solid #ccc; padding: 4px 8px; text-align: right; }}
th {{ background: #f0f0f0; }} td.name, td.warn {{ text-align: left; }} td.name, td.seen {{ white-space: nowrap; }}
td.warn {{ color: #b00000; max-width: 32em; }} .ok {{ color: #2a7a2a; }}
</style></head><body>
<h1>rise-serve: {e(meta.model_name if meta else "loading the model")}</h1>
<p>{_model_line(meta)}; queue {engine.pending if engine else 0};
robots seen in the last {WINDOW_S / 60:.0f} minutes, most recent first;
times in ms on the server (receipt to reply; batch stages are the whole batch's). {views_note}.
This page refreshes every 5 s.</p>
<table id="robots"><thead><tr><th>robot</th><th>transport</th><th>seen</th><th>requests</th>
<th>server ms</th>{stage_heads}<th>batch</th><th>tokens</th><th>points in workspace</th><th>warnings</th>
<th>view</th></tr></thead>
<tbody>
{rows}
</tbody></table>
</body></html>
"""


def _model_line(meta: ModelMetadata | None) -> str:
    if meta is None:
        return "the model is loading"
    untrained = " (untrained demo model)" if meta.untrained else ""
    return f"model <code>{html.escape(meta.model_id[:16])}</code>{untrained}"


def _row(last: LastRequest, keep_views: bool) -> str:
    e = html.escape
    t, d = last.timings, last.diagnostics
    stages = "".join(f"<td>{getattr(t, s):.1f}</td>" for s in STAGES)
    warnings = (
        "<br>".join(f"<b>{e(w.code)}</b>: {e(w.message)}" for w in d.warnings)
        if d and d.warnings
        else '<span class="ok">none</span>'
    )
    workspace = f"{100 * d.workspace_fraction:.1f} %" if d else "-"
    link = (
        f'<a href="/debug/robots/{e(quote(last.robot_id))}/view.png">view.png</a>'
        if keep_views and last.frame is not None
        else "-"
    )
    return (
        f'<tr class="robot" data-robot="{e(last.robot_id)}"><td class="name">{e(last.robot_id)}</td>'
        f"<td>{e(last.transport)}</td><td class='seen'>{time.time() - last.seen_at:.0f} s ago</td>"
        f"<td>{last.requests}</td>"
        f"<td>{last.server_ms:.0f}</td>{stages}<td>{t.batch_size}</td><td>{d.tokens if d else '-'}</td>"
        f'<td>{workspace}</td><td class="warn">{warnings}</td><td>{link}</td></tr>'
    )
