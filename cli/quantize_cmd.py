"""`dsdrive-edge quantize`: export the model in stages, quantize, report, write a bundle.

Exit codes: 0 written and verified; 2 a usage error (bad preset / precision / weights / --out
/ --workdir / a number out of range), refused before any work;
1 quantize could not make the bundle (export, accuracy over --max-waypoint-error, write).
training.quantize_job does the work.
"""
from __future__ import annotations

import argparse
import sys
import time

DESCRIPTION = ("Export the DSDrive model in four stages (encoder, backbone, plan_heads, "
               "reason), quantize each to its precision, measure accuracy against the fp32 "
               "PyTorch reference and write a verified bundle. With no arguments: the "
               "default bundle (smol, default precision mix) where `run` looks for it.")
PRECISION_HELP = ("a mix (fp32 | int8 | int4 | default) and/or STAGE=PRECISION items, "
                  "comma-separated, e.g. 'int8', 'default,backbone=int4', "
                  "'encoder=int8,reason=fp32' (default: default)")


def add_quantize_parser(subparsers) -> argparse.ArgumentParser:
    from cli.args import add_preset
    from edge.targets import TARGETS, host_target
    from quantize.precision import INT4_METHODS
    from training.quantize_job import QuantizeRequest as Q
    p = subparsers.add_parser("quantize", help="export + quantize the model into a bundle",
                              description=DESCRIPTION)
    add_preset(p, Q.preset)
    p.add_argument("--weights", action="append", default=[], metavar="PART=SOURCE",
                   help="weight source per part (repeatable): backbone=smollm2|FILE.gguf|HF_DIR, "
                        "vision=FILE, lmdrive=FILE, reasoning=FILE (default: the preset's)")
    p.add_argument("--precision", default=Q.precision, metavar="SPEC", help=PRECISION_HELP)
    p.add_argument("--target", default=host_target(), choices=list(TARGETS),
                   help="the device class the bundle is for: x86-cpu (OpenVINO for the stages "
                        "where it measures faster on this host, onnxruntime for the rest) or "
                        "orin (onnxruntime, TensorRT / CUDA) (default: this host's, "
                        f"{host_target()})")
    p.add_argument("--backend", metavar="STAGE=BACKEND", default=None,
                   help="fix stages' backends instead of timing them, comma-separated, e.g. "
                        "'encoder=onnxruntime,backbone=openvino'")
    p.add_argument("--out", metavar="DIR", help=f"bundle directory (default: the default bundle "
                                                f"for {Q.preset}, bundles/<preset>-<mix> "
                                                f"otherwise)")
    p.add_argument("--workdir", metavar="DIR",
                   help="keep every stage's outputs here (fp32/, fused/ and quantized/ graphs, "
                        "report.json) so a failing stage can be opened (default: a temporary "
                        "directory, removed)")
    p.add_argument("--max-waypoint-error", type=float, metavar="METRES",
                   help="fail (and write nothing) when the waypoint error p99 exceeds this")
    p.add_argument("--eval-frames", type=int, default=Q.eval_frames, metavar="N",
                   help=f"evaluation frames per instruction (default: {Q.eval_frames})")
    p.add_argument("--eval-instructions", type=int, default=Q.eval_instructions, metavar="N",
                   help=f"evaluation instructions (default: {Q.eval_instructions})")
    p.add_argument("--calib-frames", type=int, default=Q.calib_frames, metavar="N",
                   help=f"static int8 calibration frames (default: {Q.calib_frames})")
    p.add_argument("--reason-tokens", type=int, default=Q.reason_tokens, metavar="N",
                   help=f"greedy reasoning tokens the report compares per instruction, "
                        f"1..128, at most the preset's answer budget used (default: "
                        f"{Q.reason_tokens})")
    p.add_argument("--int4-method", choices=INT4_METHODS, default=Q.int4_method,
                   help="int4 for backbone weights off the checkpoint's 4-bit grid: 'rtn' "
                        "(round to nearest) or 'gptq' (calibrated on drives and text; "
                        f"minutes longer) (default: {Q.int4_method})")
    p.add_argument("--heads", choices=("trained", "seeded"), default=Q.heads,
                   help="with no --weights: 'trained' gives the preset's default trained "
                        "heads (trained once per $DSDRIVE_EDGE_HOME with `dsdrive-edge train`'s "
                        "recipe for it, then reused; presets without a recipe stay seeded), "
                        "'seeded' leaves the heads at their seeded init (default: trained)")
    p.add_argument("--reuse", action="store_true",
                   help="when --out already holds a bundle of ours built from the same "
                        "options, weights and code (its manifest's build key), keep it and "
                        "stop (a `make demo` re-run)")
    p.add_argument("--quiet", action="store_true", help="print the summary only")
    return p


def quantize_main(args) -> int:
    from edge.weights.checkpoint import CheckpointError
    from quantize.pipeline import BackendChoiceError, QuantizeError
    from quantize.report import format_reports
    from quantize.summary import summary_table
    from runtime.progress import Progress
    from training.features import TrainingDataError
    from training.quantize_job import QuantizeRequest, RequestError, quantize_job
    from training.train import TrainError
    req = QuantizeRequest(
        preset=args.preset, weights=tuple(args.weights), precision=args.precision,
        target=args.target, backend=args.backend, out=args.out, workdir=args.workdir,
        max_waypoint_error=args.max_waypoint_error, eval_frames=args.eval_frames,
        eval_instructions=args.eval_instructions, calib_frames=args.calib_frames,
        reason_tokens=args.reason_tokens, int4_method=args.int4_method, heads=args.heads, reuse=args.reuse)
    t0 = time.perf_counter()
    try:
        job = quantize_job(req, Progress(sys.stdout, args.quiet, every_s=10.0,
                                         prog="dsdrive-edge quantize"))
    except RequestError as e:
        print(f"dsdrive-edge quantize: {e}", file=sys.stderr)
        return 2
    except (QuantizeError, CheckpointError, TrainError, TrainingDataError) as e:
        print(f"\ndsdrive-edge quantize: {e}", file=sys.stderr)
        return 2 if isinstance(e, BackendChoiceError) else 1
    if job.kept:
        print(f"bundle: {job.out} is up to date (same options, weights and code); kept")
        return 0
    print(f"\n{summary_table(job.build)}\n")
    print(format_reports({f"--precision {args.precision}": job.build.report}))
    print(f"\nbundle: {job.out}  ({time.perf_counter() - t0:.0f} s; "
          f"`dsdrive-edge inspect {job.out}` shows the manifest)")
    return 0
