#!/usr/bin/env bash
# flexid's one entry point for people and CI.
#   ./dev.sh pipeline   set up the environment (first time only) and run `dvc repro` end to end
#   ./dev.sh test       set up the environment (first time only) and run the test suite
#   ./dev.sh lint       ruff over the package and the tests
#   ./dev.sh shell      a shell inside the environment
# The virtual environment lives in .venv (or $FLEXID_VENV) and is rebuilt when requirements.lock changes.
set -euo pipefail
cd "$(dirname "$0")"

PYTHON=${PYTHON:-python3.11}
VENV=${FLEXID_VENV:-.venv}
LOCK_HASH=$(sha256sum requirements.lock | cut -c1-16)

setup() {
    if [ -f "$VENV/.flexid-lock-$LOCK_HASH" ]; then
        return
    fi
    command -v "$PYTHON" >/dev/null || { echo "error: $PYTHON not found; flexid needs Python 3.11" >&2; exit 1; }
    echo "==> creating the environment in $VENV from requirements.lock (first run: about 4 minutes, 8 GB)"
    rm -rf "$VENV"
    "$PYTHON" -m venv "$VENV"
    "$VENV/bin/python" -m pip install --quiet --upgrade pip
    "$VENV/bin/python" -m pip install --quiet -r requirements.lock
    "$VENV/bin/python" -m pip install --quiet --no-deps --no-build-isolation -e .
    "$VENV/bin/python" -m pip check
    touch "$VENV/.flexid-lock-$LOCK_HASH"
}

ensure_chromium() {
    # the report's HTML is checked in headless Chromium (Debian's package; no browser download at run time)
    command -v chromium >/dev/null || command -v chromium-browser >/dev/null && return
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "==> installing Debian's chromium (the report test renders the HTML report in it)"
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
    else
        echo "warning: chromium is missing; install it (sudo apt-get install chromium) or the report test fails" >&2
    fi
}

activate() {
    # shellcheck disable=SC1091
    source "$VENV/bin/activate"
    export HF_HUB_OFFLINE=1
    export HF_HOME=${HF_HOME:-$(cd "$VENV" && pwd)/hf-home}
    export MPLBACKEND=Agg
    # the editable install records this checkout's path; a moved or fresh clone re-points it cheaply
    python -m pip install --quiet --no-deps --no-build-isolation -e . >/dev/null
}

cmd=${1:-help}
shift || true
case "$cmd" in
    pipeline)
        setup; ensure_chromium; activate
        [ -d .git ] || { echo "error: dvc repro needs a git checkout (clone the repository)" >&2; exit 1; }
        dvc repro "$@"
        echo "==> done: datasets/ and models/ hold the outputs, reports/ the metrics and plots"
        ;;
    test)
        setup; ensure_chromium; activate
        python -m pytest "$@"
        ;;
    lint)
        setup; activate
        ruff check pipeline tests && ruff format --check pipeline tests
        ;;
    shell)
        setup; activate
        exec "${SHELL:-bash}"
        ;;
    *)
        sed -n '2,8p' "$0"
        ;;
esac
