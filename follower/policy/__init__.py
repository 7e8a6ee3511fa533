"""The policy runtime: manifests, ONNX sessions, the A1/A2/A3 plugins and their registry."""
