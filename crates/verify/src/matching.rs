//! Descriptor matching: mutual nearest neighbours with Lowe's ratio test, by inner product of
//! unit vectors (`|a - b|^2 = 2 - 2 a.b`, so the nearest neighbour is the most similar vector
//! and the ratio test compares `sqrt(2 - 2 s1) / sqrt(2 - 2 s2)`).
//!
//! The similarity matrix is never stored. The query descriptors are packed once into panels of
//! 16 (k-major, `PackedQuery`) and the product runs as a blocked kernel — 8 database vectors x
//! 32 queries per register block, AVX-512 FMAs over the descriptor dimension — that reduces
//! each block on the spot into the running state the matcher needs: per query the best and
//! second-best similarity and the best database index, per database vector the best query.
//! The kernel is chosen at run time (AVX-512F); elsewhere the `gemm` crate's run-time dispatched
//! tiles (AVX2 + FMA) compute the product and the same reductions follow (`Kernel::Gemm`).
//! `Kernel::Portable` is the plain reference loop.

use crate::error::VerifyError;
use crate::quant::DbDescriptors;
use ndarray::ArrayView2;

/// Lanes per query panel.
const LANES: usize = 16;
/// Database vectors per register block.
const ROWS: usize = 8;

/// Which implementation computes the similarities.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Kernel {
    /// The fused blocked kernel where the CPU has AVX-512, `Gemm` otherwise.
    #[default]
    Auto,
    /// The fused blocked kernel without SIMD intrinsics (reference).
    Portable,
    /// `gemm` crate tiles + separate reductions.
    Gemm,
    /// 8-bit codes on both sides: the database as stored (i8) or quantised per vector on the
    /// fly (f32 / f16), the query quantised per vector; exact i32 products with AVX-512 VNNI
    /// or AVX2 (the same values). About 3x faster than f32; similarity error ~1e-3 rms.
    /// Without either, `match_packed` widens stored codes to f32 and matches with `Auto`
    /// instead (see [`int8_is_native`]).
    Int8,
}

/// Matching rules.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MatchConfig {
    /// Lowe's ratio on distances: keep a match when `d1 < ratio * d2`. `>= 1` disables it.
    pub ratio: f32,
    /// Keep only mutual nearest neighbours.
    pub mutual: bool,
    /// Minimum cosine similarity of a match (`-1` disables it).
    pub min_similarity: f32,
    pub kernel: Kernel,
}

impl Default for MatchConfig {
    fn default() -> Self {
        MatchConfig { ratio: 0.9, mutual: true, min_similarity: -1.0, kernel: Kernel::Auto }
    }
}

/// One correspondence: query descriptor `query` matches database descriptor `db`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Correspondence {
    pub query: u32,
    pub db: u32,
    /// Cosine similarity of the pair.
    pub similarity: f32,
    /// Distance ratio d1 / d2 to the second-nearest database descriptor (lower = more
    /// distinctive; 0 when there is no second one).
    pub ratio: f32,
}

/// Query descriptors packed for the kernel: `ceil(n / 16)` panels (rounded up to an even
/// count) of `dim x 16` values, lane `l` of panel `p` being query `16 p + l` (zero padding).
#[derive(Clone, Debug)]
pub struct PackedQuery {
    panels: Vec<f32>,
    /// The same queries as 8-bit codes + 128 (per-vector scale), dimension padded to `dp`
    /// (a multiple of 4), laid out `[panel][dp / 4][16 lanes][4 bytes]` for `vpdpbusd`.
    panels_u8: Vec<u8>,
    /// Per query (padded lanes: 0): the scale of its codes.
    scales: Vec<f32>,
    n: usize,
    dim: usize,
    dp: usize,
    n_panels: usize,
}

