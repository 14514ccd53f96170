"""`dsdrive-edge serve`: the bundle as a policy of alpasim's egodriver contract over gRPC
(runtime.serve; the optional extra `dsdrive-edge[serve]`). No torch.

Exit codes: 0 after SIGINT / SIGTERM (in-flight requests finish, the summary prints);
2 a usage, profile, bundle or bind error (one line).
"""
from __future__ import annotations

import contextlib
import json
import signal
import sys
import threading

DEFAULT_INSTRUCTION = "Follow the lane."


def add_serve_parser(subparsers):
    from cli.args import add_device, count
    p = subparsers.add_parser("serve", help="serve the bundle over gRPC (alpasim egodriver)")
    add_device(p)
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default: loopback)")
    p.add_argument("--port", type=count(0, 65535), default=50051, help="0: any free port")
    p.add_argument("--instruction", default=DEFAULT_INSTRUCTION,
                   help=f"the instruction every session drives by (default: {DEFAULT_INSTRUCTION!r})")
    p.add_argument("--max-sessions", type=count(1, 64), default=4,
                   help="concurrent sessions at most (also bounded by the memory budget)")
    p.add_argument("--log", metavar="FILE", help="one JSON line per request")
    return p


def _err(msg: str) -> int:
    print(f"dsdrive-edge serve: {msg}", file=sys.stderr)
    return 2


def _say(msg: str) -> None:
    """A status line; a closed stdout (the pipe's reader gone) never fails a request."""
    with contextlib.suppress(OSError, ValueError):
        print(msg, flush=True)


def serve_main(args) -> int:
    from cli.args import open_source
    from runtime.prepare import SetupError, prepare
    from runtime import serve
    if not serve.available():
        return _err(f"serve needs carla-driver-interface ({serve.INSTALL})")
    if args.log:
        from edge.paths import command_inputs, output_problem
        why = output_problem("--log", args.log, command_inputs(args.bundle, args.profile, None))
        if why:
            return _err(why)
    try:
        p = prepare(args.profile, args.bundle, "synthetic:0", open_source)
    except SetupError as e:
        return _err(str(e))
    sessions = min(args.max_sessions, serve.sessions_in_budget(p))
    log_f = open(args.log, "a", encoding="utf-8") if args.log else None
    lock = threading.Lock()
    dropped = [0]

    def log(row):                   # a full disk or a closed file loses lines, never a reply
        with lock:
            try:
                log_f.write(json.dumps(row) + "\n")
                log_f.flush()
            except (OSError, ValueError):
                dropped[0] += 1
    driver = serve.make_driver(p.bundle, p.profile, p.stages, p.tokenizer, args.instruction,
                               sessions, log if log_f else None, _say)
    try:
        server, port = serve.start(driver, args.host, args.port)
    except RuntimeError as e:
        return _err(str(e))
    print(f"serving {p.bundle_dir} on {args.host}:{port} (profile {p.profile.name}, at most "
          f"{sessions} sessions, health: grpc.health.v1)", flush=True)
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    stop.wait()
    server.stop(grace=10.0).wait()            # in-flight requests finish
    print(json.dumps({"sessions": driver.summaries, "log_lines_dropped": dropped[0]}), flush=True)
    if log_f:
        with contextlib.suppress(OSError):
            log_f.close()
    return 0
