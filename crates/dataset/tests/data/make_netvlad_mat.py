"""Writes the NetVLAD-style dbStruct MAT-files the dataset tests read.

The layout is the one of the NetVLAD benchmark files (Pittsburgh `pitts30k_test.mat`, Tokyo
`tokyo247.mat`): one struct `dbStruct` with whichSet, dbImageFns (cell, N x 1), utmDb (2 x N),
qImageFns, utmQ, numImages, numQueries, posDistThr, posDistSqThr, nonTrivPosDistSqThr. The values
are made up (a few metres apart in Pittsburgh's UTM zone 17N). Run from this folder with scipy:

    python3 make_netvlad_mat.py
"""
import numpy as np
from scipy.io import savemat


def cell(names):
    c = np.empty((len(names), 1), dtype=object)
    for i, n in enumerate(names):
        c[i, 0] = n
    return c


db = ["000/000000_pitch1_yaw1.jpg", "000/000000_pitch1_yaw2.jpg", "000/000001_pitch1_yaw1.jpg", "001/001000_pitch2_yaw12.jpg"]
utm_db = np.array([[584000.0, 584000.0, 584012.5, 584300.25], [4477000.0, 4477000.0, 4477003.0, 4477250.5]])
q = ["000/000000_pitch1_yaw1.jpg", "001/001000_pitch1_yaw3.jpg"]
utm_q = np.array([[584001.0, 584299.0], [4477001.0, 4477249.0]])
db_struct = {
    "whichSet": "test",
    "dbImageFns": cell(db),
    "utmDb": utm_db,
    "qImageFns": cell(q),
    "utmQ": utm_q,
    "numImages": float(len(db)),
    "numQueries": float(len(q)),
    "posDistThr": 25.0,
    "posDistSqThr": 625.0,
    "nonTrivPosDistSqThr": 100.0,
}
for name, compress in [("pitts_toy.mat", False), ("pitts_toy_compressed.mat", True)]:
    savemat(name, {"dbStruct": db_struct}, do_compression=compress, format="5")
