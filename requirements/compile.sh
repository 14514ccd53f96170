#!/usr/bin/env bash
# Regenerates requirements/lock.txt: exact versions of everything `make install` pulls
# (the project's extras, their transitive dependencies, the editable build's setuptools),
# resolved by pip-tools under requirements/pins.txt. Run it on a Python 3.11 x86-64 host
# where `pip install torch==2.13.0` takes the CPU wheel (README, "Installs"), then run
# `make test` in a fresh venv and commit the lock with the figures.
set -euo pipefail
cd "$(dirname "$0")/.."
tools="${TMPDIR:-/tmp}/dsdrive-edge-pip-tools"
[ -x "$tools/bin/pip-compile" ] || { python3 -m venv "$tools" && "$tools/bin/pip" install -q 'pip-tools==7.7.0'; }
"$tools/bin/pip-compile" --quiet --allow-unsafe --strip-extras --no-emit-find-links \
    --no-emit-index-url --build-deps-for editable \
    --extra export --extra test --extra replay --extra plots --extra openvino --extra serve \
    -c requirements/pins.txt -o requirements/lock.txt pyproject.toml "$@"
