"""A timing worker of ``against.py``: one build's process, driven over stdin/stdout (one JSON per line).

    python timing_worker.py THREADS                 # then {"op": "run", "case": [kind, preset, frames]} lines
    python timing_worker.py THREADS --peak CASE     # peak RSS of CASE run twice in this fresh process
"""
from __future__ import annotations

import json
import sys
import time


def main() -> None:
    import torch

    torch.set_num_threads(int(sys.argv[1]))
    from step_cases import build_case, peak_rss_mb

    if len(sys.argv) > 3 and sys.argv[2] == "--peak":
        kind, preset, frames = json.loads(sys.argv[3])
        run = build_case(kind, preset, int(frames))
        try:   # the compiled CPU kernels' fixed cost (numba + LLVM, ~120 MB) counts as loaded, not as the step's
            from deltaflow.ops.backend import cpu_kernels

            for name in cpu_kernels.SIGNATURES:
                cpu_kernels._kernel(name)
        except ImportError:
            pass
        base = peak_rss_mb()
        run()
        run()
        print(json.dumps({"peak_mb": peak_rss_mb(), "peak_over_loaded_mb": peak_rss_mb() - base, "loaded_mb": base}))
        return
    cases = {}
    for line in sys.stdin:
        msg = json.loads(line)
        if msg["op"] == "where":
            import deltaflow

            answer = {"deltaflow": deltaflow.__file__}
        else:
            case = tuple(msg["case"])
            if case not in cases:
                cases[case] = build_case(case[0], case[1], int(case[2]))
            start = time.perf_counter()
            cases[case]()
            answer = {"seconds": time.perf_counter() - start}
        print(json.dumps(answer), flush=True)


if __name__ == "__main__":
    main()
