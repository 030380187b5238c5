#!/usr/bin/env bash
# The GPU check of READ VLA in one command: the GPU benchmark, then every accelerate config
# (one GPU, FSDP2, DeepSpeed ZeRO-2 and ZeRO-3, one process each) training two steps, saving
# a checkpoint, and continuing from it with --resume auto.
#
#   bash benchmarks/gpu_check.sh prepare            # where PyPI is reachable, before the GPU run
#   bash benchmarks/gpu_check.sh run RESULTS_DIR    # on the GPU machine (no network needed)
#
# prepare: writes .gpu/ in the repository root (ignored by git through .git/info/exclude):
#   .gpu/wheels/      wheels for the GPU machine's Python (PY_VERSION, default 3.12, x86-64
#                     manylinux) of what a bare PyTorch + transformers + peft + accelerate image
#                     lacks: datasets and its dill, multiprocess and pyarrow; qwen-vl-utils
#                     (imported without its video extras); peft as tested here (the image's may
#                     be older than the project's floor); DeepSpeed (built here from its source
#                     release with DS_BUILD_OPS=0: no compiled ops, which ZeRO-2/3 with the
#                     recipe's own AdamW do not need) and its hjson and pydantic. Versions are the
#                     ones installed in this environment, the combination the tests ran.
#   .gpu/qwen3_vl_2b_shape.json   Qwen3-VL-2B's config (no weights), from SHAPE_FILE.
#   About 60 MiB, 53 of them pyarrow (datasets wants >= 24); where the GPU image's own pyarrow
#   is new enough, WITHOUT=pyarrow leaves it out (WITHOUT: space-separated names to skip).
#
# run: installs .gpu/wheels (if present) into WORK_DIR/site with pip --no-index (nothing is
# downloaded), puts it and the repository on PYTHONPATH (read_vla is not installed there),
# and then
#   1. benchmarks/bench_gpu.py at the 2B shape         -> bench_gpu.txt, bench_gpu.json
#   2. for single_gpu, fsdp, deepspeed_zero2, deepspeed_zero3: recipes/train_vla.py with the
#      debug preset (tiny random Qwen3-VL, LoRA, 24 synthetic scenes) and a bf16 backbone,
#      launched with --num_processes 1: run 1 stops after 2 of 4 steps with a checkpoint,
#      run 2 (--resume auto) continues at step 2, finishes, exports and evaluates
#   -> summary.txt / summary.json (one line per run: passed or why not), env.txt, and
#      logs.tar.gz (every run's log). Exit status 0 when everything passed.
#   Checkpoints and data stay in WORK_DIR (default /tmp/read_vla_gpu_check), not in RESULTS_DIR.
#
# Environment: SHAPE_FILE (2B config), WORK_DIR, BENCH_TIMEOUT (s, default 300), RUN_TIMEOUT (s
# per launch, default 120), DEADLINE (s for the whole run, default 570: every step's timeout
# is cut to what is left, and steps that no longer fit are reported as not run), ONLY (bench or
# runs: one part), CONFIGS (which accelerate configs, space-separated), BENCH_ARGS (extra
# bench_gpu.py arguments), PYTHON (interpreter), PY_VERSION (prepare: the GPU machine's Python).
set -uo pipefail

REPO="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
read -r -a CONFIGS <<<"${CONFIGS:-single_gpu fsdp deepspeed_zero2 deepspeed_zero3}"
WHEELS="${WHEELS:-$REPO/.gpu/wheels}"

usage() {
    sed -n '2,12p' "${BASH_SOURCE[0]}" | sed 's/^# \{0,1\}//'
    exit 2
}

die() {
    echo "gpu_check: error: $*" >&2
    exit 2
}

