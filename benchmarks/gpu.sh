#!/usr/bin/env bash
# The cuda variant on an offline GPU machine (benchmarks/gpu.py says what each step measures). Two steps:
#
#   bash benchmarks/gpu.sh prepare     here, with PyPI and the llvm backend: slimmed mitsuba / drjit wheels for the
#                                      GPU machine's Python ($GPU_PYTHON, default 3.12) in .whl/, and the llvm
#                                      reference renders in .gpu/llvm.npz; prints what will travel (≤ 64 MiB)
#   bash benchmarks/gpu.sh run [OUT]   there, in a copy of the repository with .whl/ and .gpu/: installs the wheels
#                                      into a temporary folder (no torch among them: the machine's own is used) and
#                                      runs, on cuda_ad_rgb: `lgs-mi info`, `lgs-mi validate renderer` (against the
#                                      torch reference and finite differences), benchmarks/gpu.py check (images,
#                                      gradients and a smoke fit against llvm), benchmarks/render.py (timings and
#                                      the volprim ratio; $RENDER_ARGS, e.g. --quick); everything lands in OUT
#                                      (default: $OUT, else gpu_out/)
#
# Every step of `run` runs even when an earlier one fails; the exit status is 1 when any failed.
set -uo pipefail
cd "$(dirname "$0")/.."

case "${1:-}" in
prepare)
    set -e
    PY=${PYTHON:-.venv/bin/python}
    "$PY" benchmarks/gpu.py wheels .whl --python "${GPU_PYTHON:-3.12}"
    "$PY" benchmarks/gpu.py reference .gpu/llvm.npz
    # what a copy of the working tree carries: tracked and untracked-but-not-ignored files, plus the two folders
    tree=$( { git ls-files -z --cached --others --exclude-standard | du -cb --files0-from=- 2>/dev/null || true; } \
           | tail -1 | cut -f1)
    extra=$(du -cb .whl .gpu | tail -1 | cut -f1)
    echo "to travel: the working tree $((tree / 1048576)) MiB + .whl/ and .gpu/ $((extra / 1048576)) MiB" \
         "= $(((tree + extra) / 1048576)) MiB"
    ;;
run)
    PY=${PYTHON:-python3}
    out=${2:-${OUT:-gpu_out}}
    mkdir -p "$out"
    tag=$("$PY" -c 'import sys; print(f"cp{sys.version_info[0]}{sys.version_info[1]}")')
    if ! ls .whl/mitsuba-*-"$tag"-*.whl >/dev/null 2>&1; then
        echo "gpu.sh: .whl/ holds no mitsuba wheel for this Python ($tag): $(ls .whl 2>/dev/null | tr '\n' ' ')" >&2
        echo "        run 'GPU_PYTHON=${tag:2:1}.${tag:3} bash benchmarks/gpu.sh prepare' on the machine with PyPI" >&2
        exit 1
    fi
    site=$(mktemp -d)
    trap 'rm -rf "$site"' EXIT
    "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$site" .whl/*.whl || exit 1
    ln -s "$PWD/validation" "$site/lgs_mi_validation"
    export PYTHONPATH="$site:$PWD${PYTHONPATH:+:$PYTHONPATH}" LGS_MI_VARIANT=${GPU_VARIANT:-cuda_ad_rgb} \
           PYTHONUNBUFFERED=1
    failed=()
    step() {  # step NAME COMMAND...: run it, its output to the screen and OUT/NAME.txt
        local name=$1; shift
        echo "== $name: $*"
        "$@" 2>&1 | tee "$out/$name.txt"
        [ "${PIPESTATUS[0]}" -eq 0 ] || failed+=("$name")
    }
    command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv \
        | tee "$out/gpu.txt"
    # Dr.Jit loads libcuda and (for Mitsuba's ray tracing) OptiX's libnvoptix from the driver; point it at them
    # when they are not on the loader path (e.g. a driver folder mounted under /usr/local/nvidia)
    for pair in DRJIT_LIBCUDA_PATH:libcuda.so.1 DRJIT_LIBOPTIX_PATH:libnvoptix.so.1; do
        var=${pair%%:*} lib=${pair#*:}
        if [ -z "${!var:-}" ] && [ "$(ldconfig -p 2>/dev/null | grep -c "$lib")" = 0 ]; then
            f=$(find /usr/local/nvidia /usr/lib /usr/lib64 -name "$lib" 2>/dev/null | head -1)
            [ -n "$f" ] && export "$var=$f" && echo "$var=$f" | tee -a "$out/gpu.txt"
        fi
    done
    step info "$PY" -m lgs_mi.cli info
    step validate "$PY" -m lgs_mi.cli validate renderer --seeds 1 --json "$out/validate.json"
    step check "$PY" benchmarks/gpu.py check .gpu/llvm.npz --json "$out/check.json"
    step render "$PY" benchmarks/render.py ${RENDER_ARGS:-} --json "$out/render.json"
    if [ ${#failed[@]} -eq 0 ]; then echo "gpu.sh: all steps passed ($LGS_MI_VARIANT); results in $out"
    else echo "gpu.sh: failed: ${failed[*]} ($LGS_MI_VARIANT); results in $out"; exit 1; fi
    ;;
*)
    sed -n '2,17p' "$0"
    exit 2
    ;;
esac
