"""The FAPC gRPC service (grpc.aio): one stateful session per scan."""