impl PackedQuery {
    /// Pack (N, D) query descriptors (expected L2-normalised).
    pub fn new(desc: ArrayView2<f32>) -> Result<PackedQuery, VerifyError> {
        let (n, dim) = desc.dim();
        if desc.iter().any(|v| !v.is_finite()) {
            return Err(VerifyError::NonFinite("query descriptors"));
        }
        let n_panels = n.div_ceil(LANES).div_ceil(2) * 2;
        let dp = dim.div_ceil(4) * 4;
        let mut panels = vec![0.0f32; n_panels * dim * LANES];
        let mut panels_u8 = vec![128u8; n_panels * dp * LANES];
        let mut scales = vec![0.0f32; n_panels * LANES];
        for (i, row) in desc.rows().into_iter().enumerate() {
            let (p, l) = (i / LANES, i % LANES);
            let base = p * dim * LANES;
            for (k, &v) in row.iter().enumerate() {
                panels[base + k * LANES + l] = v;
            }
            let m = row.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            if m > 0.0 {
                let s = m / 127.0;
                let inv = 127.0 / m;
                scales[i] = s;
                let base = p * dp * LANES;
                for (k, &v) in row.iter().enumerate() {
                    let code = crate::quant::round_code(v * inv) as i32;
                    panels_u8[base + (k / 4) * 64 + l * 4 + k % 4] = (code + 128) as u8;
                }
            }
        }
        Ok(PackedQuery { panels, panels_u8, scales, n, dim, dp, n_panels })
    }
    pub fn len(&self) -> usize {
        self.n
    }
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }
    pub fn dim(&self) -> usize {
        self.dim
    }
}

/// The reduced similarity information the matcher needs.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Top2 {
    /// Per query: best similarity, second best, index of the best database vector.
    pub q_best: Vec<f32>,
    pub q_second: Vec<f32>,
    pub q_arg: Vec<u32>,
    /// Per database vector: best similarity over the queries and its query index.
    pub db_best: Vec<f32>,
    pub db_arg: Vec<u32>,
}

impl Top2 {
    fn new(nq: usize, nd: usize) -> Top2 {
        Top2 {
            q_best: vec![f32::NEG_INFINITY; nq],
            q_second: vec![f32::NEG_INFINITY; nq],
            q_arg: vec![u32::MAX; nq],
            db_best: vec![f32::NEG_INFINITY; nd],
            db_arg: vec![u32::MAX; nd],
        }
    }

    /// Drop the padded query lanes the kernels work on.
    fn truncate_queries(&mut self, n: usize) {
        self.q_best.truncate(n);
        self.q_second.truncate(n);
        self.q_arg.truncate(n);
    }

    /// Database vector `j`'s best query from per-lane bests (`vb`, `va`): the largest value,
    /// ties to the smallest query index; none when every lane is -inf.
    fn set_db_best(&mut self, j: usize, vb: &[f32], va: &[i32]) {
        let (mut bv, mut ba) = (f32::NEG_INFINITY, u32::MAX);
        for (&v, &a) in vb.iter().zip(va) {
            let a = a as u32;
            if v > bv || (v == bv && a < ba) {
                bv = v;
                ba = a;
            }
        }
        self.db_best[j] = bv;
        self.db_arg[j] = if bv == f32::NEG_INFINITY { u32::MAX } else { ba };
    }
}

