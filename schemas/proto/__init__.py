"""Protobuf schemas of WarehouseSTL episode files (package ``warehouse_stl.v1``).

``warehouse_stl.proto`` is the source; ``warehouse_stl_pb2`` is generated from it by
``scripts/gen_protos.sh`` and committed. Import the messages as
``from schemas.proto import warehouse_stl_pb2``.
"""