# ---------------------------------------------------------------------------- prepare
prepare() {
    local py_version="${PY_VERSION:-3.12}"
    local shape="${SHAPE_FILE:-$REPO/../shared/qwen3_vl_2b_shape.json}"
    [ -f "$shape" ] || die "no Qwen3-VL-2B shape file at $shape; set SHAPE_FILE"
    local python="${PYTHON:-python3}"
    local downloads=() name v deepspeed
    for name in datasets dill multiprocess pyarrow qwen-vl-utils peft hjson pydantic pydantic-core \
        annotated-types typing-inspection typing-extensions deepspeed; do
        v="$("$python" -c "import importlib.metadata as m; print(m.version('$name'))" 2>/dev/null)" ||
            die "$name is not installed here; pip install -e \".[deepspeed]\" first"
        if [[ " ${WITHOUT:-} " == *" $name "* ]]; then continue; fi
        if [ "$name" = deepspeed ]; then deepspeed="deepspeed==$v"; else downloads+=("$name==$v"); fi
    done
    local exclude
    if exclude="$(git -C "$REPO" rev-parse --git-path info/exclude 2>/dev/null)"; then
        [[ $exclude == /* ]] || exclude="$REPO/$exclude"
        mkdir -p "$(dirname "$exclude")"
        for pattern in '/.gpu/' '/.gpu.partial.*/'; do
            grep -qxF "$pattern" "$exclude" 2>/dev/null || echo "$pattern" >>"$exclude"
        done
    fi
    local tmp
    tmp="$(mktemp -d "$REPO/.gpu.partial.XXXXXX")" || die "cannot create a folder in $REPO"
    trap 'rm -rf "$tmp"' EXIT
    mkdir -p "$tmp/wheels"
    echo "downloading wheels for CPython $py_version, manylinux x86-64: ${downloads[*]}"
    "$python" -m pip download --quiet --no-deps --only-binary=:all: --dest "$tmp/wheels" \
        --python-version "$py_version" --implementation cp \
        --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
        --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
        "${downloads[@]}" || die "pip download failed (is PyPI reachable?)"
    if [ -n "${deepspeed:-}" ]; then
        echo "building $deepspeed without compiled ops (DS_BUILD_OPS=0)"
        DS_BUILD_OPS=0 "$python" -m pip wheel --quiet --no-deps --no-build-isolation \
            --wheel-dir "$tmp/wheels" "$deepspeed" || die "building the $deepspeed wheel failed"
    fi
    cp "$shape" "$tmp/qwen3_vl_2b_shape.json"
    rm -rf "$REPO/.gpu"
    mv "$tmp" "$REPO/.gpu"
    trap - EXIT
    du -sh "$REPO/.gpu"
    ls -1 "$REPO/.gpu/wheels"
    echo "ready: carry .gpu to the GPU machine and run: bash benchmarks/gpu_check.sh run RESULTS_DIR"
}

# ---------------------------------------------------------------------------- run
START=$SECONDS
left() { echo $((DEADLINE - (SECONDS - START))); }

# timeout for the next step: its own limit, cut to the time left (0: does not fit)
budget() {
    local want=$1 rest
    rest=$(($(left) - 15))
    if [ "$rest" -lt 30 ]; then echo 0; elif [ "$want" -lt "$rest" ]; then echo "$want"; else echo "$rest"; fi
}

record() { # record NAME STATUS DETAIL
    printf '%-32s %-8s %s\n' "$1" "$2" "$3" | tee -a "$RESULTS/summary.txt"
    "$PY" - "$RESULTS/summary.json" "$1" "$2" "$3" <<'EOF'
import json, sys
path, name, status, detail = sys.argv[1:]
try:
    rows = json.load(open(path))
except FileNotFoundError:
    rows = []
rows.append({"check": name, "status": status, "detail": detail})
json.dump(rows, open(path, "w"), indent=2)
EOF
}

launch() { # launch CONFIG LOG [extra args...]: one accelerate launch of the debug preset
    local config=$1 log=$2
    shift 2
    local limit
    limit=$(budget "$RUN_TIMEOUT")
    if [ "$limit" -eq 0 ]; then
        echo "not run: no time left" >"$log"
        return 124
    fi
    timeout --kill-after=10 "$limit" "$PY" -m accelerate.commands.launch \
        --config_file "$REPO/recipes/accelerate/$config.yaml" --num_processes 1 \
        "$REPO/recipes/train_vla.py" --config "$REPO/recipes/configs/debug.yaml" \
        --output-dir "$WORK/runs/$config" \
        --set "data.path=$WORK/data" --set "model.base=$WORK/tiny_base" \
        --set model.config.backbone_dtype=bfloat16 \
        --set train.max_steps=4 --set train.exit_after_steps=2 \
        "$@" >"$log" 2>&1
}

why() { # what stopped a run: the program's own one-line error, else its last exception
    local line
    line=$(grep -E "^(\[rank[0-9]+\]: )?[a-z_]+: error: |not run" "$1" | tail -n 1)
    [ -n "$line" ] || line=$(grep -E "^(\[rank[0-9]+\]: )?[A-Za-z_.]*(Error|Exception)(: |$)" "$1" |
        grep -v -E "ChildFailedError|CalledProcessError" | tail -n 1)
    [ -n "$line" ] || line=$(tail -n 1 "$1")
    echo "${line#\[rank0\]: }" | cut -c1-240
}

run_config() {
    local config=$1 first="$LOGS/$1.first.log" second="$LOGS/$1.resume.log" rc
    if [[ $config == deepspeed* ]] && ! "$PY" -c "import deepspeed" >/dev/null 2>&1; then
        record "$config" skipped "deepspeed is not importable (pip install -e \".[deepspeed]\" or prepare .gpu/wheels)"
        return
    fi
    local started=$SECONDS
    launch "$config" "$first"
    rc=$?
    if grep -q "^not run" "$first"; then
        record "$config" not-run "no time left (DEADLINE=$DEADLINE s)"
        return
    fi
    if [ $rc -ne 0 ]; then
        record "$config" failed "first run exit $rc: $(why "$first")"
        return
    fi
    if ! grep -q "stopped at step 2/4" "$first" || [ ! -d "$WORK/runs/$config/checkpoints/step-00000002" ]; then
        record "$config" failed "first run did not stop at step 2 with checkpoints/step-00000002"
        return
    fi
    launch "$config" "$second" --resume auto
    rc=$?
    if [ $rc -ne 0 ]; then
        record "$config" failed "resumed run exit $rc: $(why "$second")"
        return
    fi
    if ! grep -q "resumed from .*step-00000002 at step 2" "$second"; then
        record "$config" failed "the second run did not resume from checkpoints/step-00000002"
        return
    fi
    if [ ! -f "$WORK/runs/$config/model/config.json" ]; then
        record "$config" failed "no exported planner in $WORK/runs/$config/model"
        return
    fi
    local loss
    loss=$(grep -o "step 4/4 .*" "$second" | grep -o " loss=[0-9.]*" | head -n 1)
    record "$config" passed "2 steps, checkpoint, resumed at step 2 to 4, exported ($((SECONDS - started)) s;$loss)"
}

run() {
    RESULTS="${1:-}"
    [ -n "$RESULTS" ] || usage
    WORK="${WORK_DIR:-/tmp/read_vla_gpu_check}"
    DEADLINE="${DEADLINE:-570}"
    BENCH_TIMEOUT="${BENCH_TIMEOUT:-300}"
    RUN_TIMEOUT="${RUN_TIMEOUT:-120}"
    local only="${ONLY:-all}"
    case "$only" in all | bench | runs) ;; *) die "ONLY must be bench or runs, got '$only'" ;; esac
    if [ -e "$RESULTS/summary.txt" ]; then
        die "$RESULTS already holds a summary; choose another RESULTS_DIR"
    fi
    mkdir -p "$RESULTS" "$WORK" || die "cannot create $RESULTS or $WORK"
    RESULTS="$(cd "$RESULTS" && pwd)"
    LOGS="$WORK/logs"
    rm -rf "$WORK/runs" "$LOGS"
    mkdir -p "$LOGS"
    PY="${PYTHON:-python3}"
    export PYTHONUNBUFFERED=1 TOKENIZERS_PARALLELISM=false HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1

    # ---- packages: the carried wheels first, then the repository itself
    local site="$WORK/site"
    if compgen -G "$WHEELS/*.whl" >/dev/null; then
        "$PY" -m pip install --quiet --no-index --no-deps --no-compile --no-cache-dir --upgrade \
            --target "$site" "$WHEELS"/*.whl >"$LOGS/pip.log" 2>&1 ||
            die "installing $WHEELS failed: $(tail -n 1 "$LOGS/pip.log")"
        export PYTHONPATH="$site:$REPO${PYTHONPATH:+:$PYTHONPATH}"
    else
        export PYTHONPATH="$REPO${PYTHONPATH:+:$PYTHONPATH}"
    fi
    {
        echo "date: $(date -u +%FT%TZ)"
        nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>&1 || echo "no nvidia-smi"
        "$PY" - <<'EOF'
import importlib, platform
print("python", platform.python_version())
for name in ("torch", "transformers", "peft", "accelerate", "datasets", "qwen_vl_utils", "deepspeed", "pyarrow"):
    try:
        module = importlib.import_module(name)
        print(name, getattr(module, "__version__", "?"), module.__file__)
    except Exception as error:  # a missing optional package is reported, not fatal here
        print(name, "NOT IMPORTABLE:", type(error).__name__, error)
import torch
print("cuda", torch.version.cuda, "available", torch.cuda.is_available(),
      torch.cuda.get_device_name(0) if torch.cuda.is_available() else "")
EOF
    } >"$RESULTS/env.txt" 2>&1
    cat "$RESULTS/env.txt"
    "$PY" -c "import read_vla.model, read_vla.data.collator, read_vla.data.io, datasets, qwen_vl_utils, accelerate, peft" \
        >"$LOGS/imports.log" 2>&1 || die "the project does not import here: $(tail -n 1 "$LOGS/imports.log")"

    : >"$RESULTS/summary.txt"
    # ---- 1. the benchmark
    if [ "$only" != runs ]; then
        local shape="${SHAPE_FILE:-$REPO/.gpu/qwen3_vl_2b_shape.json}"
        [ -f "$shape" ] || shape="$REPO/../shared/qwen3_vl_2b_shape.json"
        local limit rc
        limit=$(budget "$BENCH_TIMEOUT")
        if [ "$limit" -eq 0 ]; then
            echo "not run: no time left (DEADLINE=$DEADLINE)" >"$RESULTS/bench_gpu.txt"
            rc=124
        else
            # shellcheck disable=SC2086  # BENCH_ARGS is a list of words
            timeout --kill-after=10 "$limit" "$PY" "$REPO/benchmarks/bench_gpu.py" --shape-file "$shape" \
                --json "$RESULTS/bench_gpu.json" ${BENCH_ARGS:-} 2>&1 | tee "$RESULTS/bench_gpu.txt"
            rc=${PIPESTATUS[0]}
        fi
        if [ "$limit" -eq 0 ]; then
            record bench_gpu not-run "no time left (DEADLINE=$DEADLINE s)"
        elif [ "$rc" -eq 0 ]; then
            record bench_gpu passed "$(grep -c '^  meets' "$RESULTS/bench_gpu.txt") of $(grep -cE '^  (meets|MISSES)' "$RESULTS/bench_gpu.txt") targets met"
        else
            record bench_gpu failed "exit $rc (124: over its ${limit} s): $(why "$RESULTS/bench_gpu.txt")"
        fi
    fi
    # ---- 2. the accelerate configs
    if [ "$only" != bench ]; then
        for config in "${CONFIGS[@]}"; do
            run_config "$config"
        done
    fi
    tar -czf "$RESULTS/logs.tar.gz" -C "$WORK" logs
    echo
    echo "summary ($((SECONDS - START)) s; results in $RESULTS):"
    cat "$RESULTS/summary.txt"
    ! grep -qE '^\S+\s+(failed|skipped|not-run)' "$RESULTS/summary.txt"
}

case "${1:-}" in
prepare) prepare ;;
run) run "${2:-}" ;;
*) usage ;;
esac
