"""py360convert's equirectangular-to-perspective on the panorama and views vpr bench crop wrote.

Usage: py360_crop.py DIR   (DIR/pano.npy: H x W x 3 uint8; DIR/config.json: views, reps)
Writes DIR/py360_<i>.npy per view and DIR/py360_results.json (median seconds for all views, the
interpolation backend py360convert picked: cv2.remap when OpenCV is installed, else scipy).
"""
import json, os, sys, time
import numpy as np
import py360convert
from py360convert import utils

d = sys.argv[1]
conf = json.load(open(os.path.join(d, "config.json")))
pano = np.load(os.path.join(d, "pano.npy"))
views = conf["views"]
backend = "cv2.remap" if getattr(utils, "cv2", None) is not None else "scipy.ndimage.map_coordinates"
threads = None
try:
    import cv2
    threads = cv2.getNumThreads()
except Exception:
    pass


def run():
    return [py360convert.e2p(pano, v["fov"], v["u"], v["v"], (v["h"], v["w"]), mode="bilinear") for v in views]


outs = run()
times = []
for _ in range(conf["reps"]):
    t = time.perf_counter()
    run()
    times.append(time.perf_counter() - t)
times.sort()
for i, o in enumerate(outs):
    np.save(os.path.join(d, f"py360_{i}.npy"), np.ascontiguousarray(o.astype(np.uint8)))
json.dump({"seconds": times[len(times) // 2], "backend": backend, "cv2_threads": threads,
           "version": getattr(py360convert, "__version__", "?")}, open(os.path.join(d, "py360_results.json"), "w"))
