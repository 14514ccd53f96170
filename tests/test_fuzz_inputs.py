"""Fuzz, issue 12: seeded random mutations of a valid manifest and of a valid profile.

Every case must end in exit 0, or exit 2 with exactly one line on stderr: never a
traceback, never exit 1. Most cases go in-process through the functions the CLI calls
(`cli.main.main(["inspect", DIR])`, `runtime.profiles.load_profile`); the first loadable
manifests also run `run --ticks 1` in-process, and a few cases of each kind go through
the real CLI in a subprocess. A failure names its seed: rerun it with FUZZ_SEED=<seed>.
"""
from __future__ import annotations

import copy
import json
import math
import os
import random
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from cli.main import main
from runtime.profiles import ProfileError, load_profile

N_MANIFEST = int(os.environ.get("FUZZ_CASES", 320))       # more: FUZZ_CASES=5000
N_PROFILE = int(os.environ.get("FUZZ_CASES", 320))
N_RUN_IN_PROCESS = 8            # loadable manifests also driven through `run --ticks 1`
N_SUBPROCESS = 3                # per kind, through `python -m cli.main run`
SHIPPED = Path(__file__).resolve().parents[1] / "profiles" / "cpu-2core.toml"

# Replacement values: every JSON type, edges of every range, the examples.
VALUES = [None, True, False, 0, -1, 1, 2, 3, 400, 2**31, 2**63, 10**30, -0.0, 1e-300, 0.5,
          1e308, -1e308, "", "x", "400", "fp32", "../x", "/etc/passwd", [], {}, [1, 2],
          {"a": 1}, [[[[[]]]]], "a" * 1000, [0] * 40]
TEXT_EDITS = ["NaN", "Infinity", "-Infinity", "1e999", "-1e999", "9" * 5000, "[" * 5000,
              '"\\ud800"', "null", "{}"]


def _paths(x, prefix=()):
    """Every (key or index) path in a JSON value, the root excluded."""
    out = []
    items = x.items() if isinstance(x, dict) else enumerate(x) if isinstance(x, list) else ()
    for k, v in items:
        out.append(prefix + (k,))
        out.extend(_paths(v, prefix + (k,)))
    return out


def _parent(doc, path):
    for k in path[:-1]:
        doc = doc[k]
    return doc


def mutate_json(rng: random.Random, doc: dict) -> str:
    """One to three structural edits, or one text edit, of a manifest; returns its text."""
    doc = json.loads(json.dumps(doc))
    if rng.random() < 0.2:
        text = json.dumps(doc)
        numbers = [i for i, c in enumerate(text) if c.isdigit() and text[i - 1] in " :["]
        at = rng.choice(numbers)
        end = at
        while end < len(text) and (text[end].isdigit() or text[end] in ".e-+"):
            end += 1
        edit = rng.choice(TEXT_EDITS + ["CUT"])
        return text[:rng.randrange(len(text))] if edit == "CUT" else text[:at] + edit + text[end:]
    # A quarter of the cases edit only fields a loadable bundle may vary in (so that many
    # get past the load and drive inspect's summary and the loop); the rest edit anything.
    soft = rng.random() < 0.25
    if soft:
        doc["accuracy"] = {"waypoint_error_m": {"all": {"mean": 0.1, "p99": 0.2, "max": 0.3}},
                           "perplexity": {"text_tokens": 9, "fp32": 2.0, "candidate": 2.1,
                                          "ratio": 1.05},
                           "reasoning": {"answers": 2, "tokens": 16, "agreement": 0.9}}
    for _ in range(rng.randint(1, 3)):
        paths = _paths(doc)
        if soft:
            paths = [p for p in paths if p[0] in ("accuracy", "weights", "versions", "created")
                     or p[:2] == ("golden", "tolerance") or "quantization" in p] or paths
        path = rng.choice(paths)
        parent, key = _parent(doc, path), path[-1]
        op = rng.random()
        if op < 0.6:
            parent[key] = copy.deepcopy(rng.choice(VALUES))     # never share a value
        elif op < 0.75 and isinstance(parent, dict):
            del parent[key]
        elif op < 0.85 and isinstance(parent, dict):
            parent[f"unknown_{rng.randrange(100)}"] = copy.deepcopy(rng.choice(VALUES))
        elif isinstance(parent[key], (int, float)) and not isinstance(parent[key], bool):
            parent[key] = rng.choice([0, -parent[key], parent[key] * 1000, parent[key] + 1])
        else:
            other = rng.choice(paths)
            parent[key] = json.loads(json.dumps(_parent(doc, other)[other[-1]]))
    return json.dumps(doc)


def _check(rc: int, err: str, case: str) -> None:
    assert "Traceback" not in err, f"{case}: traceback\n{err}"
    assert rc in (0, 2), f"{case}: exit {rc}\n{err}"
    if rc == 2:
        assert len(err.strip().splitlines()) == 1, f"{case}: not one line\n{err}"


def _seeds(n: int, kind: str) -> list[int]:
    one = os.environ.get("FUZZ_SEED")
    start = {"manifest": 0, "profile": 100_000}[kind]
    return [int(one)] if one else [start + i for i in range(n)]


def _manifest_cases(base: dict, n: int) -> list[tuple[int, str]]:
    return [(seed, mutate_json(random.Random(seed), base)) for seed in _seeds(n, "manifest")]


