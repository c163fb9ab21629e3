#!/usr/bin/env bash
# Prints the path of a python with PyTorch + torchvision, creating .venv-torch when missing.
# PY overrides. Everything it prints besides the path goes to stderr.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -n "${PY:-}" ]; then echo "$PY"; exit 0; fi
if ! .venv-torch/bin/python -c "import torch, torchvision" 2>/dev/null; then
  echo "creating .venv-torch (PyTorch from PyPI; a large download)" >&2
  python3 -m venv .venv-torch >&2
  .venv-torch/bin/pip install -q torch torchvision numpy >&2
fi
echo "$PWD/.venv-torch/bin/python"
