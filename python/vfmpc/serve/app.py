"""The HTTP side of ``vfmpc serve``: the page, its static files and the JSON API
(docs/SERVE.md), as a Starlette app.

Nothing here waits for the planner on the event loop: scenes are rendered on their own thread
(a ``SceneCatalog`` owns a camera, whose GL context is bound to one thread), episodes run on
the runner's worker thread, and model loading and picture encoding go to Starlette's thread
pool. Every error a request can cause is answered as JSON ``{"error": "<field>: <why>"}``.
"""
from __future__ import annotations

import asyncio
import json
from http import HTTPStatus
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any, Callable

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException
from starlette.requests import Request
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from vfmpc.eval.methods import METHODS
from vfmpc.eval.tasks import TaskSuite
from vfmpc.serve.episodes import (
    MAX_STEPS,
    Episode,
    EpisodeRunner,
    QueueFull,
    check_controller,
    frame_image,
    gif_bytes,
    parse_request,
    png,
    predicted_image,
)
from vfmpc.serve.scenes import DEFAULT_STEPS, MAX_POINTS, BadInput, SceneCatalog

__all__ = ["create_app"]

STATIC = Path(__file__).with_name("static")
MAX_BODY = 1_000_000  # bytes of a POST body (a task dict is a few kB)


class _ModelUnavailable(RuntimeError):
    """The checkpoint could not be loaded (HTTP 503)."""


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"error": message}, status_code=status)


def _query_int(request: Request, name: str, default: int, low: int, high: int) -> int:
    raw = request.query_params.get(name)
    if raw is None:
        return default
    try:
        value = int(raw)
    except ValueError:
        value = low - 1
    if not low <= value <= high:
        raise BadInput(f"{name}: expected an integer in [{low}, {high}], got {raw!r}")
    return value


def create_app(
    suite: TaskSuite,
    load_predictor: Callable[[], Any],
    checkpoint: str = "default",
    queue_size: int = 4,
    keep: int = 20,
    start_worker: bool = True,
) -> Starlette:
    """The app for the scenes of ``suite``; ``load_predictor()`` gives the video model of
    ``visual_mpc`` (called once, when the first such episode is asked for). The episode worker
    starts with the app's lifespan (``start_worker=False``: episodes only queue, for tests of
    the queue)."""
    catalog = SceneCatalog(suite)
    runner = EpisodeRunner(suite.image_size, load_predictor, queue_size=queue_size, keep=keep)
    scene_thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vfmpc-scenes")

    async def on_scene_thread(fn: Callable[..., Any], *args: Any) -> Any:
        return await asyncio.get_running_loop().run_in_executor(scene_thread, fn, *args)

    def episode_or_404(request: Request) -> Episode:
        episode_id = request.path_params["episode_id"]
        episode = runner.get(episode_id)
        if episode is None:
            raise HTTPException(404, f"id: no episode {episode_id!r}")
        return episode

    async def index(request: Request) -> Response:
        return FileResponse(STATIC / "index.html")

    async def config(request: Request) -> Response:
        from vfmpc.sim import FAMILIES

        return JSONResponse({
            "suite": suite.name,
            "image_size": suite.image_size,
            "checkpoint": checkpoint,
            "methods": list(METHODS),
            "families": list(FAMILIES),
            "max_points": MAX_POINTS,
            "max_steps": MAX_STEPS,
            "default_steps": DEFAULT_STEPS,
            "queue_size": queue_size,
        })

    async def scenes(request: Request) -> Response:
        return JSONResponse(await on_scene_thread(catalog.listing))

    async def scene_image(request: Request) -> Response:
        name = request.path_params["name"]
        try:
            image = await on_scene_thread(catalog.image, name)
        except BadInput as exc:
            raise HTTPException(404, str(exc)) from None
        return Response(png(image), media_type="image/png")

    async def create_episode(request: Request) -> Response:
        raw = await request.body()
        if len(raw) > MAX_BODY:
            raise BadInput(f"body: larger than {MAX_BODY} bytes")
        try:
            body = json.loads(raw)
        except (ValueError, RecursionError) as exc:  # RecursionError: nested too deep
            raise BadInput(f"body: not valid JSON ({type(exc).__name__}: {exc})") from None
        req = parse_request(body, suite.image_size)
        task = await on_scene_thread(catalog.episode_task, req.scene, req.pixels, req.goals, req.steps)
        predictor = None
        if req.spec.kind == "visual_mpc":
            try:
                predictor = await run_in_threadpool(runner.predictor)
            except Exception as exc:
                raise _ModelUnavailable(f"checkpoint: cannot load {checkpoint!r}: {exc}") from exc
        await run_in_threadpool(check_controller, req.spec, task, predictor)
        episode = runner.submit(task, req.spec, req.seed)
        return JSONResponse({"id": episode.id}, status_code=201, headers={"Location": f"/api/episodes/{episode.id}"})

    async def list_episodes(request: Request) -> Response:
        return JSONResponse([
            {"id": e.id, "status": e.status, "scene": e.task.name, "method": e.spec.label}
            for e in runner.episodes()
        ])

    async def episode_state(request: Request) -> Response:
        episode = episode_or_404(request)
        state = episode.state()
        state["queue_position"] = runner.position(episode)
        return JSONResponse(state)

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
        return Response(await run_in_threadpool(lambda: png(frame_image(episode, t, scale))), media_type="image/png")

    async def predicted(request: Request) -> Response:
        episode = episode_or_404(request)
        panel = _query_int(request, "panel", 192, 32, 512)
        t = frame_index(request, episode, "frame")
        image = await run_in_threadpool(predicted_image, episode, t, panel)
        if image is None:
            raise HTTPException(404, f"t: {episode.spec.label} predicted no frames at step {t}")
        return Response(await run_in_threadpool(png, image), media_type="image/png")

    async def stop(request: Request) -> Response:
        episode = episode_or_404(request)
        runner.stop(episode.id)
        return JSONResponse({"id": episode.id, "status": episode.status})

    async def download_json(request: Request) -> Response:
        episode = episode_or_404(request)
        return JSONResponse(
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