def test_fuzz_manifest_in_process(bundle, tmp_path, capsys):
    work = tmp_path / "bundle"
    shutil.copytree(bundle, work, symlinks=True)
    base = json.loads((bundle / "manifest.json").read_text())
    outcomes, runs = {0: 0, 2: 0}, 0
    for seed, text in _manifest_cases(base, N_MANIFEST):
        (work / "manifest.json").write_text(text)
        case = f"manifest seed {seed}"
        try:
            rc = main(["inspect", str(work)])
        except BaseException as e:          # noqa: BLE001  (the point: nothing escapes)
            pytest.fail(f"{case}: inspect raised {type(e).__name__}: {e}")
        _check(rc, capsys.readouterr().err, case)
        outcomes[rc] += 1
        if rc == 0 and runs < N_RUN_IN_PROCESS:
            runs += 1
            try:
                rc = main(["run", "--profile", "cpu-2core", "--bundle", str(work), "--ticks", "1",
                           "--quiet"])
            except BaseException as e:      # noqa: BLE001
                pytest.fail(f"{case}: run raised {type(e).__name__}: {e}")
            _check(rc, capsys.readouterr().err, case + " (run)")
    print(f"manifest fuzz: {outcomes}, {runs} run in-process")
    assert outcomes[2] > N_MANIFEST // 2 and outcomes[0] > 0 or os.environ.get("FUZZ_SEED")


# --- profiles ---------------------------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def to_toml(doc: dict) -> str:
    lines = [f"{k} = {_toml_value(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    for table, body in doc.items():
        if isinstance(body, dict):
            lines.append(f"[{table}]")
            lines += [f"{json.dumps(k)} = {_toml_value(v)}" for k, v in body.items()]
    return "\n".join(lines) + "\n"


PROFILE_VALUES = [True, 0, -1, 1, 3, 4097, 2**63 - 1, -0.0, 1e-300, 1e-3, 0.5, 0.999, 1.0, 2.0,
                  1e300, math.inf, -math.inf, math.nan, "", "x", "int8", [], ["CPUExecutionProvider"],
                  ["X"], {}, {"fp32": 0.5}, {"CPUExecutionProvider": {"x": math.nan}}]


def mutate_profile(rng: random.Random, doc: dict) -> str:
    doc = copy.deepcopy(doc)
    if rng.random() < 0.15:
        text = to_toml(doc)
        cut = rng.randrange(len(text))
        return text[:cut] + rng.choice(["", "=", "[", "\xff", "]]", "\n[loop]\n", " = 1"]) + text[cut:]
    for _ in range(rng.randint(1, 2)):
        table = rng.choice(["device", "runtime", "loop", "projection", "version"])
        if table == "version":
            doc["version"] = copy.deepcopy(rng.choice(PROFILE_VALUES))
            continue
        body = doc[table]
        if not isinstance(body, dict):
            continue
        key = rng.choice(list(body) + ["provider_options", "unknown"])
        op = rng.random()
        if op < 0.7:
            body[key] = copy.deepcopy(rng.choice(PROFILE_VALUES))
        elif op < 0.85:
            body.pop(key, None)
        elif isinstance(body.get(key), (int, float)) and not isinstance(body.get(key), bool):
            body[key] = rng.choice([body[key] * 1e6, body[key] / 1e6, -body[key], 0])
        else:
            doc[table] = copy.deepcopy(rng.choice(PROFILE_VALUES))
    return to_toml(doc)


def _profile_cases(n: int) -> list[tuple[int, str]]:
    import tomllib
    base = tomllib.loads(SHIPPED.read_text())
    return [(seed, mutate_profile(random.Random(seed), base)) for seed in _seeds(n, "profile")]


def test_fuzz_profile_in_process(tmp_path):
    path = tmp_path / "fuzz.toml"
    outcomes = {"ok": 0, "refused": 0}
    for seed, text in _profile_cases(N_PROFILE):
        path.write_bytes(text.encode().replace("\xff".encode(), b"\xff"))   # not UTF-8
        try:
            load_profile(str(path))
            outcomes["ok"] += 1
        except ProfileError as e:
            assert "\n" not in str(e), f"profile seed {seed}: {e}"
            outcomes["refused"] += 1
        except BaseException as e:          # noqa: BLE001
            pytest.fail(f"profile seed {seed}: {type(e).__name__}: {e}\n{text}")
    print(f"profile fuzz: {outcomes}")
    assert outcomes["refused"] > N_PROFILE // 2 or os.environ.get("FUZZ_SEED")


# --- the real CLI in a subprocess -------------------------------------------------------

def _cli(args: list[str]) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    return subprocess.run([sys.executable, "-m", "cli.main", *args], capture_output=True,
                          text=True, env=env, timeout=300)


def test_fuzz_through_the_real_cli(bundle, tmp_path):
    base = json.loads((bundle / "manifest.json").read_text())
    cases = []
    for i, (seed, text) in enumerate(_manifest_cases(base, N_SUBPROCESS)):
        d = tmp_path / f"b{i}"
        shutil.copytree(bundle, d, symlinks=True)
        (d / "manifest.json").write_text(text)
        cases.append((f"manifest seed {seed}", ["run", "--profile", "cpu-2core", "--bundle",
                                                str(d), "--ticks", "1", "--quiet"]))
    for i, (seed, text) in enumerate(_profile_cases(N_SUBPROCESS)):
        p = tmp_path / f"p{i}.toml"
        p.write_text(text)
        cases.append((f"profile seed {seed}", ["run", "--profile", str(p), "--bundle", str(bundle),
                                               "--ticks", "1", "--quiet"]))
    cases.append(("inspect, manifest seed 0", ["inspect", str(tmp_path / "b0")]))
    for case, args in cases:
        r = _cli(args)
        _check(r.returncode, r.stderr, case)
