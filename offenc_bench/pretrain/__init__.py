"""Offline pretraining: the loop every scheme shares (with its plan, cache and loss history), encoder
checkpoints, and ONNX export and import of frozen encoders."""
