"""The FastAPI app: REST API, SSE progress, MJPEG stream, the web pages (webui/).

``create_app(config)`` builds it; the console's services start in the lifespan (jobs, robot,
viser 3D view on its own port). Auth: a bearer token on every endpoint that changes anything
or touches a robot; reads are open on loopback, and need the token too when the console is
bound beyond loopback. ``?token=`` is accepted where a browser cannot set headers (SSE, images).
"""
from __future__ import annotations

import asyncio
import gc
import contextlib
import json
import secrets
import time
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, Query, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import (
    FileResponse,
    JSONResponse,
    RedirectResponse,
    Response,
    StreamingResponse,
)
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field

from pipeline.errors import DemoFormatError, HRT1Error, InputError

from .config import ConsoleConfig
from .console import Console
from .executions import LOOK_FRAMES
from .jobs import JobError
from .library import LibraryError, check_name
from .robot_service import RobotOffline
from .schemas import (
    ApprovalRequest,
    CaptureBegin,
    ExecutionRequest,
    JobRequest,
    VoiceRequest,
    errors,
)
from .store import JOB_FINAL

WEBUI = Path(__file__).resolve().parents[1] / "webui"


class AuthError(Exception):
    pass


class TrajectoryRequest(BaseModel):
    """Body of optimize-trajectory (all optional)."""

    model_config = ConfigDict(extra="forbid")
    closed_loop: bool = Field(True, description="look again from the new base pose and plan Stage II from the "
                                                "re-aligned poses (default); false: the first look's reference "
                                                "moved by odometry (the paper's open loop)")
    frames: int = Field(LOOK_FRAMES, ge=1, le=30, description="live frames of the second look (N)")
    flag_below: float | None = Field(None, ge=0.0, le=1.0,
                                     description="flag threshold of the second look's poses; default: the "
                                                 "alignment's own calibrated threshold")
    params: dict[str, Any] = Field(default_factory=dict, description="Stage II parameters, e.g. {'method': 'hrt1'}")


class _BodyLimitAndNosniff:
    """Pure ASGI middleware (starlette's ``@app.middleware("http")`` wraps every request in extra
    tasks and streams: a third of the time of a small read under load): refuse a body over the
    console's limit by its Content-Length before reading it (413), and mark every response
    ``X-Content-Type-Options: nosniff``."""

    def __init__(self, app, max_bytes: int, max_mb: float):
        self.app, self.max_bytes, self.max_mb = app, int(max_bytes), float(max_mb)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for k, v in scope["headers"]:
            if k == b"content-length" and v.isdigit() and int(v) > self.max_bytes:
                resp = JSONResponse({"detail": f"the request body is {int(v) / 2**20:.1f} MiB, over the "
                                               f"console's limit of {self.max_mb:.0f} MiB"}, status_code=413)
                return await resp(scope, receive, send)

        async def send_nosniff(msg):
            if msg["type"] == "http.response.start":
                headers = list(msg.get("headers", ()))
                if not any(k.lower() == b"x-content-type-options" for k, _ in headers):
                    headers.append((b"x-content-type-options", b"nosniff"))
                msg = {**msg, "headers": headers}
            await send(msg)

        return await self.app(scope, receive, send_nosniff)


