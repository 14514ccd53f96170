"""`dsdrive-edge` command line: a thin layer over importable functions.

Each command's module is imported only when that command runs, so `run` and `profile`
never pull in torch. Library code raises; only this layer turns errors into exit codes.
"""
from __future__ import annotations

import importlib
import os
import sys

# command -> (module, parser builder, entry point); entry points return an exit code.
COMMANDS = {
    "quantize": ("cli.quantize_cmd", "add_quantize_parser", "quantize_main"),
    "run": ("cli.run_cmd", "add_run_parser", "run_main"),
    "profile": ("cli.profile_cmd", "add_profile_parser", "profile_main"),
    "inspect": ("cli.inspect_cmd", "add_inspect_parser", "inspect_main"),
    "train": ("cli.train_cmd", "add_train_parser", "train_main"),
    "serve": ("cli.serve_cmd", "add_serve_parser", "serve_main"),
}
SUMMARY = {
    "quantize": "export the model in stages and quantize them into a verified bundle",
    "run": "run the real-time planning + reasoning loop on a bundle",
    "profile": "measure a bundle against a target profile; exit 1 when a target is missed",
    "inspect": "parameter counts of a preset, or the manifest of a bundle",
    "train": "train the perception stage or the heads on drives with ground truth",
    "serve": "serve a bundle over gRPC as an alpasim egodriver policy (simulators)",
}


def _usage() -> str:
    lines = ["usage: dsdrive-edge COMMAND [options]", "", "commands:"]
    lines += [f"  {c:<9} {SUMMARY[c]}" for c in COMMANDS]
    lines += ["", "`dsdrive-edge COMMAND --help` for a command's options."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    cmd = argv[0]
    if cmd not in COMMANDS:
        print(f"dsdrive-edge: unknown command {cmd!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    mod_name, add_parser, entry = COMMANDS[cmd]
    if cmd in ON_DEVICE:
        # The loop does no BLAS work of its own; OpenBLAS (numpy's, and scipy's that numba
        # loads) would start a thread a core. One: fewer idle threads and less address
        # space; no speed effect was measurable (docs/results.md, session 8).
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    mod = importlib.import_module(mod_name)
    from cli.args import OneLineParser
    parser = OneLineParser(prog="dsdrive-edge")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    getattr(mod, add_parser)(sub)
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:          # argparse: --help -> 0, usage error -> 2
        return int(e.code or 0)
    if cmd in LONG_JOBS:
        _signals_interrupt()
    try:
        return int(getattr(mod, entry)(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


ON_DEVICE = ("run", "profile", "serve")
LONG_JOBS = ("quantize", "train")      # run and profile handle their own signals


def _signals_interrupt() -> None:
    """SIGTERM and SIGHUP end a long job as Ctrl-C does: an exception, so every temporary
    (an export in TMPDIR, a .part file) is removed on the way out (exit 130)."""
    import signal

    def stop(signum, frame):
        raise KeyboardInterrupt(signal.Signals(signum).name)
    for name in ("SIGTERM", "SIGHUP"):
        if hasattr(signal, name):
            signal.signal(getattr(signal, name), stop)


if __name__ == "__main__":
    sys.exit(main())