/// Similarity reductions of packed queries against row-major f32 database vectors
/// (`db.len() == nd * dim`). `Kernel::Int8` quantises `db` per vector first (see
/// [`top2_int8`] to reuse stored codes).
pub fn top2(q: &PackedQuery, db: &[f32], nd: usize, kernel: Kernel) -> Top2 {
    assert_eq!(db.len(), nd * q.dim, "database buffer size");
    let mut out = Top2::new(q.n_panels * LANES, nd);
    if q.n > 0 && nd > 0 {
        match kernel {
            Kernel::Gemm => top2_gemm(q, db, nd, &mut out),
            Kernel::Portable => top2_portable(q, db, nd, &mut out),
            Kernel::Int8 => {
                let mut i8db = Int8Db::default();
                i8db.fill_f32(db, nd, q.dim);
                out = top2_int8(q, &i8db);
                out.q_best.resize(q.n_panels * LANES, f32::NEG_INFINITY);
                out.q_second.resize(q.n_panels * LANES, f32::NEG_INFINITY);
                out.q_arg.resize(q.n_panels * LANES, u32::MAX);
            }
            Kernel::Auto => {
                #[cfg(target_arch = "x86_64")]
                {
                    if std::arch::is_x86_feature_detected!("avx512f") {
                        // SAFETY: the CPU supports AVX-512F (checked above); buffer sizes are
                        // asserted above and by PackedQuery's construction.
                        unsafe { avx512::top2(q, db, nd, &mut out) };
                    } else {
                        // Without AVX-512 (AVX2 machines) the gemm crate's run-time dispatched
                        // tiles are ~40x faster than the portable loop.
                        top2_gemm(q, db, nd, &mut out);
                    }
                }
                #[cfg(not(target_arch = "x86_64"))]
                top2_gemm(q, db, nd, &mut out);
            }
        }
    }
    out.truncate_queries(q.n);
    out
}

/// Database descriptors as 8-bit codes for [`Kernel::Int8`]: rows of `dp` codes (zero padded),
/// a scale and the code sum per row.
#[derive(Clone, Debug, Default)]
pub struct Int8Db {
    codes: Vec<i8>,
    scales: Vec<f32>,
    colsum: Vec<i32>,
    n: usize,
    dp: usize,
}

impl Int8Db {
    /// Fill from stored descriptors (i8 codes are used as they are; f32 / f16 are quantised
    /// per vector through `f32buf`).
    pub fn fill(&mut self, db: &DbDescriptors, f32buf: &mut Vec<f32>) {
        let (n, d) = (db.len(), db.dim());
        let dp = d.div_ceil(4) * 4;
        self.n = n;
        self.dp = dp;
        self.codes.clear();
        self.codes.resize(n * dp, 0);
        self.scales.clear();
        self.colsum.clear();
        match db {
            DbDescriptors::I8(q) => {
                for (j, row) in q.codes.rows().into_iter().enumerate() {
                    let dst = &mut self.codes[j * dp..j * dp + d];
                    dst.iter_mut().zip(row).for_each(|(o, &c)| *o = c);
                    self.scales.push(q.scale_of(j));
                    self.colsum.push(dst.iter().map(|&c| c as i32).sum());
                }
            }
            _ => {
                db.to_f32_into(f32buf);
                self.quantize_rows(f32buf, d);
            }
        }
    }

    /// Fill from row-major f32 vectors (`db.len() = n * d`), quantised per vector.
    pub fn fill_f32(&mut self, db: &[f32], n: usize, d: usize) {
        assert_eq!(db.len(), n * d, "database buffer size");
        self.n = n;
        self.dp = d.div_ceil(4) * 4;
        self.codes.clear();
        self.codes.resize(n * self.dp, 0);
        self.scales.clear();
        self.colsum.clear();
        self.quantize_rows(db, d);
    }

    fn quantize_rows(&mut self, src: &[f32], d: usize) {
        let dp = self.dp;
        for j in 0..self.n {
            let row = &src[j * d..(j + 1) * d];
            let m = row.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let s = if m > 0.0 { m / 127.0 } else { 1.0 };
            let inv = 1.0 / s;
            let dst = &mut self.codes[j * dp..j * dp + d];
            dst.iter_mut().zip(row).for_each(|(o, &v)| *o = crate::quant::round_code(v * inv));
            self.scales.push(s);
            self.colsum.push(dst.iter().map(|&c| c as i32).sum());
        }
    }
}

/// Whether this CPU has a SIMD kernel for [`Kernel::Int8`] (AVX-512 VNNI, or AVX2). Elsewhere
/// its portable loop is far slower than f32 tiles, so [`match_packed`] widens the codes and
/// matches in f32.
pub fn int8_is_native() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        has_vnni() || std::arch::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(target_arch = "x86_64")]
fn has_vnni() -> bool {
    std::arch::is_x86_feature_detected!("avx512f") && std::arch::is_x86_feature_detected!("avx512vnni")
}