def create_app(config: ConsoleConfig, console: Console | None = None) -> FastAPI:
    console = console or Console(config)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        await asyncio.to_thread(console.start)
        # the imports (torch, pinocchio, viser) leave millions of long-lived objects: frozen, a
        # full collection no longer walks them (it stalled every request ~0.1 s under load)
        gc.collect()
        gc.freeze()
        try:
            yield
        finally:
            await asyncio.to_thread(console.stop)

    app = FastAPI(title="HRT1 operator console", version="0.1.0", lifespan=lifespan,
                  description="Demos, jobs, executions, robot and HoloLens capture of the HRT1 console. "
                              "Send `Authorization: Bearer <token>` (the token is in DATA/token).")
    app.state.console = console
    if config.cors_origins:
        from fastapi.middleware.cors import CORSMiddleware

        app.add_middleware(CORSMiddleware, allow_origins=list(config.cors_origins), allow_methods=["*"],
                           allow_headers=["*"])

    # ------------------------------------------------------------------ errors

    def problem(status: int, detail: str) -> JSONResponse:
        return JSONResponse({"detail": detail}, status_code=status,
                            headers={"WWW-Authenticate": "Bearer"} if status == 401 else None)

    @app.exception_handler(AuthError)
    async def _auth(_req, exc):
        return problem(401, str(exc))

    @app.exception_handler(HRT1Error)
    async def _hrt1(_req, exc):
        status = getattr(exc, "status", None)
        if status is None:
            status = 503 if isinstance(exc, RobotOffline) else 422 if isinstance(exc, (InputError, DemoFormatError)) \
                else 409
        if isinstance(exc, RobotOffline):
            status = 503
        return problem(status, str(exc))

    @app.exception_handler(JobError)
    async def _job(_req, exc):
        return problem(exc.status, str(exc))

    @app.exception_handler(RequestValidationError)
    async def _validation(_req, exc):
        parts = []
        for e in exc.errors():
            loc = ".".join(str(x) for x in e.get("loc", ()) if x != "body")
            parts.append(f"{loc or 'body'}: {e.get('msg')}")
        return problem(422, "invalid request: " + "; ".join(parts))

    app.add_middleware(_BodyLimitAndNosniff, max_bytes=config.max_upload_bytes, max_mb=config.max_upload_mb)

    # ------------------------------------------------------------------ auth

    def _token_of(request: Request) -> str | None:
        h = request.headers.get("authorization", "")
        if h.lower().startswith("bearer "):
            return h[7:].strip()
        return request.query_params.get("token")

    # async: a sync dependency costs every request a hop to the thread pool
    async def write_access(request: Request) -> None:
        tok = _token_of(request)
        if not tok:
            raise AuthError("this endpoint changes something or touches the robot: send "
                            "'Authorization: Bearer <token>' (the token is in the console's data dir, file 'token')")
        if not secrets.compare_digest(tok, console.token):
            raise AuthError("wrong token (see the console's data dir, file 'token')")

    async def read_access(request: Request) -> None:
        if config.auth_everywhere:
            await write_access(request)

    R = Depends(read_access)
    W = Depends(write_access)

    async def run(fn, *args, **kw):
        return await asyncio.to_thread(fn, *args, **kw)

    # ------------------------------------------------------------------ pages

    @app.get("/", include_in_schema=False)
    async def index():
        return FileResponse(WEBUI / "index.html", headers={"Cache-Control": "no-cache"})

    app.mount("/static", StaticFiles(directory=str(WEBUI)), name="static")

    # ------------------------------------------------------------------ health

    @app.get("/api/health", tags=["console"], dependencies=[R], responses=errors(401))
    async def health(request: Request):
        host = request.url.hostname or "127.0.0.1"
        port = console.viser_port
        return {"ok": True, "version": app.version, "viser_port": port,
                "viser_url": f"http://{host}:{port}/" if port else None,
                "auth_everywhere": config.auth_everywhere, "robot": console.robot.status()["text"],
                "robot_connected": console.robot.connected, "workers": config.workers,
                "remote_workers": sorted(console.jobs.remote_workers)}

    # ------------------------------------------------------------------ demos

    @app.get("/api/demos", tags=["demos"], dependencies=[R], responses=errors(401))
    async def list_demos(relooks: bool = Query(False, description="also list the folders of executions' "
                                                                   "second looks (role 'relook')")):
        demos = console.library.list()  # cached summaries + a few stat() calls: on the loop
        return demos if relooks else [d for d in demos if d.get("role") != "relook"]

    @app.get("/api/demos/{name}", tags=["demos"], dependencies=[R], responses=errors(401, 404, 422))
    async def demo_detail(name: str):
        def read():
            d = console.library.detail(name)
            d["jobs"] = console.store.list_jobs(name, None, 50)
            return d

        return read()  # cached until the demo changes; SQLite read (indexed, WAL): on the loop

    @app.get("/api/demos/{name}/frames/{index}/{kind}.jpg", tags=["demos"], dependencies=[R],
             responses={**errors(401, 404, 422), 200: {"content": {"image/jpeg": {}}}},
             response_class=Response)
    async def frame_image(name: str, index: int, kind: str):
        data = console.library.cached_image(name, index, kind)  # on the loop; rendering in a thread
        if data is None:
            data = await run(console.library.image, name, index, kind)
        return Response(data, media_type="image/jpeg", headers={"Cache-Control": "max-age=5"})

    @app.post("/api/demos/import", tags=["demos"], dependencies=[W], status_code=201,
              responses=errors(401, 409, 413, 415, 422))
    async def import_demo(request: Request, name: str | None = Query(None, description="name of the new demo"),
                          overwrite: bool = False,
                          rgb_topic: str | None = Query(None, description="bag: colour topic (default the Fetch's "
                                                                           "/head_camera/rgb/image_raw)"),
                          depth_topic: str | None = Query(None, description="bag: depth topic (default "
                                                                             "/head_camera/depth_registered/image_raw)"),
                          fps: float | None = Query(None, gt=0, description="bag: demo frame rate [Hz] (default 10)"),
                          max_frames: int | None = Query(None, ge=1, description="bag: at most this many frames"),
                          task: str | None = Query(None, description="bag: the demo's task text")):
        """A zipped demo folder (``application/zip`` body or multipart field ``file``) or a ROS bag
        (``.bag`` / ``.mcap`` / ``.db3`` file name, imported by an ``import_bag`` job: the answer
        names the job; its record says why a bag could not be read)."""
        if name is not None:
            check_name(name)
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        filename = ""
        if ctype == "multipart/form-data":
            form = await request.form()
            f = form.get("file")
            if f is None or not hasattr(f, "read"):
                raise LibraryError("multipart upload needs a field 'file'", 422)
            filename = Path(f.filename or "").name
            body = await f.read()
            name = name or form.get("name") or None
        elif ctype in ("application/zip", "application/x-zip-compressed", "application/octet-stream"):
            body = b""
            async for chunk in request.stream():
                body += chunk
                if len(body) > config.max_upload_bytes:
                    return problem(413, f"the upload is over the console's limit of {config.max_upload_mb:.0f} MiB")
            filename = request.headers.get("x-filename", "")
        else:
            return problem(415, f"content type {ctype or '(none)'!r} not accepted: send application/zip or "
                                "multipart/form-data with a field 'file'")
        if len(body) > config.max_upload_bytes:
            return problem(413, f"the upload is over the console's limit of {config.max_upload_mb:.0f} MiB")
        if not body:
            raise LibraryError("the upload is empty", 422)
        if filename.lower().endswith((".bag", ".mcap", ".db3")):
            base = check_name(name or Path(filename).stem)
            if (console.library.demos_dir / base).exists():
                raise LibraryError(f"demo {base!r} already exists (choose another name)", 409)
            up = config.data / "uploads"
            up.mkdir(parents=True, exist_ok=True)
            path = up / f"{base}-{int(time.time())}{Path(filename).suffix.lower()}"
            path.write_bytes(body)
            params = {k: v for k, v in (("rgb_topic", rgb_topic), ("depth_topic", depth_topic), ("fps", fps),
                                        ("max_frames", max_frames), ("task", task)) if v is not None}
            job = await run(console.jobs.submit, "import_bag", {"bag": str(path), "name": base}, params)
            return {"name": base, "job": job}
        return await run(console.library.import_zip, body, name, config.max_upload_bytes, overwrite)

    @app.delete("/api/demos/{name}", tags=["demos"], dependencies=[W], responses=errors(401, 404, 409, 422))
    async def delete_demo(name: str, confirm: str | None = Query(None, description="repeat the demo's name")):
        """Moves the demo to the trash (restorable until purged); asks for ``?confirm=<name>``."""
        return await run(console.library.delete, name, confirm)

    @app.get("/api/trash", tags=["demos"], dependencies=[R], responses=errors(401))
    async def trash():
        return await run(console.library.trash)

    @app.post("/api/trash/{tid}/restore", tags=["demos"], dependencies=[W], responses=errors(401, 404, 409, 422))
    async def restore(tid: str, name: str | None = None):
        return await run(console.library.restore, tid, name)

    @app.delete("/api/trash/{tid}", tags=["demos"], dependencies=[W], responses=errors(401, 404, 409, 422))
    async def purge(tid: str, confirm: str | None = None):
        return await run(console.library.purge, tid, confirm)

    # ------------------------------------------------------------------ jobs

    @app.get("/api/job-kinds", tags=["jobs"], dependencies=[R], responses=errors(401))
    async def job_kinds():
        return await run(console.jobs.kinds)

    @app.get("/api/jobs", tags=["jobs"], dependencies=[R], responses=errors(401))
    async def list_jobs(demo: str | None = None, status: str | None = None, limit: int = Query(100, ge=1, le=1000)):
        return console.store.list_jobs(demo, status, limit)  # indexed SQLite read: on the loop

    @app.post("/api/jobs", tags=["jobs"], dependencies=[W], status_code=202, responses=errors(401, 404, 422))
    async def submit_job(req: JobRequest):
        for key in ("demo", "live"):
            if key in req.inputs:
                check_name(str(req.inputs[key]))
        if req.kind in ("plan_base", "plan_joints", "import_bag"):
            raise JobError(f"jobs of kind {req.kind!r} are started by their execution or import endpoint", 422)
        return await run(console.jobs.submit, req.kind, req.inputs, req.params, None, req.force)

    def _job(job_id: str) -> dict:
        job = console.store.get_job(job_id)
        if job is None:
            raise JobError(f"job {job_id!r} not found", 404)
        return job

    @app.get("/api/jobs/{job_id}", tags=["jobs"], dependencies=[R], responses=errors(401, 404))
    async def get_job(job_id: str):
        def read():
            job = _job(job_id)
            job["log_tail"] = console.store.job_log_tail(job_id, 30)
            return job

        return read()  # two indexed SQLite reads: on the loop, no thread hop

    @app.get("/api/jobs/{job_id}/log", tags=["jobs"], dependencies=[R], responses=errors(401, 404))
    async def job_log(job_id: str, since: int = 0):
        await run(_job, job_id)
        return await run(console.store.job_log, job_id, since)

    @app.post("/api/jobs/{job_id}/cancel", tags=["jobs"], dependencies=[W], responses=errors(401, 404))
    async def cancel_job(job_id: str):
        return await run(console.jobs.cancel, job_id)

    @app.post("/api/jobs/{job_id}/rerun", tags=["jobs"], dependencies=[W], status_code=202,
              responses=errors(401, 404))
    async def rerun_job(job_id: str):
        return await run(console.jobs.rerun, job_id)

    async def sse(accept, first: list[dict] | None = None, until=None, max_seconds: float | None = None):
        q = console.hub.subscribe(accept)
        t_end = time.monotonic() + max_seconds if max_seconds else None
        try:
            for ev in first or []:
                yield f"data: {json.dumps(ev, default=str)}\n\n"
                if until is not None and until(ev):
                    return
            while True:
                if t_end is not None and time.monotonic() > t_end:
                    return
                try:
                    ev = await asyncio.wait_for(q.get(), timeout=10.0)
                except asyncio.TimeoutError:
                    yield ": keep-alive\n\n"
                    continue
                yield f"data: {json.dumps(ev, default=str)}\n\n"
                if until is not None and until(ev):
                    return
        finally:
            console.hub.unsubscribe(q)

    @app.get("/api/jobs/{job_id}/events", tags=["jobs"], dependencies=[R], responses=errors(401, 404),
             response_class=StreamingResponse)
    async def job_events(job_id: str):
        """Server-sent events of one job (progress, log lines, status) until it is final."""
        job = await run(_job, job_id)
        first = [{"type": "job", "id": job_id, "status": job["status"], "progress": job["progress"],
                  "message": job["message"], "error": job["error"]}]
        gen = sse(lambda ev: ev.get("id") == job_id, first,
                  until=lambda ev: ev.get("type") == "job" and ev.get("status") in JOB_FINAL)
        return StreamingResponse(gen, media_type="text/event-stream", headers={"Cache-Control": "no-cache"})

    @app.get("/api/events", tags=["console"], dependencies=[R], responses=errors(401),
             response_class=StreamingResponse)
    async def all_events(max_seconds: float | None = Query(None, gt=0)):
        """Server-sent events of everything: jobs, executions, robot, capture."""
        return StreamingResponse(sse(lambda ev: ev.get("type") != "job_log", max_seconds=max_seconds),
                                 media_type="text/event-stream", headers={"Cache-Control": "no-cache"})

    # ------------------------------------------------------------------ executions

    @app.get("/api/executions", tags=["executions"], dependencies=[R], responses=errors(401))
    async def list_executions():
        return await run(console.executions.list)

    @app.post("/api/executions", tags=["executions"], dependencies=[W], status_code=201,
              responses=errors(401, 404, 409, 422))
    async def create_execution(req: ExecutionRequest):
        check_name(req.demo)
        check_name(req.live)
        return await run(console.executions.create, req.demo, req.live, req.align_source)

    @app.get("/api/executions/{ex_id}", tags=["executions"], dependencies=[R], responses=errors(401, 404))
    async def get_execution(ex_id: str):
        return await run(console.executions.get, ex_id)

    @app.post("/api/executions/{ex_id}/objects/{obj}/approve", tags=["executions"], dependencies=[W],
              responses=errors(401, 404, 409, 422))
    async def approve(ex_id: str, obj: str, req: ApprovalRequest,
                      look: str = Query("first", pattern="^(first|second)$",
                                        description="'first': the pose of the execution's live frames; "
                                                    "'second': the second look's after the base move")):
        """The operator's pose check. A second-look pose that the alignment flags stops the
        execution until it is approved here with ``?look=second``."""
        return await run(console.executions.approve, ex_id, obj, req.approved, req.note, look)

    @app.post("/api/executions/{ex_id}/optimize-base", tags=["executions"], dependencies=[W], status_code=202,
              responses=errors(401, 404, 409))
    async def optimize_base(ex_id: str):
        return await run(console.executions.optimize_base, ex_id)

    @app.post("/api/executions/{ex_id}/move-base", tags=["executions"], dependencies=[W], status_code=202,
              responses=errors(401, 404, 409, 503))
    async def move_base(ex_id: str):
        return await run(console.executions.move_base, ex_id)

    @app.post("/api/executions/{ex_id}/optimize-trajectory", tags=["executions"], dependencies=[W],
              status_code=202, responses=errors(401, 404, 409, 422, 503))
    async def optimize_trajectory(ex_id: str, req: TrajectoryRequest | None = None):
        """Stage II. By default closed loop: the robot looks again from the new base pose (head
        pointed at the objects, ``frames`` new frames, segmentation and alignment jobs) and the
        trajectory is planned from the re-aligned poses; a flagged new pose waits for the
        operator (``objects/{obj}/approve?look=second``). ``closed_loop: false`` plans from the
        first look moved by odometry."""
        req = req or TrajectoryRequest()
        return await run(console.executions.optimize_trajectory, ex_id, req.params, req.closed_loop, req.frames,
                         req.flag_below)

    @app.post("/api/executions/{ex_id}/execute", tags=["executions"], dependencies=[W], status_code=202,
              responses={**errors(401, 404, 409, 503), 200: {"description": "already running or done: unchanged"}})
    async def execute(ex_id: str):
        """Send the approved, checked plan to the robot. Idempotent: a second call returns the
        run already started (HTTP 200) and sends nothing."""
        doc, started = await run(console.executions.execute, ex_id)
        return JSONResponse(doc, status_code=202 if started else 200)

    @app.post("/api/executions/{ex_id}/view", tags=["executions"], dependencies=[R], responses=errors(401, 404))
    async def view_execution(ex_id: str):
        """Show this execution in the 3D view."""
        await run(console.executions.get, ex_id)
        if console.view is not None:
            console.view.show(ex_id)
        return {"viewing": ex_id, "viser_port": console.viser_port}

    # ------------------------------------------------------------------ robot

    @app.get("/api/robot", tags=["robot"], dependencies=[R], responses=errors(401))
    async def robot_status():
        return console.robot.status()  # in memory, under short locks: no thread hop

    @app.post("/api/robot/estop", tags=["robot"], dependencies=[W], responses=errors(401, 503))
    async def estop():
        return await run(console.robot.estop)

    @app.post("/api/robot/clear-estop", tags=["robot"], dependencies=[W], responses=errors(401, 503))
    async def clear_estop():
        return await run(console.robot.clear_estop)

    @app.get("/api/stream.mjpg", tags=["capture"], dependencies=[R], responses={**errors(401, 503),
             200: {"content": {"multipart/x-mixed-replace": {}}}}, response_class=StreamingResponse)
    async def mjpeg(frames: int | None = Query(None, ge=1, description="stop after this many frames"),
                    fps: float = Query(10.0, gt=0, le=30)):
        """The robot's head camera as MJPEG (for the headset)."""
        if not console.robot.connected:
            raise RobotOffline("robot offline: no camera stream")

        async def gen():
            sent, last = 0, None
            while frames is None or sent < frames:
                f = await run(console.robot.jpeg_frame)
                if f is not None and f[1] != last:
                    last = f[1]
                    yield (b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: " + str(len(f[0])).encode()
                           + b"\r\n\r\n" + f[0] + b"\r\n")
                    sent += 1
                await asyncio.sleep(1.0 / fps)

        return StreamingResponse(gen(), media_type="multipart/x-mixed-replace; boundary=frame")

    # ------------------------------------------------------------------ capture (HoloLens)

    @app.get("/api/capture", tags=["capture"], dependencies=[R], responses=errors(401))
    async def capture_status():
        return console.capture.status()

    @app.post("/api/capture/stream", tags=["capture"], dependencies=[W], responses=errors(401, 503))
    async def capture_stream():
        return await run(console.capture.stream)

    @app.post("/api/capture/begin", tags=["capture"], dependencies=[W], responses=errors(401, 409, 422, 503))
    async def capture_begin(req: CaptureBegin | None = None):
        req = req or CaptureBegin()
        return await run(console.capture.begin, req.name, req.task, req.fps, req.max_frames)

    @app.post("/api/capture/stop", tags=["capture"], dependencies=[W], responses=errors(401))
    async def capture_stop():
        return await run(console.capture.stop)

    @app.post("/api/voice", tags=["capture"], dependencies=[W], responses=errors(401, 422, 503))
    async def voice(req: VoiceRequest):
        """The HoloLens's spoken command: "stream", "begin capture" or "stop capture"."""
        text = " ".join(req.text.lower().replace(".", " ").split())
        table = {"stream": console.capture.stream, "begin capture": console.capture.begin,
                 "start capture": console.capture.begin, "stop capture": console.capture.stop}
        fn = table.get(text)
        if fn is None:
            raise LibraryError(f"voice command {req.text!r} not understood: say 'stream', 'begin capture' or "
                               "'stop capture'", 422)
        return {"command": text, "capture": await run(fn)}

    @app.get("/docs-redirect", include_in_schema=False)
    async def _docs():
        return RedirectResponse("/docs")

    return app
