"""Datasets, models, training and ONNX export.

The dataset schema is follower.dataset (sim writes it too). Only `bags` is importable without the
training extras; the modules that need torch import it themselves.
"""
