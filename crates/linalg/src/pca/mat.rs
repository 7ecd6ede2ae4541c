//! Strided matrix views over plain slices and a bounds-checked wrapper around
//! the `gemm` crate. This is the only place with `unsafe`: the single call
//! into `gemm::gemm`, whose pointer arguments are checked against the slice
//! extents first.

use rayon::prelude::*;

/// Element types the products run in.
pub trait Real: Copy + Send + Sync + 'static + std::fmt::Debug {
    const ONE: Self;
    const ZERO: Self;
}
impl Real for f32 {
    const ONE: Self = 1.0;
    const ZERO: Self = 0.0;
}
impl Real for f64 {
    const ONE: Self = 1.0;
    const ZERO: Self = 0.0;
}

/// Read-only strided view: element `(i, j)` is `data[i * rs + j * cs]`.
#[derive(Clone, Copy, Debug)]
pub struct MatRef<'a, T> {
    pub data: &'a [T],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

/// Mutable strided view.
#[derive(Debug)]
pub struct MatMut<'a, T> {
    pub data: &'a mut [T],
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

fn extent(rows: usize, cols: usize, rs: usize, cs: usize) -> usize {
    if rows == 0 || cols == 0 {
        0
    } else {
        (rows - 1) * rs + (cols - 1) * cs + 1
    }
}

impl<'a, T> MatRef<'a, T> {
    /// Row-major `rows x cols` matrix stored contiguously.
    pub fn new(data: &'a [T], rows: usize, cols: usize) -> Self {
        Self::strided(data, rows, cols, cols, 1)
    }
    pub fn strided(data: &'a [T], rows: usize, cols: usize, rs: usize, cs: usize) -> Self {
        assert!(extent(rows, cols, rs, cs) <= data.len(), "matrix view out of bounds");
        MatRef { data, rows, cols, rs, cs }
    }
    /// Transposed view (no copy).
    pub fn t(self) -> Self {
        MatRef { data: self.data, rows: self.cols, cols: self.rows, rs: self.cs, cs: self.rs }
    }
    /// Rows `r0..r1`.
    pub fn rows_range(self, r0: usize, r1: usize) -> Self {
        assert!(r0 <= r1 && r1 <= self.rows);
        let off = if r1 > r0 && self.cols > 0 { r0 * self.rs } else { 0 };
        MatRef::strided(&self.data[off.min(self.data.len())..], r1 - r0, self.cols, self.rs, self.cs)
    }
    /// Columns `c0..c1`.
    pub fn cols_range(self, c0: usize, c1: usize) -> Self {
        self.t().rows_range(c0, c1).t()
    }
    pub fn at(&self, i: usize, j: usize) -> T
    where
        T: Copy,
    {
        self.data[i * self.rs + j * self.cs]
    }
}

impl<'a, T> MatMut<'a, T> {
    pub fn new(data: &'a mut [T], rows: usize, cols: usize) -> Self {
        Self::strided(data, rows, cols, cols, 1)
    }
    pub fn strided(data: &'a mut [T], rows: usize, cols: usize, rs: usize, cs: usize) -> Self {
        assert!(extent(rows, cols, rs, cs) <= data.len(), "matrix view out of bounds");
        MatMut { data, rows, cols, rs, cs }
    }
    pub fn cols_range(self, c0: usize, c1: usize) -> Self {
        assert!(c0 <= c1 && c1 <= self.cols);
        let off = if c1 > c0 && self.rows > 0 { c0 * self.cs } else { 0 };
        let len = self.data.len();
        MatMut::strided(&mut self.data[off.min(len)..], self.rows, c1 - c0, self.rs, self.cs)
    }
    /// Rows `r0..r1`.
    pub fn rows_range(self, r0: usize, r1: usize) -> Self {
        assert!(r0 <= r1 && r1 <= self.rows);
        let off = if r1 > r0 && self.cols > 0 { r0 * self.rs } else { 0 };
        let len = self.data.len();
        MatMut::strided(&mut self.data[off.min(len)..], r1 - r0, self.cols, self.rs, self.cs)
    }
    /// Reborrows the whole view mutably.
    pub fn rb_mut(&mut self) -> MatMut<'_, T> {
        MatMut { data: &mut *self.data, rows: self.rows, cols: self.cols, rs: self.rs, cs: self.cs }
    }
    pub fn rb(&self) -> MatRef<'_, T> {
        MatRef { data: self.data, rows: self.rows, cols: self.cols, rs: self.rs, cs: self.cs }
    }
}

/// `gemm` parallelism: all threads of the current rayon pool, except for small products
/// (below ~16M multiply-adds, about a millisecond on one core). Splitting those costs more
/// than it saves, and on a query's path — one image's local PCA, right after ONNX Runtime's
/// threads ran — waiting for a second thread made it ~10x slower than one thread alone.
fn par(m: usize, n: usize, k: usize) -> gemm::Parallelism {
    if m.saturating_mul(n).saturating_mul(k) < 1 << 24 {
        gemm::Parallelism::None
    } else {
        gemm::Parallelism::Rayon(rayon::current_num_threads().max(1))
    }
}

