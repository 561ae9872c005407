#!/usr/bin/env bash
# Regenerate the Python code of the WarehouseSTL protobuf schemas (schemas/proto/*.proto).
# Usage: scripts/gen_protos.sh [OUT_DIR]   (default: schemas/proto, next to the .proto files)
set -euo pipefail
cd "$(dirname "$0")/.."
PROTO_DIR=schemas/proto
OUT_DIR=${1:-$PROTO_DIR}
PYTHON=${PYTHON:-python}
mkdir -p "$OUT_DIR"
"$PYTHON" -m grpc_tools.protoc \
  --proto_path="$PROTO_DIR" \
  --python_out="$OUT_DIR" \
  --pyi_out="$OUT_DIR" \
  "$PROTO_DIR"/*.proto
