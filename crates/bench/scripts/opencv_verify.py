#!/usr/bin/env python3
"""OpenCV side of `vpr bench verify`: the same planted correspondences and feature pairs as vpr.

Reads <dir>/config.json written by vpr_bench::verify:
  fits:  [{"name", "kind": "H"|"F"}], each with <name>_x1.npy, _x2.npy (n x 2 f64),
         _inlier.npy (n, 1.0 = planted inlier), _eval_x1.npy / _eval_x2.npy (held-out true
         correspondences, to measure the model's error against ground truth)
  pairs: [{"name"}], each with <name>_qkp.npy, _qdesc.npy, _ckp.npy, _cdesc.npy (f32)
  threshold, confidence, max_iterations, ratio, reps
and writes <dir>/opencv_results.json: {"reference": {...}, "fits": [...], "pairs": [...]}.
Every call is timed reps times on one thread (cv2.setNumThreads(1)); the median is reported.
Requires `pip install opencv-python-headless numpy`.
"""
import json
import sys
import time

import cv2
import numpy as np


def median_ms(call, reps):
    call()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        call()
        times.append((time.perf_counter() - t) * 1e3)
    times.sort()
    return times[len(times) // 2]


def transfer_err(h, a, b):
    p = np.c_[a, np.ones(len(a))] @ h.T
    p = p[:, :2] / p[:, 2:3]
    return float(np.linalg.norm(p - b, axis=1).mean())


def sampson(f, a, b):
    a1 = np.c_[a, np.ones(len(a))]
    b1 = np.c_[b, np.ones(len(b))]
    fx = a1 @ f.T
    ftx = b1 @ f
    num = np.sum(b1 * fx, axis=1) ** 2
    den = fx[:, 0] ** 2 + fx[:, 1] ** 2 + ftx[:, 0] ** 2 + ftx[:, 1] ** 2
    return float(np.sqrt(num / den).mean())


def main():
    d = sys.argv[1]
    cfg = json.load(open(f"{d}/config.json"))
    cv2.setNumThreads(1)
    cv2.setRNGSeed(0)
    thr, conf, iters, reps = cfg["threshold"], cfg["confidence"], cfg["max_iterations"], cfg["reps"]
    methods = {
        "H": [("OpenCV findHomography RANSAC", cv2.RANSAC), ("OpenCV findHomography USAC_MAGSAC", cv2.USAC_MAGSAC)],
        "F": [("OpenCV findFundamentalMat FM_RANSAC", cv2.FM_RANSAC), ("OpenCV findFundamentalMat USAC_MAGSAC", cv2.USAC_MAGSAC)],
    }
    fits = []
    for s in cfg["fits"]:
        name, kind = s["name"], s["kind"]
        x1, x2 = np.load(f"{d}/{name}_x1.npy"), np.load(f"{d}/{name}_x2.npy")
        truth = np.load(f"{d}/{name}_inlier.npy") > 0.5
        e1, e2 = np.load(f"{d}/{name}_eval_x1.npy"), np.load(f"{d}/{name}_eval_x2.npy")
        for mname, flag in methods[kind]:
            if kind == "H":
                call = lambda: cv2.findHomography(x1, x2, flag, thr, maxIters=iters, confidence=conf)
            else:
                call = lambda: cv2.findFundamentalMat(x1, x2, flag, thr, conf, iters)
            model, mask = call()
            ms = median_ms(call, reps)
            row = {"name": name, "method": mname, "time_ms": ms}
            if model is None or model.shape != (3, 3):
                row.update(inliers=0, precision=0.0, recall=0.0, error_px=None)
            else:
                mask = mask.ravel() > 0
                tp = int(np.sum(mask & truth))
                row.update(inliers=int(mask.sum()), precision=tp / max(int(mask.sum()), 1), recall=tp / max(int(truth.sum()), 1),
                           error_px=transfer_err(model, e1, e2) if kind == "H" else sampson(model, e1, e2))
            fits.append(row)
    pairs = []
    bf = cv2.BFMatcher(cv2.NORM_L2)
    for s in cfg["pairs"]:
        name = s["name"]
        qkp, qd = np.load(f"{d}/{name}_qkp.npy"), np.ascontiguousarray(np.load(f"{d}/{name}_qdesc.npy"), dtype=np.float32)
        ckp, cd = np.load(f"{d}/{name}_ckp.npy"), np.ascontiguousarray(np.load(f"{d}/{name}_cdesc.npy"), dtype=np.float32)

        def verify():
            # What vpr's matcher does: nearest neighbour with Lowe's ratio, kept when mutual.
            fwd = bf.knnMatch(qd, cd, k=2)
            back = bf.match(cd, qd)
            best_q = {m.queryIdx: m.trainIdx for m in back}
            good = [m[0] for m in fwd if len(m) == 2 and m[0].distance < cfg["ratio"] * m[1].distance and best_q.get(m[0].trainIdx) == m[0].queryIdx]
            if len(good) < 12:
                return len(good), 0
            a = np.float64([qkp[m.queryIdx] for m in good])
            b = np.float64([ckp[m.trainIdx] for m in good])
            h, mask = cv2.findHomography(a, b, cv2.USAC_MAGSAC, thr, maxIters=iters, confidence=conf)
            return len(good), 0 if mask is None else int(mask.sum())

        matches, inliers = verify()
        match_ms = median_ms(lambda: (bf.knnMatch(qd, cd, k=2), bf.match(cd, qd)), reps)
        pairs.append({"name": name, "method": "OpenCV BFMatcher knn+ratio+mutual, findHomography USAC_MAGSAC",
                      "matches": matches, "inliers": inliers, "time_ms": median_ms(verify, reps), "match_ms": match_ms})
    info = cv2.getBuildInformation()
    simd = [l.strip() for l in info.splitlines() if "CPU/HW features" in l or "Baseline:" in l or "Dispatched code" in l]
    ref = {"opencv": cv2.__version__, "numpy": np.__version__, "threads": cv2.getNumThreads(), "simd": simd[:3]}
    json.dump({"reference": ref, "fits": fits, "pairs": pairs}, open(f"{d}/opencv_results.json", "w"), indent=1)


if __name__ == "__main__":
    main()
