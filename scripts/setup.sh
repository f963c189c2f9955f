#!/usr/bin/env bash
# One-time, idempotent set-up from a clean clone: a virtual environment in .venv with
# spherecat and its test extras, plus libLLVM >= 16 for Mitsuba's llvm_ad_* variants.
# A second run with an unchanged pyproject.toml returns in well under a second.
set -euo pipefail
cd "$(dirname "$0")/.."

python=${PYTHON:-python3.11}
command -v "$python" >/dev/null 2>&1 || python=python3

# Dr.Jit JIT-compiles through libLLVM; Debian 12's LLVM 15 aborts on llvm.minimum, so
# look for 16 or newer and install it where we can. Without it spherecat renders with
# scalar_rgb (about 3x slower) and says so once.
have_llvm16() {
    ldconfig -p 2>/dev/null | grep -Eq 'libLLVM(-|\.so\.)(1[6-9]|[2-9][0-9])'
}
if ! have_llvm16; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
        echo "setup: installing libllvm19 for Mitsuba's LLVM back end"
        (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19) >/dev/null 2>&1 \
            || echo "setup: could not install libllvm19; rendering will fall back to scalar_rgb"
    else
        echo "setup: no libLLVM >= 16 and no root apt-get; rendering will fall back to scalar_rgb"
    fi
fi

stamp=.venv/.spherecat-installed
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ ! -x .venv/bin/python ]; then
    "$python" -m venv .venv
fi
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q -e ".[test]"
    echo "$want" > "$stamp"
fi
