#!/usr/bin/env bash
# Create .venv on Python >= 3.12 and install the project with its test extras, if not done yet.
# Re-running is cheap: the install is skipped while pyproject.toml is unchanged.
set -euo pipefail
cd "$(dirname "$0")/.."

find_python() {
    local candidate
    for candidate in "${PYTHON:-}" python3.12 python3 python3.13; do
        if [ -n "$candidate" ] && command -v "$candidate" >/dev/null 2>&1 &&
            "$candidate" -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null; then
            command -v "$candidate"
            return
        fi
    done
    # pyenv keeps its interpreters out of PATH unless selected.
    if command -v pyenv >/dev/null 2>&1; then
        candidate=$(ls -d "$(pyenv root)"/versions/3.1[2-9]*/bin/python3 2>/dev/null | sort -V | head -n 1)
        if [ -n "$candidate" ]; then
            echo "$candidate"
            return
        fi
    fi
    echo "setup: no Python >= 3.12 found (lerobot 0.6 needs it); set PYTHON=/path/to/python3.12" >&2
    exit 1
}

if [ ! -x .venv/bin/python ]; then
    "$(find_python)" -m venv .venv
fi
stamp=.venv/.installed-$(sha256sum pyproject.toml | cut -c1-16)
if [ ! -f "$stamp" ]; then
    .venv/bin/python -m pip install --quiet --upgrade pip
    .venv/bin/python -m pip install --quiet -e ".[test]"
    .venv/bin/python -m pip check
    rm -f .venv/.installed-*
    touch "$stamp"
fi
