"""The HTTP side of ``vfmpc serve``: the page, its static files and the JSON API
(docs/SERVE.md), as a Starlette app.

Nothing here waits for the planner on the event loop: scenes are rendered on their own thread
(a ``SceneCatalog`` owns a camera, whose GL context is bound to one thread), episodes run on
the runner's worker thread, and model loading and picture encoding go to Starlette's thread
pool. Every error a request can cause is answered as JSON ``{"error": "<field>: <why>"}``;
every JSON answer writes a non-finite float (a tracker that lost its pixel) as ``null``.
"""
from __future__ import annotations

import asyncio
import json
import math
from http import HTTPStatus
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any, Callable, Iterable

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from vfmpc.eval.methods import METHODS
from vfmpc.eval.tasks import TaskSuite
from vfmpc.viz import encode_png
from vfmpc.serve.episodes import (
    MAX_STEPS,
    PLAN_BUDGET,
    SCHEDULE_LIMITS,
    Episode,
    EpisodeRunner,
    QueueFull,
    check_controller,
    frame_image,
    gif_bytes,
    parse_request,
    predicted_image,
)
from vfmpc.serve.errors import BadInput, shown
from vfmpc.serve.guard import CrossSiteGuard
from vfmpc.serve.scenes import DEFAULT_STEPS, MAX_POINTS, SceneCatalog

__all__ = ["create_app"]

STATIC = Path(__file__).with_name("static")
MAX_BODY = 1_000_000  # bytes of a POST body (a task dict is a few kB)


class _ModelUnavailable(RuntimeError):
    """The checkpoint could not be loaded (HTTP 503)."""


def _finite(value: Any) -> Any:
    """``value`` with every NaN or infinite float replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    return value


class _JSON(JSONResponse):
    """Starlette's JSON response, which refuses NaN (a 500), with non-finite floats as null."""

    def render(self, content: Any) -> bytes:
        return super().render(_finite(content))


def _error(status: int, message: str) -> JSONResponse:
    return _JSON({"error": message}, status_code=status)


def _not_json_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


def _load_problem(exc: Exception, checkpoint: str) -> str:
    """One line for a checkpoint that does not load: torch's own errors run to many lines
    of advice about ``weights_only``; the exception's type says enough here."""
    text = str(exc).strip()
    first = text.splitlines()[0] if text else type(exc).__name__
    head, sep, rest = first.partition(": ")
    if sep and Path(head).name == Path(checkpoint).name:  # the loader names the file too
        first = rest
    cause = exc.__cause__
    if cause is not None and f"({type(cause).__name__}: " in first:
        first = first.partition(f"({type(cause).__name__}: ")[0] + f"({type(cause).__name__})"
    return first if len(first) <= 200 else first[:199] + "…"


def _query_int(request: Request, name: str, default: int, low: int, high: int) -> int:
    raw = request.query_params.get(name)
    if raw is None:
        return default
    try:
        value = int(raw)
    except ValueError:
        value = low - 1
    if not low <= value <= high:
        raise BadInput(f"{name}: expected an integer in [{low}, {high}], got {shown(raw)}")
    return value


