"""``vfmpc serve``: the point-and-click page on a local web server (uvicorn).

It listens on 127.0.0.1 (this machine only) unless ``--host`` says otherwise, and prints the
page's address once it listens; ``--port 0`` takes a free port (the printed address has it).
It answers only requests that name it in ``Host`` (``--allow-host`` adds names; see
``vfmpc.serve.guard``).
"""
from __future__ import annotations

import argparse
import socket
import sys
from pathlib import Path

from vfmpc.errors import one_line
from vfmpc.eval.model_options import add_model_arguments, check_model_arguments
from vfmpc.eval.tasks import BUILTIN_SUITES, load_tasks

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1: this machine only)")
    parser.add_argument("--port", type=int, default=8765, help="port (0: a free one)")
    parser.add_argument("--checkpoint", default="default", help="model checkpoint path, or 'default'")
    add_model_arguments(parser)
    parser.add_argument("--tasks", default="default", help=f"the scenes offered: a task file or a suite ({', '.join(BUILTIN_SUITES)})")
    parser.add_argument("--queue", type=int, default=4, help="episodes that may wait for the model (beyond: HTTP 429)")
    parser.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                        help="another name this server answers to in the Host header (repeatable; "
                             "default: the --host, localhost and loopback addresses)")
    parser.add_argument("--open", action="store_true", help="open the page in the default web browser")
    parser.add_argument("--quiet", "--no-progress", action="store_true", help="log only the server's errors")


def _listen(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise ValueError(f"port: cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    sock.listen(128)
    sock.set_inheritable(True)
    return sock


def run(args: argparse.Namespace) -> int:
    try:
        suite = load_tasks(args.tasks)
        if not 0 <= args.port <= 65535:
            raise ValueError(f"port: expected 0..65535, got {args.port}")
        if args.queue < 1:
            raise ValueError(f"queue: expected >= 1, got {args.queue}")
        if args.checkpoint != "default" and not Path(args.checkpoint).is_file():
            raise ValueError(f"checkpoint: no file {args.checkpoint!r}")
        if args.backend != "auto" or args.device is not None:  # the defaults need no check (nor torch, yet)
            check_model_arguments(args)
        sock = _listen(args.host, args.port)
    except ValueError as exc:
        print(f"vfmpc serve: error: {one_line(exc)}", file=sys.stderr)
        return 2
    import uvicorn

    from vfmpc.serve.app import create_app

    def load() -> object:
        from vfmpc.model import load_predictor

        return load_predictor(args.checkpoint, device=args.device, backend=args.backend)

    app = create_app(suite, load, checkpoint=str(args.checkpoint), queue_size=args.queue, host=args.host,
                     allowed_hosts=args.allow_host)
    host = f"[{args.host}]" if ":" in args.host else args.host
    url = f"http://{host}:{sock.getsockname()[1]}/"
    print(f"vfmpc serve: {url}  (scenes: suite '{suite.name}', checkpoint '{args.checkpoint}'; Ctrl-C stops)", flush=True)
    if args.open:
        import webbrowser

        webbrowser.open(url)
    server = uvicorn.Server(uvicorn.Config(app, log_level="error" if args.quiet else "warning", lifespan="on"))
    try:
        server.run(sockets=[sock])
    finally:
        sock.close()
    return 0
