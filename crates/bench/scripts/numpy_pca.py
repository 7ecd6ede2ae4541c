#!/usr/bin/env python3
"""numpy / scikit-learn PCA baselines for `vpr bench pca`.

Usage: numpy_pca.py <x.npy> <n_components> [methods] [seed] [n_eig] [target_evr]

methods is a comma-separated subset of
  numpy          float64 covariance (n > d) or Gram matrix (n <= d) + np.linalg.eigh
  sklearn_full   sklearn.decomposition.PCA(svd_solver='full')
  sklearn_rand   sklearn.decomposition.PCA(svd_solver='randomized', random_state=seed)
  sklearn_rand_matched
                 the same, with the fewest power iterations (and the oversampling, default 10 or
                 k/4) that bring its explained variance within 1e-3 of the exact one: numpy's
                 when it ran before in this call, else target_evr; the fastest such fit is reported
(default: numpy, sklearn_full, sklearn_rand). Prints one JSON object on stdout:

  {"ok": true, "numpy": "2.x", "sklearn": "1.x" | null, "blas": "...",
   "n": ..., "d": ..., "results": [{"method": ..., "fit_s": ..., "eigenvalues": [...]}
                                   | {"method": ..., "skipped": "why"}]}

"evr" is the explained-variance ratio of all k components (their variance over the total).
"eigenvalues" are the variances along the top `n_eig` components
(denominator n - 1, like sklearn's explained_variance_ and vpr's
Pca::eigenvalues). Without numpy it prints {"ok": false, "error": ...} and
exits 0 so the caller can say so.
"""
import json
import sys
import time


def blas_info(np):
    """Which BLAS numpy uses, cheaply: threadpoolctl if installed, else
    numpy's build configuration (numpy >= 1.25 can return it as a dict)."""
    try:
        from threadpoolctl import threadpool_info

        libs = [i for i in threadpool_info() if i.get("user_api") == "blas"]
        if libs:
            # numpy's own BLAS first when several are loaded (scipy brings one too).
            libs.sort(key=lambda i: "numpy" not in (i.get("filepath") or ""))
            i = libs[0]
            return "{} {} ({}, {} threads)".format(
                i.get("internal_api"), i.get("version"), i.get("architecture"), i.get("num_threads")
            )
    except Exception:
        pass
    try:
        cfg = np.show_config(mode="dicts")
        blas = cfg["Build Dependencies"]["blas"]
        return "{} {} (build config)".format(blas.get("name"), blas.get("version"))
    except Exception:
        return "unknown"


def main():
    if len(sys.argv) < 3:
        print(__doc__, file=sys.stderr)
        return 2
    path, k = sys.argv[1], int(sys.argv[2])
    methods = sys.argv[3].split(",") if len(sys.argv) > 3 and sys.argv[3] else ["numpy", "sklearn_full", "sklearn_rand"]
    seed = int(sys.argv[4]) if len(sys.argv) > 4 else 0
    n_eig = int(sys.argv[5]) if len(sys.argv) > 5 else 10
    target_evr = float(sys.argv[6]) if len(sys.argv) > 6 and sys.argv[6] else None
    try:
        import numpy as np
    except Exception as e:
        print(json.dumps({"ok": False, "error": f"cannot import numpy: {e}"}))
        return 0
    try:
        import sklearn
        from sklearn.decomposition import PCA

        sk_version = sklearn.__version__
    except Exception:
        PCA, sk_version = None, None

    # Importing sklearn loads scipy's BLAS as well; report after imports.
    x = np.ascontiguousarray(np.load(path), dtype=np.float32)
    n, d = x.shape
    blas = blas_info(np)
    # Total variance (denominator n - 1), in float64 one column block at a time.
    total_var = 0.0
    for c in range(0, d, 4096):
        total_var += float(x[:, c:c + 4096].astype(np.float64).var(axis=0, ddof=1).sum())
    results = []
    for m in methods:
        if m == "numpy":
            t0 = time.perf_counter()
            xc = x.astype(np.float64)
            xc -= xc.mean(axis=0)
            if n > d:
                cov = xc.T @ xc
                w, v = np.linalg.eigh(cov)
                w = w[::-1][:k]
                comps = v[:, ::-1][:, :k].T
            else:
                gram = xc @ xc.T
                w, v = np.linalg.eigh(gram)
                w = w[::-1][:k]
                comps = (xc.T @ v[:, ::-1][:, :k]) / np.sqrt(np.maximum(w, 1e-300))
                comps = comps.T
            w = w / max(n - 1, 1)
            fit_s = time.perf_counter() - t0
            del xc, comps
            target_evr = float(w.sum() / total_var)
            results.append({"method": "numpy", "fit_s": fit_s, "eigenvalues": [float(a) for a in w[:n_eig]],
                            "evr": target_evr})
        elif m == "sklearn_rand_matched":
            if PCA is None or target_evr is None:
                why = "scikit-learn not installed" if PCA is None else "no exact explained variance to match"
                results.append({"method": m, "skipped": why})
                continue
            best, tried = None, []
            for over in sorted({10, max(10, k // 4)}):
                for q in (4, 6, 9, 13, 19, 28):
                    p = PCA(n_components=k, svd_solver="randomized", random_state=seed,
                            iterated_power=q, n_oversamples=over)
                    t0 = time.perf_counter()
                    p.fit(x)
                    fit_s = time.perf_counter() - t0
                    evr = float(p.explained_variance_.sum() / total_var)
                    tried.append("l={} q={}: {:.1f} s, {:+.1e}".format(k + over, q, fit_s, evr - target_evr))
                    if best is not None and fit_s >= best["fit_s"]:
                        break  # slower than a fit that already matched
                    if evr >= target_evr - 1e-3:
                        best = {"method": m, "fit_s": fit_s, "evr": evr,
                                "eigenvalues": [float(a) for a in p.explained_variance_[:n_eig]],
                                "route": "svd_solver=randomized l={} q={} (matched)".format(k + over, q)}
                        break
            if best is None:
                results.append({"method": m, "skipped": "not within 1e-3 of exact: " + "; ".join(tried)})
            else:
                best["tried"] = tried
                results.append(best)
        elif m in ("sklearn_full", "sklearn_rand"):
            if PCA is None:
                results.append({"method": m, "skipped": "scikit-learn not installed"})
                continue
            solver = "full" if m == "sklearn_full" else "randomized"
            p = PCA(n_components=k, svd_solver=solver, random_state=seed)
            t0 = time.perf_counter()
            p.fit(x)
            fit_s = time.perf_counter() - t0
            ev = [float(a) for a in p.explained_variance_[:n_eig]]
            evr = float(p.explained_variance_.sum() / total_var)
            route = "svd_solver=full"
            if solver == "randomized":
                # What iterated_power='auto' resolves to (sklearn's rule).
                q = p.iterated_power if p.iterated_power != "auto" else (7 if k < 0.1 * min(n, d) else 4)
                route = "svd_solver=randomized l={} q={}".format(k + p.n_oversamples, q)
            results.append({"method": m, "fit_s": fit_s, "eigenvalues": ev, "evr": evr, "route": route})
        else:
            results.append({"method": m, "skipped": "unknown method"})
    print(json.dumps({"ok": True, "numpy": np.__version__, "sklearn": sk_version, "blas": blas,
                      "n": int(n), "d": int(d), "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
