"""What `run` and `profile` share before the loop: the profile, the verified bundle, its
stage sessions, the golden check, the tokenizer and the source (one SetupError line when
any of them cannot be used). No torch."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


class SetupError(ValueError):
    """Profile, bundle, tokenizer or source that cannot be used (one line)."""


@dataclass(frozen=True)
class DeviceRequest:
    """What `run` and `profile` both take (cli.args.add_device)."""
    profile: str                      # a shipped name, a .toml path, or auto
    bundle: str | None = None         # None: the default bundle
    source: str = "synthetic"         # synthetic | synthetic:SEED | replay:DIR
    reasoning: bool = True            # False: plan only


@dataclass
class Prepared:
    profile: object
    bundle_dir: Path
    bundle: object
    stages: object
    golden_errors: dict
    tokenizer: object
    source: object
    profile_why: str | None = None      # --profile auto: which profile and why


def prepare(profile_name: str, bundle_arg: str | None, source_spec: str,
            open_source) -> Prepared:
    """Load the profile, verify the bundle, open its sessions, run the golden check,
    open the source: everything `run`, `profile` and `serve` need before the loop.
    SetupError. open_source(spec, tick_hz) -> a frame source, ValueError when it cannot
    (world.source.open_source: the world is not the car's, so the caller brings it)."""
    from edge.paths import default_bundle_dir
    bundle_dir = Path(bundle_arg) if bundle_arg else default_bundle_dir()
    problem = address_space_problem(bundle_dir)
    if problem:
        raise SetupError(problem)
    from edge.tokenizer import Tokenizer, TokenizerError
    from runtime.bundle import BundleError, load_bundle
    from runtime.profiles import AUTO, ProfileError, auto_profile, load_profile
    from runtime.stages import BundleStages, golden_check
    try:
        profile, why = (auto_profile() if profile_name == AUTO
                        else (load_profile(profile_name), None))
    except ProfileError as e:
        raise SetupError(str(e)) from None
    if not bundle_arg and not bundle_dir.exists():
        raise SetupError(f"no bundle at {bundle_dir}; build the default one with "
                         f"`dsdrive-edge quantize`")
    try:
        bundle = load_bundle(bundle_dir)
        # the tokenizer before the sessions: its Rust library aborts the process (SIGABRT,
        # no Python error) when an allocation fails, as it did at 800 MB of ulimit -v
        tokenizer = Tokenizer.from_file(bundle.tokenizer_path)
        _check_tokenizer(tokenizer, bundle, TokenizerError)
        stages = BundleStages(bundle, profile)
        errors = golden_check(bundle, stages)
        source = open_source(source_spec, profile.loop.tick_hz)
        _check_headroom()
    except (BundleError, TokenizerError, ValueError, OSError) as e:
        raise SetupError(_with_memory(str(e), bundle_dir)) from None
    except MemoryError:
        raise SetupError(memory_line(bundle_dir)) from None
    except RuntimeError as e:           # onnxruntime / OpenVINO allocation failures
        if "alloc" not in str(e).lower() and "memory" not in str(e).lower():
            raise
        raise SetupError(memory_line(bundle_dir)) from None
    return Prepared(profile, bundle_dir, bundle, stages, errors, tokenizer, source, why)


# Address space (ulimit -v) the runtime needs, MB: its libraries (numba's LLVM, onnxruntime,
# OpenVINO, BLAS), thread stacks and arenas, plus a multiple of the bundle's files. Measured
# with `run --ticks 2` under ulimit -v: the 38 MB tiny bundle runs at 1.2 GB, the 312 MB
# smol one at 2.4 GB. Below that the libraries fail while they load, and several do it in
# ways no Python code can catch: glibc's "cannot allocate memory for thread-local data:
# ABORT", LLVM's "out of memory" abort, OpenBLAS spinning forever on a failed buffer, the
# Rust tokenizer's abort. So a limit under the need is refused before any of them load.
BASE_NEED_MB = 1100
NEED_PER_FILE_MB = 4.5


def bundle_files_mb(bundle_dir: Path) -> float | None:
    try:
        return sum(f.stat().st_size for f in bundle_dir.iterdir() if f.is_file()) / 2**20
    except OSError:
        return None


def need_mb(files_mb: float) -> float:
    """Address space (MB) the runtime needs for a bundle of `files_mb` MB of files."""
    return BASE_NEED_MB + NEED_PER_FILE_MB * files_mb


def address_space_problem(bundle_dir: Path) -> str | None:
    """The memory line when this process's address-space limit is under what the bundle
    needs (BASE_NEED_MB + NEED_PER_FILE_MB per MB of its files); None otherwise, or when the
    bundle cannot be sized (loading it will say why)."""
    import resource
    soft = resource.getrlimit(resource.RLIMIT_AS)[0]
    files = bundle_files_mb(bundle_dir)
    if soft == resource.RLIM_INFINITY or files is None or soft / 2**20 >= need_mb(files):
        return None
    return memory_line(bundle_dir)


HEADROOM_MB = 64     # address space the loop must still have once everything is open


def _check_headroom() -> None:
    """MemoryError unless HEADROOM_MB more of address space can be mapped: with the sessions
    open and their arenas grown by the golden run, a tick's allocations (the tokenizer's, the
    frame's) must not meet the limit mid-drive, where the Rust tokenizer aborts."""
    import mmap
    try:
        mmap.mmap(-1, HEADROOM_MB * 2**20).close()
    except OSError:
        raise MemoryError from None


def _with_memory(msg: str, bundle_dir: Path) -> str:
    """`msg`, and the memory line where a backend failed for memory: onnxruntime says
    MemoryError or bad_alloc; under an address-space limit (ulimit -v) OpenVINO often says
    only 'Exception'. A bundle that is not there or not whole stays its own one line."""
    import resource
    limited = resource.getrlimit(resource.RLIMIT_AS)[0] != resource.RLIM_INFINITY
    low = msg.lower()
    for_memory = any(w in low for w in ("memoryerror", "bad_alloc", "alloc", "out of memory"))
    backend = any(w in low for w in ("onnxruntime", "openvino", "exception"))
    if not (for_memory or (limited and backend)):
        return msg
    return f"{msg}; {memory_line(bundle_dir)}"


def memory_line(bundle_dir: Path) -> str:
    """One line: the memory the bundle needs, against this process's address-space limit."""
    import resource
    files = bundle_files_mb(bundle_dir)
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    limit = "unlimited" if soft == resource.RLIM_INFINITY else f"{soft / 2**20:.0f} MB"
    if files is None:
        return (f"not enough memory to open the bundle {bundle_dir} (its files' size is "
                f"unknown); this process may use {limit} (ulimit -v)")
    return (f"not enough memory to open the bundle {bundle_dir}: its files are {files:.0f} MB "
            f"and the runtime needs about {need_mb(files):.0f} MB of address space for them "
            f"(the libraries, threads and arenas reserve more than the files); this process "
            f"may use {limit} (ulimit -v)")


def _check_tokenizer(tok, bundle, error) -> None:
    """Refuse, before any tick, a tokenizer the loop could not use: no BOS or EOS (the
    reasoning answer starts and stops with them) or ids the token table has no row for."""
    rows = bundle.config.backbone.vocab_size
    specials = (tok.bos_id, tok.eos_id)            # TokenizerError when one is unknown
    if tok.vocab_size > rows or max(specials) >= rows:
        raise error(f"{bundle.tokenizer_path}: tokenizer has {tok.vocab_size} ids, more than "
                    f"the token table's {rows} rows")


def host_note(profile) -> str | None:
    """The plain statement `run` and `profile` make when this host is not the device."""
    from runtime.profiles import host_matches
    if host_matches(profile):
        return None
    return (f"note: this host is not a {profile.device.name}; running with the {profile.name} "
            f"profile's budget, threads and tick rate on the providers available here. Every "
            f"time below is this host's, not the device's.")


def describe(p: Prepared) -> str:
    """'bundle DIR (preset; precisions; target; on OpenVINO: ...); golden check ok (...)'."""
    about = [p.bundle.config.name, ", ".join(sorted({s.precision for s in p.bundle.stages.values()}))]
    if p.bundle.target:
        about.append(f"target {p.bundle.target}")
    on_ov = [f"{n} ({p.stages.openvino_precision.get(n, 'f32')})"
             for n, b in p.stages.backends.items() if b == "openvino"]
    if on_ov:
        about.append(f"on OpenVINO: {', '.join(on_ov)}")
    return (f"bundle {p.bundle_dir} ({'; '.join(about)}); golden check ok "
            f"(max err {max(p.golden_errors.values()):.2g})")