def create_app(
    suite: TaskSuite,
    load_predictor: Callable[[], Any],
    checkpoint: str = "default",
    queue_size: int = 4,
    keep: int = 20,
    start_worker: bool = True,
    host: str = "127.0.0.1",
    allowed_hosts: Iterable[str] = (),
) -> Starlette:
    """The app for the scenes of ``suite``; ``load_predictor()`` gives the video model of
    ``visual_mpc`` (called once, when the first such episode is asked for). The episode worker
    starts with the app's lifespan (``start_worker=False``: episodes only queue, for tests of
    the queue). ``host`` is the address the server listens on and ``allowed_hosts`` further
    names it answers to (``Host`` header, see ``vfmpc.serve.guard``)."""
    catalog = SceneCatalog(suite)
    runner = EpisodeRunner(suite.image_size, load_predictor, queue_size=queue_size, keep=keep)
    scene_thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vfmpc-scenes")

    async def on_scene_thread(fn: Callable[..., Any], *args: Any) -> Any:
        return await asyncio.get_running_loop().run_in_executor(scene_thread, fn, *args)

    def episode_or_404(request: Request) -> Episode:
        episode_id = request.path_params["episode_id"]
        episode = runner.get(episode_id)
        if episode is None:
            raise HTTPException(404, f"id: no episode {shown(episode_id)}")
        return episode

    async def index(request: Request) -> Response:
        return FileResponse(STATIC / "index.html")

    async def favicon(request: Request) -> Response:
        # Browsers ask for /favicon.ico on pages without an icon link (a JSON download).
        return FileResponse(STATIC / "favicon.svg", media_type="image/svg+xml")

    async def config(request: Request) -> Response:
        from vfmpc.sim import FAMILIES

        return _JSON({
            "suite": suite.name,
            "image_size": suite.image_size,
            "checkpoint": checkpoint,
            "methods": list(METHODS),
            "families": list(FAMILIES),
            "max_points": MAX_POINTS,
            "max_steps": MAX_STEPS,
            "default_steps": DEFAULT_STEPS,
            "schedule_limits": SCHEDULE_LIMITS,
            "plan_budget": PLAN_BUDGET,
            "queue_size": queue_size,
        })

    async def scenes(request: Request) -> Response:
        return _JSON(await on_scene_thread(catalog.listing))

    async def scene_image(request: Request) -> Response:
        name = request.path_params["name"]
        try:
            image = await on_scene_thread(catalog.image, name)
        except BadInput as exc:
            raise HTTPException(404, str(exc)) from None
        return Response(encode_png(image), media_type="image/png")

    async def create_episode(request: Request) -> Response:
        raw = await request.body()
        if len(raw) > MAX_BODY:
            raise BadInput(f"body: larger than {MAX_BODY} bytes")
        try:
            body = json.loads(raw, parse_constant=_not_json_constant)
        except (ValueError, RecursionError) as exc:  # RecursionError: nested too deep
            raise BadInput(f"body: not valid JSON ({type(exc).__name__}: {exc})") from None
        req = parse_request(body, suite.image_size)
        task = await on_scene_thread(catalog.episode_task, req.scene, req.pixels, req.goals, req.steps)
        predictor = None
        if req.spec.kind == "visual_mpc":
            try:
                predictor = await run_in_threadpool(runner.predictor)
            except Exception as exc:
                raise _ModelUnavailable(f"checkpoint: cannot load '{checkpoint}': {_load_problem(exc, checkpoint)}") from exc
        await run_in_threadpool(check_controller, req.spec, task, predictor)
        episode = runner.submit(task, req.spec, req.seed)
        return _JSON({"id": episode.id}, status_code=201, headers={"Location": f"/api/episodes/{episode.id}"})

    async def list_episodes(request: Request) -> Response:
        return _JSON([
            {"id": e.id, "status": e.status, "scene": e.task.name, "method": e.spec.label}
            for e in runner.episodes()
        ])

    async def episode_state(request: Request) -> Response:
        episode = episode_or_404(request)
        state = episode.state()
        state["queue_position"] = runner.position(episode)
        return _JSON(state)

    def frame_index(request: Request, episode: Episode, kind: str) -> int:
        t = request.path_params["t"]
        seen = episode.frames_seen()
        if not 0 <= t < seen:
            have = f"frames 0..{seen - 1}" if seen else "no frames yet"
            raise HTTPException(404, f"t: no {kind} {t} (episode {episode.id} has {have})")
        return t

    async def frame(request: Request) -> Response:
        episode = episode_or_404(request)
        scale = _query_int(request, "scale", 8, 1, 16)
        t = frame_index(request, episode, "frame")
        return Response(await run_in_threadpool(lambda: encode_png(frame_image(episode, t, scale))), media_type="image/png")

    async def predicted(request: Request) -> Response:
        episode = episode_or_404(request)
        panel = _query_int(request, "panel", 192, 32, 512)
        t = frame_index(request, episode, "frame")
        image = await run_in_threadpool(predicted_image, episode, t, panel)
        if image is None:
            raise HTTPException(404, f"t: {episode.spec.label} predicted no frames at step {t}")
        return Response(await run_in_threadpool(encode_png, image), media_type="image/png")

    async def stop(request: Request) -> Response:
        episode = episode_or_404(request)
        runner.stop(episode.id)
        return _JSON({"id": episode.id, "status": episode.status})

    async def download_json(request: Request) -> Response:
        episode = episode_or_404(request)
        return _JSON(
            episode.to_json(), headers={"Content-Disposition": f'attachment; filename="episode-{episode.id}.json"'}
        )

    async def download_gif(request: Request) -> Response:
        episode = episode_or_404(request)
        if episode.frames_seen() == 0:
            raise HTTPException(404, f"id: episode {episode.id} has no frames yet")
        data = await run_in_threadpool(gif_bytes, episode)
        return Response(
            data, media_type="image/gif",
            headers={"Content-Disposition": f'attachment; filename="episode-{episode.id}.gif"'},
        )

    async def bad_input(request: Request, exc: Exception) -> Response:
        return _error(400, str(exc))

    async def queue_full(request: Request, exc: Exception) -> Response:
        return _error(429, str(exc))

    async def model_unavailable(request: Request, exc: Exception) -> Response:
        return _error(503, str(exc))

    async def http_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, HTTPException)
        detail = str(exc.detail)
        if detail == HTTPStatus(exc.status_code).phrase:  # raised by the router, not by a route
            where = f"{request.method} {request.url.path}"
            detail = f"method: {where} is not allowed" if exc.status_code == 405 else f"path: nothing at {where}"
        return _error(exc.status_code, detail)

    async def server_error(request: Request, exc: Exception) -> Response:
        return _error(500, f"server: {type(exc).__name__}: {exc}")

    @asynccontextmanager
    async def lifespan(app: Starlette):
        if start_worker:
            runner.start()
        try:
            yield
        finally:
            await run_in_threadpool(runner.shutdown)
            await on_scene_thread(catalog.close)
            scene_thread.shutdown(wait=True)

    episode = "/api/episodes/{episode_id:str}"
    routes = [
        Route("/", index),
        Route("/favicon.ico", favicon),
        Route("/api/config", config),
        Route("/api/scenes", scenes),
        Route("/api/scenes/{name:str}/image.png", scene_image),
        Route("/api/episodes", create_episode, methods=["POST"]),
        Route("/api/episodes", list_episodes, methods=["GET"]),
        Route(episode, episode_state),
        Route(episode + "/frames/{t:int}.png", frame),
        Route(episode + "/predicted/{t:int}.png", predicted),
        Route(episode + "/stop", stop, methods=["POST"]),
        Route(episode + "/episode.json", download_json),
        Route(episode + "/episode.gif", download_gif),
        Mount("/static", StaticFiles(directory=STATIC), name="static"),
    ]
    app = Starlette(
        routes=routes,
        lifespan=lifespan,
        middleware=[Middleware(CrossSiteGuard, bound_host=host, allowed_hosts=tuple(allowed_hosts))],
        exception_handlers={
            BadInput: bad_input,
            QueueFull: queue_full,
            _ModelUnavailable: model_unavailable,
            HTTPException: http_error,
            Exception: server_error,
        },
    )
    app.state.runner = runner
    app.state.catalog = catalog
    return app
