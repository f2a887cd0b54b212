"""Generated protobuf and gRPC code of ``proto/fapc/v1`` (do not edit; see proto/README)."""
