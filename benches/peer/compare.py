#!/usr/bin/env python3
"""The planner core beside the paper's Python stack, on one mesh, in one run.

Usage:
    python3 benches/peer/compare.py FIELD [--groundstation BIN] [--repeats N]

FIELD is a field file that `groundstation plan` wrote. The script
1. runs `groundstation field export FIELD` (nodes.csv, triangles.csv) and
   `groundstation field time FIELD --json` (this project's medians, see
   src/cli/timing.rs);
2. times the same work with SciPy and CHOLMOD (scikit-sparse) on the exported mesh:
   - features: `scipy.sparse.linalg.eigsh` for the lowest 65 pairs of L phi = lambda D phi
     (shift-invert at the same shift as src/eigen.rs: 0.05 of Weyl's 4 pi / area) plus a
     CHOLMOD solve of the Poisson depth (-Laplace u = 1, u = 0 on boundary nodes);
   - cold factor + solve of A(k, c) = d0^T *1 K d0 + diag(c m) (the `diagonal`
     variant, assembled from the exported k and c): CHOLMOD analyze + factorize + solve;
   - refactor + solve: `cholesky_inplace` on the analysed factor + solve;
3. prints each stage's medians and the ratio peer / groundstation (> 1: we are faster).

Both sides run on this machine in the same invocation; neither is warmed by the other.
Install the peer as README.md ("Comparing with the paper's stack") says.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import scipy
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from sksparse.cholmod import analyze, cholesky


def load_mesh(out_dir):
    nodes = np.genfromtxt(os.path.join(out_dir, "nodes.csv"), delimiter=",", names=True)
    tris = np.genfromtxt(os.path.join(out_dir, "triangles.csv"), delimiter=",",
                         names=True, dtype=np.int64)
    xy = np.column_stack([nodes["x"], nodes["y"]])
    t = np.column_stack([tris["a"], tris["b"], tris["c"]])
    return xy, t, nodes["k"], nodes["c"], nodes["boundary"].astype(bool)


def cotangent_operators(xy, t):
    """Cotangent stiffness L, lumped mass m, and the edge list with its star-1 weights."""
    n = len(xy)
    p = [xy[t[:, i]] for i in range(3)]
    area = 0.5 * np.abs((p[1][:, 0] - p[0][:, 0]) * (p[2][:, 1] - p[0][:, 1])
                        - (p[2][:, 0] - p[0][:, 0]) * (p[1][:, 1] - p[0][:, 1]))
    rows, cols, w = [], [], []
    for a in range(3):
        i, j, o = t[:, (a + 1) % 3], t[:, (a + 2) % 3], t[:, a]
        u, v = xy[i] - xy[o], xy[j] - xy[o]
        cot = (u * v).sum(1) / np.abs(u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0])
        rows.append(i)
        cols.append(j)
        w.append(0.5 * cot)
    rows, cols, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    lo, hi = np.minimum(rows, cols), np.maximum(rows, cols)
    star = sp.coo_matrix((w, (lo, hi)), shape=(n, n)).tocsr()
    star.sum_duplicates()
    star = star.tocoo()
    mass = np.zeros(n)
    for a in range(3):
        np.add.at(mass, t[:, a], area / 3.0)
    return star.row, star.col, star.data, mass


def laplacian(n, ei, ej, weight, diagonal):
    off = sp.coo_matrix((-weight, (ei, ej)), shape=(n, n))
    deg = np.zeros(n)
    np.add.at(deg, ei, weight)
    np.add.at(deg, ej, weight)
    return (off + off.T + sp.diags(deg + diagonal)).tocsc()


def median_ms(repeats, f):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        f()
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def peer_times(out_dir, repeats):
    xy, t, k, c, boundary = load_mesh(out_dir)
    n = len(xy)
    ei, ej, star, mass = cotangent_operators(xy, t)
    area = mass.sum()
    stiffness = laplacian(n, ei, ej, star, np.zeros(n))
    sigma = 0.05 * 4.0 * np.pi / area
    dmat = sp.diags(mass).tocsc()
    interior = np.flatnonzero(~boundary)
    l_ff = stiffness[interior][:, interior].tocsc()

    def features():
        spla.eigsh(stiffness, k=65, M=dmat, sigma=sigma, which="LM")
        cholesky(l_ff)(mass[interior])

    kedge = 0.5 * (k[ei] + k[ej])
    a = laplacian(n, ei, ej, star * kedge, c * mass)
    b = mass.copy()

    def cold():
        f = analyze(a)
        f.cholesky_inplace(a)
        f(b)

    factor = analyze(a)
    factor.cholesky_inplace(a)

    def warm():
        factor.cholesky_inplace(a)
        factor(b)

    return {
        "nodes": n,
        "features_ms": median_ms(repeats, features),
        "eigen_ms": median_ms(repeats, lambda: spla.eigsh(
            stiffness, k=65, M=dmat, sigma=sigma, which="LM")),
        "cold_factor_solve_ms": median_ms(repeats, cold),
        "refactor_solve_ms": median_ms(repeats, warm),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("field")
    ap.add_argument("--groundstation", default=os.environ.get(
        "GROUNDSTATION", "target/debug/groundstation"),
        help="the groundstation binary (default target/debug/groundstation, "
             "or $GROUNDSTATION)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as out:
        subprocess.run([args.groundstation, "field", "export", args.field, "--out", out],
                       check=True, stdout=subprocess.DEVNULL)
        ours = json.loads(subprocess.run(
            [args.groundstation, "field", "time", args.field, "--json",
             "--repeats", str(args.repeats)],
            check=True, capture_output=True, text=True).stdout)
        peer = peer_times(out, args.repeats)
    print(f"{ours['nodes']} nodes ({'supernodal' if ours['supernodal'] else 'simplicial'}"
          f" factor here), medians of {args.repeats}; SciPy {scipy.__version__}, "
          f"CHOLMOD via scikit-sparse")
    print(f"{'stage':<22}{'groundstation ms':>18}{'peer ms':>12}{'peer/ours':>12}")
    print(f"(our features take the eigenpairs from a {ours['spectrum_nodes']}-node mesh; "
          f"'features, exact' computes them on this mesh as the peer does)")
    for key, peer_key, name in [
            ("features_ms", "features_ms", "features"),
            ("features_exact_ms", "features_ms", "features, exact"),
            ("eigen_ms", "eigen_ms", "eigenpairs (65)"),
            ("cold_factor_solve_ms", "cold_factor_solve_ms", "cold factor + solve"),
            ("refactor_solve_ms", "refactor_solve_ms", "refactor + solve")]:
        print(f"{name:<22}{ours[key]:>18.2f}{peer[peer_key]:>12.2f}"
              f"{peer[peer_key] / ours[key]:>11.2f}x")
    print(f"{'plan solve (+bound)':<22}{ours['plan_solve_ms']:>18.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
