#!/usr/bin/env bash
# The Python of the peer checks (tools/bop_check.py): a venv with numpy and Pillow, created
# with pip when missing. Prints the venv's python path on stdout (everything else on stderr),
# so a caller can `export KREISEL_PEER_PYTHON="$(bash .ci/peer-venv.sh)"`.
set -euo pipefail
venv="${KREISEL_VENV:-$HOME/.cache/kreisel/venv}"
py="$venv/bin/python"
if [ -x "$py" ] && "$py" -c 'import numpy, PIL' >/dev/null 2>&1; then
    echo "$py"
    exit 0
fi
echo "peer-venv: creating $venv with numpy and pillow" >&2
python3 -m venv "$venv" >&2
"$py" -m pip install --quiet --disable-pip-version-check 'numpy>=1.24' 'pillow>=9' >&2
"$py" -c 'import numpy, PIL' >&2
echo "$py"
