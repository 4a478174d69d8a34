#!/usr/bin/env bash
# Prepare .gpu/ (git-ignored) for `benchmarks/bench_gpu.py` on a device machine, whose image has torch, numpy
# and scipy but not pydantic or diffusers, and which cannot reach ../shared: the missing packages as wheels
# for its Python 3.12 (the versions of this venv), LiDiff's test scan as .npy and the LiDPM fixture of
# ../shared/data/upstream_checkpoints (tests/test_cuda.py looks there too). Carry `.gpu` and run
#   python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site \
#     .gpu/whl/*.whl && export PYTHONPATH=/tmp/site:$PWD && PYTHONUNBUFFERED=1 timeout 540 python3 \
#     benchmarks/bench_gpu.py --scan .gpu/000123.npy --json $OUT/bench_gpu.json 2>&1 | tee $OUT/bench_gpu.log
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
mkdir -p .gpu/whl
pins=$("$PY" - <<'PY'
from importlib.metadata import version
names = ["pydantic", "pydantic_core", "annotated-types", "typing-inspection", "diffusers", "importlib_metadata"]
print(" ".join(f"{n}=={version(n)}" for n in names))
PY
)
# shellcheck disable=SC2086
"$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
    -d .gpu/whl $pins
SCAN=${SCAN:-../shared/data/LiDiff/lidiff/Datasets/test/000123.ply}
if [ -f "$SCAN" ]; then
    PYTHONPATH=$PWD "$PY" -c "import sys, numpy as np; from lidpm_data.pointio import read_cloud; \
np.save('.gpu/000123.npy', np.asarray(read_cloud(sys.argv[1]).xyz, np.float32))" "$SCAN"
else
    echo "note: $SCAN is absent; bench_gpu.py will use a synthetic scan" >&2
fi
UP=${UP:-../shared/data/upstream_checkpoints}
if [ -f "$UP/SOURCE.md" ]; then
    mkdir -p .gpu/upstream_checkpoints
    cp "$UP"/SOURCE.md "$UP"/lidpm_cr025.ckpt "$UP"/lidpm_io.json "$UP"/lidpm_io.npz .gpu/upstream_checkpoints/
fi
du -sh .gpu