/// Similarity reductions with 8-bit codes on both sides ([`Kernel::Int8`]).
pub fn top2_int8(q: &PackedQuery, db: &Int8Db) -> Top2 {
    assert_eq!(db.dp, q.dp, "padded dimensions differ");
    let nd = db.n;
    let mut out = Top2::new(q.n_panels * LANES, nd);
    if q.n > 0 && nd > 0 {
        #[cfg(target_arch = "x86_64")]
        {
            if has_vnni() {
                // SAFETY: AVX-512F and VNNI are present (checked above); the buffers have the
                // sizes Int8Db::fill and PackedQuery::new give them.
                unsafe { avx512::top2_i8(q, db, &mut out) };
            } else if std::arch::is_x86_feature_detected!("avx2") {
                // SAFETY: AVX2 is present; the same buffer sizes.
                unsafe { avx2::top2_i8(q, db, &mut out) };
            } else {
                top2_int8_portable_into(q, db, &mut out);
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        top2_int8_portable_into(q, db, &mut out);
    }
    out.truncate_queries(q.n);
    out
}

/// [`top2_int8`] without SIMD: the reference the SIMD kernels must equal exactly.
pub fn top2_int8_portable(q: &PackedQuery, db: &Int8Db) -> Top2 {
    assert_eq!(db.dp, q.dp, "padded dimensions differ");
    let mut out = Top2::new(q.n_panels * LANES, db.n);
    top2_int8_portable_into(q, db, &mut out);
    out.truncate_queries(q.n);
    out
}

fn top2_int8_portable_into(q: &PackedQuery, db: &Int8Db, out: &mut Top2) {
    let dp = q.dp;
    for i in 0..q.n {
        let (p, l) = (i / LANES, i % LANES);
        let base = p * dp * LANES;
        let codes: Vec<i32> = (0..dp).map(|k| q.panels_u8[base + (k / 4) * 64 + l * 4 + k % 4] as i32 - 128).collect();
        for j in 0..db.n {
            let x = &db.codes[j * dp..(j + 1) * dp];
            let acc: i32 = codes.iter().zip(x).map(|(a, &b)| a * b as i32).sum();
            let v = acc as f32 * (q.scales[i] * db.scales[j]);
            q_update(&mut out.q_best[i], &mut out.q_second[i], &mut out.q_arg[i], v, j as u32);
            if v > out.db_best[j] {
                out.db_best[j] = v;
                out.db_arg[j] = i as u32;
            }
        }
    }
}

/// Update the per-query state with one similarity.
#[inline(always)]
fn q_update(best: &mut f32, second: &mut f32, arg: &mut u32, v: f32, j: u32) {
    if v > *best {
        *second = *best;
        *best = v;
        *arg = j;
    } else if v > *second {
        *second = v;
    }
}

fn top2_portable(q: &PackedQuery, db: &[f32], nd: usize, out: &mut Top2) {
    let d = q.dim;
    for p in 0..q.n_panels {
        let panel = &q.panels[p * d * LANES..(p + 1) * d * LANES];
        let valid = q.n.saturating_sub(p * LANES).min(LANES);
        for j in 0..nd {
            let x = &db[j * d..(j + 1) * d];
            let mut acc = [0.0f32; LANES];
            for (k, &xv) in x.iter().enumerate() {
                let col = &panel[k * LANES..(k + 1) * LANES];
                for l in 0..LANES {
                    acc[l] += xv * col[l];
                }
            }
            for (l, &v) in acc.iter().enumerate().take(valid) {
                let i = p * LANES + l;
                q_update(&mut out.q_best[i], &mut out.q_second[i], &mut out.q_arg[i], v, j as u32);
                if v > out.db_best[j] {
                    out.db_best[j] = v;
                    out.db_arg[j] = i as u32;
                }
            }
        }
    }
}

/// `gemm`-crate variant: tiles of S^T (64 database rows x all queries), then the reductions.
fn top2_gemm(q: &PackedQuery, db: &[f32], nd: usize, out: &mut Top2) {
    let (d, nq) = (q.dim, q.n);
    // Unpack the queries to row-major (the kernel's packing is panel-major).
    let mut qr = vec![0.0f32; nq * d];
    for i in 0..nq {
        let (p, l) = (i / LANES, i % LANES);
        for k in 0..d {
            qr[i * d + k] = q.panels[p * d * LANES + k * LANES + l];
        }
    }
    const TILE: usize = 64;
    let mut tile = vec![0.0f32; TILE * nq];
    for j0 in (0..nd).step_by(TILE) {
        let m = TILE.min(nd - j0);
        // tile (m x nq) = db rows j0.. (m x d) times the queries (nq x d) transposed.
        vpr_linalg::gemm::matmul_abt(&db[j0 * d..(j0 + m) * d], &qr, m, nq, d, 1.0, &mut tile[..m * nq]);
        for r in 0..m {
            let j = j0 + r;
            let row = &tile[r * nq..(r + 1) * nq];
            let (mut b, mut a) = (f32::NEG_INFINITY, u32::MAX);
            for (i, &v) in row.iter().enumerate() {
                if v > b {
                    b = v;
                    a = i as u32;
                }
                q_update(&mut out.q_best[i], &mut out.q_second[i], &mut out.q_arg[i], v, j as u32);
            }
            out.db_best[j] = b;
            out.db_arg[j] = a;
        }
    }
}

/// The `rows` database rows of one register block starting at row `j0` (row stride `stride`):
/// straight from `src` when the block is full, else a zero-padded copy in `pad` (`block` rows).
fn block_rows<T: Copy + Default>(src: &[T], j0: usize, rows: usize, block: usize, stride: usize, pad: &mut [T]) -> *const T {
    if rows == block {
        src[j0 * stride..].as_ptr()
    } else {
        pad.fill(T::default());
        pad[..rows * stride].copy_from_slice(&src[j0 * stride..(j0 + rows) * stride]);
        pad.as_ptr()
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2;

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::{Int8Db, PackedQuery, Top2, LANES, ROWS};
    use std::arch::x86_64::*;

    /// 8 database rows (`x`, row stride `d`) times two query panels: the 8 x 32 inner products.
    /// Sixteen named accumulators so they stay in registers through the loop over `k`.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn dot_block(x: *const f32, d: usize, p0: *const f32, p1: *const f32) -> [[__m512; 2]; ROWS] {
        let z = _mm512_setzero_ps();
        let (mut a00, mut a01, mut a10, mut a11, mut a20, mut a21, mut a30, mut a31) = (z, z, z, z, z, z, z, z);
        let (mut a40, mut a41, mut a50, mut a51, mut a60, mut a61, mut a70, mut a71) = (z, z, z, z, z, z, z, z);
        for k in 0..d {
            let c0 = _mm512_loadu_ps(p0.add(k * LANES));
            let c1 = _mm512_loadu_ps(p1.add(k * LANES));
            macro_rules! row {
                ($r:expr, $a0:ident, $a1:ident) => {
                    let xv = _mm512_set1_ps(*x.add($r * d + k));
                    $a0 = _mm512_fmadd_ps(xv, c0, $a0);
                    $a1 = _mm512_fmadd_ps(xv, c1, $a1);
                };
            }
            row!(0, a00, a01);
            row!(1, a10, a11);
            row!(2, a20, a21);
            row!(3, a30, a31);
            row!(4, a40, a41);
            row!(5, a50, a51);
            row!(6, a60, a61);
            row!(7, a70, a71);
        }
        [[a00, a01], [a10, a11], [a20, a21], [a30, a31], [a40, a41], [a50, a51], [a60, a61], [a70, a71]]
    }

    /// The int8 counterpart (AVX-512 VNNI): `vpdpbusd` multiplies 4 unsigned query bytes by 4
    /// signed database bytes and adds them into each i32 lane, so one instruction covers 4
    /// dimensions of 16 queries. `x` holds 8 rows of `g4 * 4` codes.
    #[inline]
    #[target_feature(enable = "avx512f,avx512vnni")]
    unsafe fn dot_block_i8(x: *const i8, g4: usize, p0: *const u8, p1: *const u8) -> [[__m512i; 2]; ROWS] {
        let z = _mm512_setzero_si512();
        let (mut a00, mut a01, mut a10, mut a11, mut a20, mut a21, mut a30, mut a31) = (z, z, z, z, z, z, z, z);
        let (mut a40, mut a41, mut a50, mut a51, mut a60, mut a61, mut a70, mut a71) = (z, z, z, z, z, z, z, z);
        let xr = x as *const i32;
        for g in 0..g4 {
            let c0 = _mm512_loadu_si512(p0.add(g * 64) as *const _);
            let c1 = _mm512_loadu_si512(p1.add(g * 64) as *const _);
            macro_rules! row {
                ($r:expr, $a0:ident, $a1:ident) => {
                    let xv = _mm512_set1_epi32(std::ptr::read_unaligned(xr.add($r * g4 + g)));
                    $a0 = _mm512_dpbusd_epi32($a0, c0, xv);
                    $a1 = _mm512_dpbusd_epi32($a1, c1, xv);
                };
            }
            row!(0, a00, a01);
            row!(1, a10, a11);
            row!(2, a20, a21);
            row!(3, a30, a31);
            row!(4, a40, a41);
            row!(5, a50, a51);
            row!(6, a60, a61);
            row!(7, a70, a71);
        }
        [[a00, a01], [a10, a11], [a20, a21], [a30, a31], [a40, a41], [a50, a51], [a60, a61], [a70, a71]]
    }

    /// Running state of one block of 8 database rows across the query panels.
    struct RowState {
        best: [__m512; ROWS],
        arg: [__m512i; ROWS],
    }

    /// Fold one 8 x 32 block of similarities into the state: invalid rows / lanes are masked
    /// to -inf first; then the query-side top-2 (in memory, per lane, rows in order so ties
    /// keep the earlier database index) and the database-side lane-wise best. A macro so that
    /// it is always inlined into the kernels (a `#[target_feature]` function cannot be
    /// `#[inline(always)]`, and LLVM declined to inline it).
    macro_rules! fold_block {
        ($acc:expr, $rows:expr, $j0:expr, $p:expr, $q_n:expr, $out:expr, $st:expr) => {{
            let mut acc: [[__m512; 2]; ROWS] = $acc;
            let (rows, j0, p, q_n): (usize, usize, usize, usize) = ($rows, $j0, $p, $q_n);
            let out: &mut Top2 = $out;
            let st: &mut RowState = $st;
            let neg = _mm512_set1_ps(f32::NEG_INFINITY);
            if rows < ROWS {
                for a in acc.iter_mut().skip(rows) {
                    *a = [neg, neg];
                }
            }
            let lane_mask = |p: usize| -> __mmask16 {
                let valid = q_n.saturating_sub(p * LANES).min(LANES);
                if valid == LANES {
                    0xffff
                } else {
                    ((1u32 << valid) - 1) as __mmask16
                }
            };
            let (m0, m1) = (lane_mask(p), lane_mask(p + 1));
            if m0 != 0xffff || m1 != 0xffff {
                for a in acc.iter_mut() {
                    a[0] = _mm512_mask_blend_ps(m0, neg, a[0]);
                    a[1] = _mm512_mask_blend_ps(m1, neg, a[1]);
                }
            }
            let qb = out.q_best.as_mut_ptr();
            let qs = out.q_second.as_mut_ptr();
            let qa = out.q_arg.as_mut_ptr() as *mut i32;
            let lane_ids = _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
            for c in 0..2 {
                let off = (p + c) * LANES;
                let mut b = _mm512_loadu_ps(qb.add(off));
                let mut s = _mm512_loadu_ps(qs.add(off));
                let mut a = _mm512_loadu_si512(qa.add(off) as *const _);
                for (r, ar) in acc.iter().enumerate() {
                    let v = ar[c];
                    let gt = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(v, b);
                    s = _mm512_mask_blend_ps(gt, _mm512_max_ps(s, v), b);
                    b = _mm512_mask_blend_ps(gt, b, v);
                    a = _mm512_mask_blend_epi32(gt, a, _mm512_set1_epi32((j0 + r) as i32));
                }
                _mm512_storeu_ps(qb.add(off), b);
                _mm512_storeu_ps(qs.add(off), s);
                _mm512_storeu_si512(qa.add(off) as *mut _, a);
                let ids = _mm512_add_epi32(lane_ids, _mm512_set1_epi32(off as i32));
                for r in 0..ROWS {
                    let v = acc[r][c];
                    let gt = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(v, st.best[r]);
                    st.best[r] = _mm512_mask_blend_ps(gt, st.best[r], v);
                    st.arg[r] = _mm512_mask_blend_epi32(gt, st.arg[r], ids);
                }
            }
        }};
    }

    /// Merge the lanes of each row: the largest value, ties to the smallest query index.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn finish_rows(st: &RowState, rows: usize, j0: usize, out: &mut Top2) {
        for r in 0..rows {
            let mut vb = [0.0f32; LANES];
            let mut va = [0i32; LANES];
            _mm512_storeu_ps(vb.as_mut_ptr(), st.best[r]);
            _mm512_storeu_si512(va.as_mut_ptr() as *mut _, st.arg[r]);
            out.set_db_best(j0 + r, &vb, &va);
        }
    }

    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn fresh_state() -> RowState {
        RowState { best: [_mm512_set1_ps(f32::NEG_INFINITY); ROWS], arg: [_mm512_setzero_si512(); ROWS] }
    }

    /// The fused f32 kernel: per block of 8 database rows and 2 query panels (32 queries), 16
    /// accumulators over the dimension, folded on the spot (see `fold_block`).
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn top2(q: &PackedQuery, db: &[f32], nd: usize, out: &mut Top2) {
        let d = q.dim;
        let mut pad = vec![0.0f32; ROWS * d];
        let pan = q.panels.as_ptr();
        for j0 in (0..nd).step_by(ROWS) {
            let rows = ROWS.min(nd - j0);
            // Database rows of this block (zero-padded copy for the last, partial one).
            let x = super::block_rows(db, j0, rows, ROWS, d, &mut pad);
            let mut st = fresh_state();
            for p in (0..q.n_panels).step_by(2) {
                let acc = dot_block(x, d, pan.add(p * d * LANES), pan.add((p + 1) * d * LANES));
                fold_block!(acc, rows, j0, p, q.n, out, &mut st);
            }
            finish_rows(&st, rows, j0, out);
        }
    }

    /// The fused int8 kernel: exact i32 products of the 8-bit codes, then
    /// `sim = (acc - 128 * sum(codes_j)) * scale_q * scale_j` (the query bytes carry +128).
    #[target_feature(enable = "avx512f,avx512vnni")]
    pub(super) unsafe fn top2_i8(q: &PackedQuery, db: &Int8Db, out: &mut Top2) {
        let (nd, dp) = (db.n, db.dp);
        let g4 = dp / 4;
        let mut pad = vec![0i8; ROWS * dp];
        let pan = q.panels_u8.as_ptr();
        let qsc = q.scales.as_ptr();
        for j0 in (0..nd).step_by(ROWS) {
            let rows = ROWS.min(nd - j0);
            let x = super::block_rows(&db.codes, j0, rows, ROWS, dp, &mut pad);
            let mut corr = [_mm512_setzero_si512(); ROWS];
            let mut sc = [_mm512_setzero_ps(); ROWS];
            for r in 0..rows {
                corr[r] = _mm512_set1_epi32(128 * db.colsum[j0 + r]);
                sc[r] = _mm512_set1_ps(db.scales[j0 + r]);
            }
            let mut st = fresh_state();
            for p in (0..q.n_panels).step_by(2) {
                let ai = dot_block_i8(x, g4, pan.add(p * dp * LANES), pan.add((p + 1) * dp * LANES));
                let (s0, s1) = (_mm512_loadu_ps(qsc.add(p * LANES)), _mm512_loadu_ps(qsc.add((p + 1) * LANES)));
                let mut acc = [[_mm512_setzero_ps(); 2]; ROWS];
                for r in 0..ROWS {
                    acc[r][0] = _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_sub_epi32(ai[r][0], corr[r])), _mm512_mul_ps(s0, sc[r]));
                    acc[r][1] = _mm512_mul_ps(_mm512_cvtepi32_ps(_mm512_sub_epi32(ai[r][1], corr[r])), _mm512_mul_ps(s1, sc[r]));
                }
                fold_block!(acc, rows, j0, p, q.n, out, &mut st);
            }
            finish_rows(&st, rows, j0, out);
        }
    }
}

