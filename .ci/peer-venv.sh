#!/usr/bin/env bash
# The Python of the peer checks (tools/bop_check.py, tools/onnx_check.py): a venv with numpy,
# Pillow, onnx, onnxruntime and safetensors (tools/torchvision_resnet.py), created
# with pip when missing. Prints the venv's python path on stdout (everything else on stderr),
# so a caller can `export KREISEL_PEER_PYTHON="$(bash .ci/peer-venv.sh)"`.
set -euo pipefail
venv="${KREISEL_VENV:-$HOME/.cache/kreisel/venv}"
py="$venv/bin/python"
if [ -x "$py" ] && "$py" -c 'import numpy, PIL, onnx, onnxruntime, safetensors' >/dev/null 2>&1; then
    echo "$py"
    exit 0
fi
echo "peer-venv: making $venv with numpy, pillow, onnx, onnxruntime and safetensors" >&2
[ -x "$py" ] || python3 -m venv "$venv" >&2
"$py" -m pip install --quiet --disable-pip-version-check 'numpy>=1.24' 'pillow>=9' \
    'onnx>=1.17' 'onnxruntime>=1.20' 'safetensors>=0.4' >&2
"$py" -c 'import numpy, PIL, onnx, onnxruntime, safetensors' >&2
echo "$py"
