"""``viik serve``: the port bound first, the model loaded in the background, drained on SIGTERM."""

from __future__ import annotations

import sys
from pathlib import Path


def _listen_or_exit(host: str, port: int):
    """A listening socket on host:port, bound before anything slow happens, or one error line."""
    import socket

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise SystemExit(f"error: cannot listen on {host}:{port}: {exc.strerror or exc} "
                         "(another server there? choose --port)") from None
    # Accepted connections inherit it (Linux): a response's headers and body go out at once
    # instead of the body waiting ~40 ms on Nagle and the client's delayed ACK.
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.listen(2048)
    sock.set_inheritable(True)
    return sock


def cmd_serve(args) -> int:
    import logging

    import uvicorn

    from viik.inference import ModelCardError, load_model_card
    from viik.service import create_app
    from viik.service.draining import DrainingServer
    from viik.service.settings import SettingsError, load_settings, unknown_variables

    flags = {"model_dir": Path(args.model) if args.model else None, "threads": args.threads,
             "check_processes": args.check_processes, "api_key": args.api_key, "allowed_hosts": args.allowed_hosts,
             "max_in_flight": args.max_in_flight, "rig": Path(args.rig) if args.rig else None}
    try:
        settings = load_settings(**{k: v for k, v in flags.items() if v is not None})
    except SettingsError as exc:
        raise SystemExit(f"error: {exc}") from None
    for name in unknown_variables():
        print(f"warning: {name} names no setting and is ignored (misspelt?)", file=sys.stderr)
    try:   # the card and the robot in a moment, so a wrong --model fails here, not in the background
        card = load_model_card(settings.model_dir)
        card.robot_description(settings.model_dir)
    except ModelCardError as exc:
        raise SystemExit(f"error: {exc}") from None
    level = getattr(logging, args.log_level.upper())
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("viik").setLevel(level)
    # The port is bound before the model loads: /v1/readyz answers 503 until it is ready.
    sock = _listen_or_exit(args.host, args.port)
    shown = f"[{args.host}]" if ":" in args.host else args.host
    print(f"viik {_version()}: listening on http://{shown}:{sock.getsockname()[1]} (model {card.model_id} loading; "
          f"ready when GET /v1/readyz is 200){'; bearer key required' if settings.api_key else ''}",
          file=sys.stderr, flush=True)
    app = create_app(settings)
    # Bounded connections, idle keep-alive, header size and a drain on SIGTERM (README, Settings).
    # h11 named, not left to uvicorn's choice: httptools, where installed, would be picked instead
    # and has no header-size cap (a request with 200 KB of headers was served).
    config = uvicorn.Config(app, log_level=args.log_level if args.log_level != "info" else "warning", access_log=False,
                            http="h11",
                            limit_concurrency=settings.max_connections,
                            timeout_keep_alive=max(1, round(settings.keep_alive_s)),
                            timeout_graceful_shutdown=max(1, round(settings.shutdown_timeout_s)),
                            h11_max_incomplete_event_size=64 * 1024)
    server = DrainingServer(config, app.state, settings.drain_s)
    app.state.stop_server = lambda: setattr(server, "should_exit", True)
    server.run(sockets=[sock])
    if app.state.load_error:
        print(f"error: the model did not load: {app.state.load_error}", file=sys.stderr)
        return 1
    return 0


def _version() -> str:
    from viik import __version__ as version

    return version