/// Matches from the reduced similarities (see [`MatchConfig`]), sorted by query index.
pub fn matches_from_top2(t: &Top2, cfg: &MatchConfig) -> Vec<Correspondence> {
    let r2 = cfg.ratio * cfg.ratio;
    let mut out = Vec::new();
    for i in 0..t.q_best.len() {
        let j = t.q_arg[i];
        let s1 = t.q_best[i];
        if j == u32::MAX || !s1.is_finite() {
            continue;
        }
        if cfg.mutual && t.db_arg[j as usize] != i as u32 {
            continue;
        }
        if s1 < cfg.min_similarity {
            continue;
        }
        let d1 = (2.0 - 2.0 * s1).max(0.0);
        let s2 = t.q_second[i];
        let ratio = if s2.is_finite() {
            let d2 = (2.0 - 2.0 * s2).max(0.0);
            if d2 > 0.0 {
                (d1 / d2).sqrt()
            } else {
                1.0
            }
        } else {
            0.0
        };
        if cfg.ratio < 1.0 && !(ratio * ratio < r2) {
            continue;
        }
        out.push(Correspondence { query: i as u32, db: j, similarity: s1, ratio });
    }
    out
}

/// Reusable buffers of the matcher (the database descriptors converted for a kernel).
#[derive(Clone, Debug, Default)]
pub struct MatchScratch {
    f32buf: Vec<f32>,
    int8: Int8Db,
}

