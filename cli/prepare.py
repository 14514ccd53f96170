"""What `run` and `profile` share before the loop: the profile, the verified bundle, its
stage sessions, the golden check, the tokenizer and the source (one SetupError line when
any of them cannot be used). No torch."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


class SetupError(ValueError):
    """Profile, bundle, tokenizer or source that cannot be used (one line)."""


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


def prepare(profile_name: str, bundle_arg: str | None, source_spec: str) -> Prepared:
    """Load the profile, verify the bundle, open its sessions, run the golden check,
    open the source: everything `run` and `profile` need before the loop. SetupError."""
    from edge.paths import default_bundle_dir
    from world.source import SourceError, open_source
    from edge.tokenizer import Tokenizer, TokenizerError
    from runtime.bundle import BundleError, load_bundle
    from runtime.profiles import AUTO, ProfileError, auto_profile, load_profile
    from runtime.stages import BundleStages, golden_check
    why = None
    try:
        if profile_name == AUTO:
            profile, why = auto_profile()
        else:
            profile = load_profile(profile_name)
    except ProfileError as e:
        raise SetupError(str(e)) from None
    bundle_dir = Path(bundle_arg) if bundle_arg else default_bundle_dir()
    if not bundle_arg and not bundle_dir.exists():
        raise SetupError(f"no bundle at {bundle_dir}; build the default one with "
                         f"`dsdrive-edge quantize`")
    try:
        bundle = load_bundle(bundle_dir)
        stages = BundleStages(bundle, profile)
        errors = golden_check(bundle, stages)
        tokenizer = Tokenizer.from_file(bundle.tokenizer_path)
        _check_tokenizer(tokenizer, bundle, TokenizerError)
        source = open_source(source_spec, profile.loop.tick_hz)
    except (BundleError, TokenizerError, SourceError, ValueError, OSError) as e:
        raise SetupError(_with_memory(str(e), bundle_dir)) from None
    except MemoryError:
        raise SetupError(memory_line(bundle_dir)) from None
    except RuntimeError as e:           # onnxruntime / OpenVINO allocation failures
        if "alloc" not in str(e).lower() and "memory" not in str(e).lower():
            raise
        raise SetupError(memory_line(bundle_dir)) from None
    return Prepared(profile, bundle_dir, bundle, stages, errors, tokenizer, source, why)


def _with_memory(msg: str, bundle_dir: Path) -> str:
    """`msg`, and the memory line where a backend failed under an address-space limit
    (ulimit -v): onnxruntime says MemoryError or bad_alloc, OpenVINO often only 'Exception'."""
    import resource
    limited = resource.getrlimit(resource.RLIMIT_AS)[0] != resource.RLIM_INFINITY
    if not limited and not any(w in msg for w in ("MemoryError", "bad_alloc")):
        return msg
    return f"{msg}; {memory_line(bundle_dir)}"


def memory_line(bundle_dir: Path) -> str:
    """One line: the memory the bundle needs, against this process's address-space limit."""
    import resource
    need = sum(f.stat().st_size for f in bundle_dir.iterdir() if f.is_file()) / 2**20
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    limit = "unlimited" if soft == resource.RLIM_INFINITY else f"{soft / 2**20:.0f} MB"
    # the runtimes' libraries, thread stacks and arenas reserve address space well past the
    # files: the 312 MB smol bundle fails at 1.6 GB (ulimit -v) and runs at 2.4 GB, the
    # 38 MB tiny one fails at 0.9 GB and runs at 1.2 GB
    return (f"not enough memory to open the bundle {bundle_dir}: its files are {need:.0f} MB "
            f"and the runtime needs more address space than that (the tiny bundle runs at "
            f"1.2 GB, the default smol one at 2.4 GB); this process may use {limit} (ulimit -v)")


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
