"""onnxruntime sessions as the bench configures them (threads, spinning, free-dimension
overrides, profiling)."""
from __future__ import annotations


def _ort_session(path, threads, overrides=None, spinning=False, profile_prefix=None):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    so.log_severity_level = 3
    if profile_prefix is not None:
        so.enable_profiling = True
        so.profile_file_prefix = profile_prefix
    for k, v in (overrides or {}).items():
        so.add_free_dimension_override_by_name(k, int(v))
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