/// Match packed query descriptors against a candidate's stored descriptors.
pub fn match_packed(q: &PackedQuery, db: &DbDescriptors, cfg: &MatchConfig, scratch: &mut MatchScratch) -> Result<Vec<Correspondence>, VerifyError> {
    if db.dim() != q.dim && !db.is_empty() && !q.is_empty() {
        return Err(VerifyError::Shape(format!("query descriptors are {}-D, database descriptors {}-D", q.dim, db.dim())));
    }
    if q.is_empty() || db.is_empty() {
        return Ok(vec![]);
    }
    if !db.is_finite() {
        return Err(VerifyError::NonFinite("database descriptors"));
    }
    let t = if cfg.kernel == Kernel::Int8 && int8_is_native() {
        scratch.int8.fill(db, &mut scratch.f32buf);
        top2_int8(q, &scratch.int8)
    } else {
        db.to_f32_into(&mut scratch.f32buf);
        let kernel = if cfg.kernel == Kernel::Int8 { Kernel::Auto } else { cfg.kernel };
        top2(q, &scratch.f32buf, db.len(), kernel)
    };
    Ok(matches_from_top2(&t, cfg))
}

/// Match f32 query descriptors (N, D) against stored descriptors.
pub fn match_descriptors(query: ArrayView2<f32>, db: &DbDescriptors, cfg: &MatchConfig) -> Result<Vec<Correspondence>, VerifyError> {
    let q = PackedQuery::new(query)?;
    match_packed(&q, db, cfg, &mut MatchScratch::default())
}
