"""What onnxruntime's session options change in the policy's per-call cost (one step's actor call).

    python experiments/ort_options.py [--model service/data/policy.onnx]

The actor is called once per policy step through a pre-bound ``IOBinding`` (``service/solvers/fused.py``);
at ~4 µs a call it is half of a step. Each option below is tried on its own over the service's options (one
thread, sequential); each line is the best of five runs of 10,000 calls, µs per call.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from service.solvers.onnx_policy import shipped_model_path


def per_call_us(data: bytes, options: ort.SessionOptions) -> float:
    session = ort.InferenceSession(data, sess_options=options, providers=["CPUExecutionProvider"])
    width, actions = session.get_inputs()[0].shape[-1], session.get_outputs()[0].shape[-1]
    obs, act = np.zeros((1, width), np.float32), np.zeros((1, actions), np.float32)
    binding = session.io_binding()
    binding.bind_cpu_input(session.get_inputs()[0].name, obs)
    binding.bind_output(session.get_outputs()[0].name, "cpu", 0, np.float32, [1, actions], act.ctypes.data)
    for _ in range(2000):
        session.run_with_iobinding(binding)
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter_ns()
        for _ in range(10_000):
            session.run_with_iobinding(binding)
        best = min(best, (time.perf_counter_ns() - t0) / 1e3 / 10_000)
    return best


def service_options() -> ort.SessionOptions:
    """As ``service/solvers/onnx_policy.py`` opens a model."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return options


def variants() -> list[tuple[str, ort.SessionOptions]]:
    out = [("the service's options", service_options())]
    o = service_options()
    o.add_session_config_entry("session.intra_op.allow_spinning", "0")
    out.append(("no spinning", o))
    o = service_options()
    o.enable_cpu_mem_arena = False
    o.enable_mem_pattern = False
    out.append(("no memory arena, no memory pattern", o))
    o = service_options()
    o.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    out.append(("every graph optimization", o))
    o = service_options()
    o.add_session_config_entry("session.disable_prepacking", "1")
    out.append(("no prepacking", o))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, default=shipped_model_path())
    args = parser.parse_args()
    data = args.model.read_bytes()
    print(f"{args.model}: onnxruntime {ort.__version__}, µs per call (best of 5 × 10,000)\n")
    print("| options | µs per call |\n|---|---|")
    for name, options in variants():
        print(f"| {name} | {per_call_us(data, options):.2f} |")


if __name__ == "__main__":
    main()
