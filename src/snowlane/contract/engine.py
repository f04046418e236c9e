"""ONNX Runtime sessions as the car runs them: CPU, a fixed number of threads, full graph optimisation."""

from __future__ import annotations


def ort_session(model: bytes | str, threads: int = 1):
    """An ONNX Runtime CPU session on ``threads`` threads (the car's budget: one core)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