/// `dst = (if acc { dst } else { 0 }) + beta * a * b`.
pub fn matmul<T: Real>(dst: MatMut<'_, T>, acc: bool, a: MatRef<'_, T>, b: MatRef<'_, T>, beta: T) {
    assert_eq!(a.cols, b.rows, "inner dimensions");
    assert_eq!(dst.rows, a.rows, "rows");
    assert_eq!(dst.cols, b.cols, "cols");
    if dst.rows == 0 || dst.cols == 0 {
        return;
    }
    if a.cols == 0 {
        if !acc {
            for i in 0..dst.rows {
                for j in 0..dst.cols {
                    dst.data[i * dst.rs + j * dst.cs] = T::ZERO;
                }
            }
        }
        return;
    }
    // The extents were checked when the views were built, and `dst` is a
    // unique borrow, so it cannot alias `a` or `b`.
    debug_assert!(extent(dst.rows, dst.cols, dst.rs, dst.cs) <= dst.data.len());
    unsafe {
        gemm::gemm(
            dst.rows,
            dst.cols,
            a.cols,
            dst.data.as_mut_ptr(),
            dst.cs as isize,
            dst.rs as isize,
            acc,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            T::ONE,
            beta,
            false,
            false,
            false,
            par(dst.rows, dst.cols, a.cols),
        );
    }
}

/// Tile height of [`syrk_acc`]: rows of the output computed per GEMM call.
const SYRK_TILE: usize = 1024;

/// `g += a a^T`, where `g` is a row-major `m x m` f64 buffer and `a` an
/// `m x w` f32 view. The product runs in f32 GEMM (depth `w`) and is added
/// into the f64 accumulator, so the f32 rounding is bounded by one block's
/// depth while the sum over blocks is f64. Only the lower triangle (plus the
/// diagonal tiles) is computed: call [`symmetrize_lower`] at the end.
pub fn syrk_acc(g: &mut [f64], m: usize, a: MatRef<'_, f32>, scratch: &mut Vec<f32>) {
    assert_eq!(a.rows, m);
    assert!(g.len() >= m * m);
    let mut i0 = 0;
    while i0 < m {
        let i1 = (i0 + SYRK_TILE).min(m);
        let h = i1 - i0;
        scratch.resize(h * i1, 0.0);
        matmul(
            MatMut::new(&mut scratch[..h * i1], h, i1),
            false,
            a.rows_range(i0, i1),
            a.rows_range(0, i1).t(),
            1.0,
        );
        g[i0 * m..i1 * m].par_chunks_mut(m).zip(scratch[..h * i1].par_chunks(i1)).for_each(|(gr, sr)| {
            for (x, &y) in gr[..i1].iter_mut().zip(sr) {
                *x += f64::from(y);
            }
        });
        i0 = i1;
    }
}

/// `g += a a^T` accumulated in place in the row-major `m x m` f32 buffer `g`
/// (lower triangle plus diagonal tiles, as [`syrk_acc`]). For matrices that
/// only ever reach an f32 eigensolver: no f64 pass over `g` per block (on a
/// 10,000 x 10,000 Gram that pass cost 1.1 s of a 5 s product) and half the
/// memory; the extra rounding is one f32 addition per block.
pub fn syrk_acc_f32(g: &mut [f32], m: usize, a: MatRef<'_, f32>) {
    assert_eq!(a.rows, m);
    assert!(g.len() >= m * m);
    let mut i0 = 0;
    while i0 < m {
        let i1 = (i0 + SYRK_TILE).min(m);
        matmul(MatMut::strided(&mut g[i0 * m..], i1 - i0, i1, m, 1), true, a.rows_range(i0, i1), a.rows_range(0, i1).t(), 1.0);
        i0 = i1;
    }
}

/// Column blocks of [`symmetric_at_b`]: 4 blocks of an l = 2,457 block compute 10 of
/// 16 tiles (0.63 of the full product) while each tile stays a large GEMM.
const SYM_BLOCK: usize = 640;

/// `dst = a^T b` (row-major `c x c`) for `m x c` views whose product is known to be
/// symmetric (`b = a`, or `b = S a` with `S` symmetric): computes the tiles on and
/// below the diagonal and mirrors them ([`symmetrize_lower`]), about 0.6x the work of
/// the full product.
pub fn symmetric_at_b(dst: &mut [f32], a: MatRef<'_, f32>, b: MatRef<'_, f32>) {
    let c = a.cols;
    assert_eq!((b.rows, b.cols), (a.rows, c));
    assert!(dst.len() >= c * c);
    let nb = c.div_ceil(SYM_BLOCK).max(1);
    let bw = c.div_ceil(nb).max(1);
    for bj in 0..nb {
        let (j0, j1) = ((bj * bw).min(c), ((bj + 1) * bw).min(c));
        if j0 == j1 {
            continue;
        }
        // Rows j0..c, columns j0..j1: one product per block column.
        matmul(MatMut::strided(&mut dst[j0 * c + j0..], c - j0, j1 - j0, c, 1), false, a.cols_range(j0, c).t(), b.cols_range(j0, j1), 1.0);
    }
    symmetrize_lower(dst, c);
}

/// Copies the lower triangle of the row-major `m x m` matrix onto the upper.
pub fn symmetrize_lower<T: Copy + Send + Sync>(g: &mut [T], m: usize) {
    const B: usize = 64;
    // Process block rows; each block (bi, bj) with bj > bi is read from (bj, bi).
    let nb = m.div_ceil(B);
    for bi in 0..nb {
        let r0 = bi * B;
        let r1 = (r0 + B).min(m);
        for bj in bi..nb {
            let c0 = bj * B;
            let c1 = (c0 + B).min(m);
            for i in r0..r1 {
                for j in c0.max(i + 1)..c1 {
                    g[i * m + j] = g[j * m + i];
                }
            }
        }
    }
}
