"""Datasets, models, training and ONNX export.

Only `dataset` and `bags` are importable without the training extras; the modules that need torch
import it themselves.
"""
