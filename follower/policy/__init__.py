"""The policy runtime: manifests, ONNX sessions, the A1/A2/A3 plugins and their registry."""

# A policy whose warm-up runs longer is refused at start (the shipped ones warm up, 5 steps, in a few ms).
WARMUP_TIMEOUT_S = 10.0
