#!/usr/bin/env python3
"""FAISS k-means baseline for `vpr bench kmeans`.

Usage: faiss_kmeans.py <points.npy> <k> <niter> <threads> [seed]

Trains faiss.Kmeans (plain Lloyd, all points used, random init) on the float32
matrix in <points.npy> and prints one JSON object on stdout:

  {"ok": true, "faiss_version": ..., "n": ..., "d": ..., "k": ..., "threads": ...,
   "niter": ..., "train_s": ..., "s_per_iter": ..., "first_iter_s": ...,
   "iter_s": [...], "obj": [...], "final_obj": ..., "final_obj_per_point": ...}

`obj[i]` is the sum of squared distances measured by the assignment of
iteration i (before that iteration's centroid update), as vpr reports its
inertia. When numpy or faiss cannot be imported it prints
{"ok": false, "error": "..."} and exits with status 0, so the caller can say so.
"""
import json
import sys
import time


def main():
    if len(sys.argv) < 5:
        print(__doc__, file=sys.stderr)
        return 2
    path, k, niter, threads = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    seed = int(sys.argv[5]) if len(sys.argv) > 5 else 1234
    try:
        import numpy as np
        import faiss
    except Exception as e:  # ImportError, or a broken binary wheel
        print(json.dumps({"ok": False, "error": f"cannot import numpy/faiss: {e}"}))
        return 0

    x = np.ascontiguousarray(np.load(path), dtype=np.float32)
    n, d = x.shape
    faiss.omp_set_num_threads(threads)
    km = faiss.Kmeans(
        d,
        k,
        niter=niter,
        seed=seed,
        # Use every point (FAISS subsamples to k * max_points_per_centroid).
        max_points_per_centroid=n // k + 1,
        spherical=False,
        verbose=False,
        nredo=1,
    )
    t0 = time.perf_counter()
    km.train(x)
    train_s = time.perf_counter() - t0

    stats = km.iteration_stats  # cumulative "time" per iteration, in seconds
    cum = [float(s["time"]) for s in stats]
    obj = [float(s["obj"]) for s in stats]
    iter_s = [cum[0]] + [b - a for a, b in zip(cum, cum[1:])]
    print(json.dumps({
        "ok": True,
        "faiss_version": getattr(faiss, "__version__", "?"),
        "n": int(n),
        "d": int(d),
        "k": int(k),
        "threads": threads,
        "niter": len(stats),
        "train_s": train_s,
        # Mean over all iterations (cumulative clock at the end / iterations).
        "s_per_iter": cum[-1] / len(cum) if cum else float("nan"),
        "first_iter_s": iter_s[0] if iter_s else float("nan"),
        "iter_s": iter_s,
        "obj": obj,
        "final_obj": obj[-1] if obj else float("nan"),
        "final_obj_per_point": obj[-1] / n if obj else float("nan"),
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
