#!/usr/bin/env bash
# The GPU benchmark (bench/bench_gpu.py) on one CUDA device, in at most 8 minutes; it installs nothing.
#   bench/gpu.sh                        # bench/results/gpu.json, a table last
#   PYTHON=/opt/conda/bin/python bench/gpu.sh --device cuda:1
# Python: $PYTHON, else .venv/bin/python, else python3. It must already have a CUDA build of torch and
# regnet-pl's dependencies (`pip install -e .` with a CUDA torch); the repository's src/ is put on the path.
set -euo pipefail
cd "$(dirname "$0")/.."
py=${PYTHON:-}
if [ -z "$py" ]; then
  if [ -x .venv/bin/python ]; then py=.venv/bin/python; else py=python3; fi
fi
export PYTHONPATH="src${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
# fail in a second, not after torch has loaded: an image with a CUDA torch often lacks roma, pykitti and
# threadpoolctl (pure-Python wheels: `pip install roma pykitti threadpoolctl`)
"$py" -c 'import importlib.util as u, sys
missing = [m for m in sys.argv[1:] if u.find_spec(m) is None]
if missing:
    names = ", ".join(missing)
    sys.exit(f"bench/gpu.sh: {sys.executable} cannot import {names}; install them beside its CUDA torch")
' torch lightning torchmetrics roma pykitti threadpoolctl cv2 yaml rich tqdm
exec timeout 480 "$py" bench/bench_gpu.py "$@"
