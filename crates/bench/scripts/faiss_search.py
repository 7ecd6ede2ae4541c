#!/usr/bin/env python3
"""FAISS side of `vpr bench search`: the same vectors, parameters and thread count as vpr.

Reads <dir>/base.npy, queries.npy, train.npy and config.json written by vpr_index::bench,
builds each index with faiss.index_factory, times batch-1 and full-batch search, and writes
<dir>/faiss_results.json ({"reference": how FAISS was built and threaded, "rows": [...]}) plus
one ids_<i>.npy (int64, nq x k) per result row so that vpr computes recall for both engines the
same way. Requires `pip install faiss-cpu numpy` (and `threadpoolctl` to report the BLAS kernel).
FAISS keeps its defaults except the thread count; vpr starts it with
GLIBC_TUNABLES=glibc.malloc.hugetlb=1 so its vectors sit on transparent huge pages as vpr's do.
"""
import json
import os
import sys
import time

import numpy as np
import faiss


def reference_info():
    """What a reader needs to judge the comparison: build, SIMD level, threads, BLAS kernel."""
    info = {
        "faiss_version": faiss.__version__,
        "compile_options": faiss.get_compile_options(),
        "omp_max_threads": faiss.omp_get_max_threads(),
        "blas_threshold": faiss.cvar.distance_compute_blas_threshold,
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
    }
    try:
        import threadpoolctl
        info["blas"] = [
            {k: p.get(k) for k in ("internal_api", "version", "architecture", "threading_layer", "num_threads", "filepath")}
            for p in threadpoolctl.threadpool_info()
        ]
    except ImportError:
        info["blas"] = "threadpoolctl not installed"
    return info


def time_batch1(index, q, k, min_time, min_queries):
    t0 = time.perf_counter()
    n = 0
    while n < len(q) and (n < min_queries or time.perf_counter() - t0 < min_time):
        index.search(q[n:n + 1], k)
        n += 1
    return n / (time.perf_counter() - t0)


def main():
    d = sys.argv[1]
    cfg = json.load(open(f"{d}/config.json"))
    faiss.omp_set_num_threads(cfg["threads"])
    xb = np.load(f"{d}/base.npy", mmap_mode="r")
    xb = np.ascontiguousarray(xb, dtype=np.float32)
    xq = np.load(f"{d}/queries.npy").astype(np.float32)
    xt = np.load(f"{d}/train.npy").astype(np.float32)
    k = cfg["k"]
    metric = faiss.METRIC_INNER_PRODUCT if cfg["metric"] == "ip" else faiss.METRIC_L2
    rows = []
    for spec in cfg["indexes"]:
        factory = spec["factory"]
        fa = factory.replace("+R", ",RFlat")
        t0 = time.perf_counter()
        index = faiss.index_factory(xb.shape[1], fa, metric)
        if not index.is_trained:
            index.train(xt)
        index.add(xb)
        build = time.perf_counter() - t0
        for nprobe in spec["nprobes"]:
            if "IVF" in factory:
                faiss.extract_index_ivf(index).nprobe = nprobe
            if "+R" in factory:
                faiss.downcast_index(index).k_factor = spec["rerank"] / k
            qps1 = time_batch1(index, xq, k, cfg["min_time_s"], cfg["min_batch1_queries"])
            t0 = time.perf_counter()
            _, ids = index.search(xq, k)
            qpsb = len(xq) / (time.perf_counter() - t0)
            i = len(rows)
            np.save(f"{d}/ids_{i}.npy", ids.astype(np.int64))
            rows.append({"factory": factory, "nprobe": nprobe if "IVF" in factory else None,
                         "build_s": build, "qps_batch1": qps1, "qps_batch": qpsb,
                         "ids": f"ids_{i}.npy", "faiss_version": faiss.__version__})
        del index
    json.dump({"reference": reference_info(), "rows": rows}, open(f"{d}/faiss_results.json", "w"), indent=1)


if __name__ == "__main__":
    main()
