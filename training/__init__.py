"""Offline trainer: APO-MORL on SortingCell-v0, baselines, evaluation and ONNX export."""
