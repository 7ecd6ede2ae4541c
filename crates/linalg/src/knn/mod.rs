//! Exact (flat) inner-product k-nearest-neighbour search with the top-k selection fused into the
//! matrix-product kernel.
//!
//! [`search_ip`] scores every database vector against every query and keeps the k best per
//! query; [`search_ip_f16`] does the same over an f16 database, widening it on the fly. Both use
//! rayon's current thread pool.
//!
//! # Design
//!
//! *Batches* (more than [`SMALL_BATCH`] queries) run a register-blocked kernel: queries are
//! packed once per call into groups of `W` (32 on AVX-512) laid out `[d][W]`, so one vector load
//! gives one coordinate of `W` queries. The database is cut into chunks of about 256 KiB
//! (stays in L2) that threads take in turn from a shared counter; a chunk is packed into tiles of
//! `MR` rows (12 on AVX-512) laid out `[d][MR]`, widening f16 on the way, then every query group
//! is swept over every tile: `MR x W` scores accumulate in registers (24 zmm) over all `d`
//! coordinates, one broadcast of a database value and one FMA per vector per coordinate. The
//! finished scores never reach memory: each vector is compared with the group's admission
//! thresholds (the current k-th best score of each query, -inf until k are held), and only the
//! lanes that pass (a handful per query once the lists fill) go to the exact insertion into a
//! sorted per-query list. Each thread keeps its own lists for its database chunks; the lists are
//! merged at the end.
//!
//! *Single queries* (and up to [`SMALL_BATCH`]) are memory-bound: the database is streamed once,
//! split into chunks across threads, one dot product per row (f16 widened in registers), with the
//! same threshold test per score.
//!
//! Ranking: higher score first, ties broken by lower id, NaN scores never returned. Missing
//! results (k > n) are id -1 with score -inf, as in FAISS.

// Index loops over small const-size register arrays are deliberate (they unroll into registers).
#![allow(clippy::needless_range_loop, clippy::too_many_arguments)]

mod hugebuf;
mod simd;
mod topk;

pub use hugebuf::HugeBuf;

use half::f16;
use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;
use simd::{Scalar, Simd};
use std::cell::RefCell;
use std::sync::atomic::{AtomicUsize, Ordering};
use topk::TopKSet;

/// Batches up to this many queries take the streaming (GEMV-like) path.
pub const SMALL_BATCH: usize = 4;

/// Which instruction set runs the kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    Avx512,
    Avx2,
    Scalar,
}

impl Isa {
    /// The best one this CPU supports.
    pub fn detect() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Isa::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
                && std::arch::is_x86_feature_detected!("f16c")
            {
                return Isa::Avx2;
            }
        }
        Isa::Scalar
    }

    /// Whether this CPU can run it.
    pub fn supported(self) -> bool {
        match self {
            Isa::Scalar => true,
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => std::arch::is_x86_feature_detected!("avx512f"),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => {
                std::arch::is_x86_feature_detected!("avx2")
                    && std::arch::is_x86_feature_detected!("fma")
                    && std::arch::is_x86_feature_detected!("f16c")
            }
            #[cfg(not(target_arch = "x86_64"))]
            _ => false,
        }
    }
}

/// Which loop runs a search.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Path {
    /// Streaming for at most [`SMALL_BATCH`] queries, tiled kernel above.
    Auto,
    /// One dot product per row (any batch size; queries taken [`SMALL_BATCH`] at a time).
    Stream,
    /// The register-tiled kernel (any batch size).
    Tiled,
}

/// Explicit choices, for tests and benchmarks; [`search_ip`] uses `Options::default()`.
#[derive(Clone, Copy, Debug)]
pub struct Options {
    pub isa: Isa,
    pub path: Path,
    /// Database rows per work item; 0 picks a size from `d`.
    pub chunk_rows: usize,
}

impl Default for Options {
    fn default() -> Self {
        Options { isa: Isa::detect(), path: Path::Auto, chunk_rows: 0 }
    }
}

/// The `k` best database vectors by inner product for each of `nq` queries.
///
/// `queries` is row-major `nq x d`, `db` row-major `n x d`. Returns `nq * k` scores (best first)
/// and ids (`-1`, score `-inf`, where fewer than k exist).
pub fn search_ip(queries: &[f32], nq: usize, db: &[f32], n: usize, d: usize, k: usize) -> (Vec<f32>, Vec<i64>) {
    search_ip_opts(queries, nq, db, n, d, k, Options::default())
}

/// As [`search_ip`] over an f16 database; scores are exact for the stored f16 values.
pub fn search_ip_f16(queries: &[f32], nq: usize, db: &[f16], n: usize, d: usize, k: usize) -> (Vec<f32>, Vec<i64>) {
    search_ip_f16_opts(queries, nq, db, n, d, k, Options::default())
}

/// [`search_ip`] with explicit options.
pub fn search_ip_opts(queries: &[f32], nq: usize, db: &[f32], n: usize, d: usize, k: usize, o: Options) -> (Vec<f32>, Vec<i64>) {
    assert!(db.len() >= n * d, "db holds {} values, n x d = {}", db.len(), n * d);
    search(queries, nq, &F32Rows { x: &db[..n * d], d }, n, d, k, o)
}

/// [`search_ip_f16`] with explicit options.
pub fn search_ip_f16_opts(queries: &[f32], nq: usize, db: &[f16], n: usize, d: usize, k: usize, o: Options) -> (Vec<f32>, Vec<i64>) {
    assert!(db.len() >= n * d, "db holds {} values, n x d = {}", db.len(), n * d);
    search(queries, nq, &F16Rows { x: db[..n * d].reinterpret_cast(), d }, n, d, k, o)
}

// ---------------------------------------------------------------------------------------------
// Database access

/// Row-major database rows, f32 or f16.
trait Rows: Sync {
    /// `S::LANES` values of row `r` from coordinate `p`, as f32.
    unsafe fn load<S: Simd>(&self, r: usize, p: usize) -> S::V;
    /// One value as f32.
    fn get(&self, r: usize, p: usize) -> f32;

    /// Row `r` as f32: borrowed, or widened into `buf` (length >= d).
    unsafe fn row<'a, S: Simd>(&'a self, r: usize, buf: &'a mut [f32]) -> &'a [f32];
}

struct F32Rows<'a> {
    x: &'a [f32],
    d: usize,
}

impl Rows for F32Rows<'_> {
    #[inline(always)]
    unsafe fn load<S: Simd>(&self, r: usize, p: usize) -> S::V {
        S::load(self.x.as_ptr().add(r * self.d + p))
    }
    #[inline(always)]
    fn get(&self, r: usize, p: usize) -> f32 {
        self.x[r * self.d + p]
    }

    #[inline(always)]
    unsafe fn row<'a, S: Simd>(&'a self, r: usize, _buf: &'a mut [f32]) -> &'a [f32] {
        &self.x[r * self.d..(r + 1) * self.d]
    }
}

struct F16Rows<'a> {
    x: &'a [u16],
    d: usize,
}

impl Rows for F16Rows<'_> {
    #[inline(always)]
    unsafe fn load<S: Simd>(&self, r: usize, p: usize) -> S::V {
        S::load_f16(self.x.as_ptr().add(r * self.d + p))
    }
    #[inline(always)]
    fn get(&self, r: usize, p: usize) -> f32 {
        f16::from_bits(self.x[r * self.d + p]).to_f32()
    }

    #[inline(always)]
    unsafe fn row<'a, S: Simd>(&'a self, r: usize, buf: &'a mut [f32]) -> &'a [f32] {
        let d = self.d;
        let src = self.x.as_ptr().add(r * d);
        let l = S::LANES;
        let full = d - d % l;
        let mut p = 0;
        while p < full {
            S::store(buf.as_mut_ptr().add(p), S::load_f16(src.add(p)));
            p += l;
        }
        for p in full..d {
            buf[p] = f16::from_bits(*src.add(p)).to_f32();
        }
        &buf[..d]
    }
}

// ---------------------------------------------------------------------------------------------
// Scratch memory, reused across calls so that large searches do not page-fault on fresh buffers.

/// 64-byte aligned f32 storage.
#[derive(Clone, Copy)]
#[repr(C, align(64))]
struct Line([f32; 16]);

#[derive(Default)]
struct Buf(Vec<Line>);

impl Buf {
    /// At least `len` f32 (contents unspecified).
    fn get(&mut self, len: usize) -> &mut [f32] {
        let lines = len.div_ceil(16);
        if self.0.len() < lines {
            self.0.resize(lines, Line([0.0; 16]));
        }
        // SAFETY: Line is 16 f32 with no padding.
        unsafe { std::slice::from_raw_parts_mut(self.0.as_mut_ptr() as *mut f32, len) }
    }
}

thread_local! {
    /// Packed database tiles (worker threads).
    static TILE_BUF: RefCell<Buf> = RefCell::new(Buf::default());
    /// Packed queries (calling thread).
    static QUERY_BUF: RefCell<Buf> = RefCell::new(Buf::default());
}

/// Runs `f` with a thread-local buffer taken out of its slot (so a nested use on the same thread,
/// e.g. through rayon work stealing, gets a fresh one instead of a borrow panic).
fn with_buf<R>(key: &'static std::thread::LocalKey<RefCell<Buf>>, f: impl FnOnce(&mut Buf) -> R) -> R {
    let mut b = key.with(|c| std::mem::take(&mut *c.borrow_mut()));
    let r = f(&mut b);
    key.with(|c| {
        let mut slot = c.borrow_mut();
        if slot.0.len() < b.0.len() {
            *slot = b;
        }
    });
    r
}

// ---------------------------------------------------------------------------------------------
// Driver

fn search<R: Rows>(queries: &[f32], nq: usize, db: &R, n: usize, d: usize, k: usize, o: Options) -> (Vec<f32>, Vec<i64>) {
    assert!(queries.len() >= nq * d, "queries hold {} values, nq x d = {}", queries.len(), nq * d);
    assert!(n < u32::MAX as usize, "at most 2^32 - 2 database vectors");
    assert!(o.isa.supported(), "{:?} is not supported by this CPU", o.isa);
    if nq == 0 || k == 0 || n == 0 {
        return TopKSet::merge_into_output(&[], nq, k);
    }
    let queries = &queries[..nq * d];
    let tiled = match o.path {
        Path::Auto => nq > SMALL_BATCH,
        Path::Stream => false,
        Path::Tiled => true,
    };
    let threads = rayon::current_num_threads().max(1);
    let parts = if tiled {
        match o.isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => tiled_search::<simd::Avx512, R>(queries, nq, db, n, d, k, threads, o, 12, 2, avx512::tiled),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => tiled_search::<simd::Avx2, R>(queries, nq, db, n, d, k, threads, o, 6, 2, avx2::tiled),
            _ => tiled_search::<Scalar, R>(queries, nq, db, n, d, k, threads, o, 4, 1, scalar_tiled),
        }
    } else {
        match o.isa {
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 => stream_search(queries, nq, db, n, d, k, threads, o, avx512::stream),
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => stream_search(queries, nq, db, n, d, k, threads, o, avx2::stream),
            _ => stream_search(queries, nq, db, n, d, k, threads, o, scalar_stream),
        }
    };
    TopKSet::merge_into_output(&parts, nq, k)
}

/// Splits `n` rows into `chunk`-row work items taken from a shared counter by `threads` workers.
fn run_workers(n: usize, chunk: usize, threads: usize, work: impl Fn(&AtomicUsize, usize) -> TopKSet + Sync) -> Vec<TopKSet> {
    let nchunks = n.div_ceil(chunk);
    let next = AtomicUsize::new(0);
    let t = threads.min(nchunks).max(1);
    if t == 1 {
        return vec![work(&next, nchunks)];
    }
    (0..t).into_par_iter().map(|_| work(&next, nchunks)).collect()
}

/// Query groups of the tiled kernel: (first query, vectors per group), `W = nv_max * lanes`
/// queries each, the last one narrowed to the vectors it needs.
fn query_groups(nq: usize, lanes: usize, nv_max: usize) -> Vec<(usize, usize)> {
    let w = lanes * nv_max;
    (0..nq).step_by(w).map(|q0| (q0, (nq - q0).min(w).div_ceil(lanes))).collect()
}

/// Packs queries group by group, `[d][nv * lanes]` per group, zero-padded.
fn pack_queries(queries: &[f32], nq: usize, d: usize, groups: &[(usize, usize)], lanes: usize, out: &mut [f32]) {
    let mut off = 0;
    for &(q0, nv) in groups {
        let w = nv * lanes;
        let g = &mut out[off..off + d * w];
        g.fill(0.0);
        for j in 0..w.min(nq - q0) {
            let q = &queries[(q0 + j) * d..(q0 + j + 1) * d];
            for (p, &v) in q.iter().enumerate() {
                g[p * w + j] = v;
            }
        }
        off += d * w;
    }
}

/// What a tiled worker needs.
struct TiledJob<'a, R> {
    db: &'a R,
    n: usize,
    d: usize,
    nq: usize,
    k: usize,
    chunk: usize,
    groups: &'a [(usize, usize)],
    packed_q: &'a [f32],
    thr_len: usize,
}

type TiledFn<R> = unsafe fn(&TiledJob<'_, R>, &AtomicUsize, usize) -> TopKSet;

#[allow(clippy::too_many_arguments)]
fn tiled_search<S: Simd, R: Rows>(
    queries: &[f32],
    nq: usize,
    db: &R,
    n: usize,
    d: usize,
    k: usize,
    threads: usize,
    o: Options,
    mr: usize,
    nv_max: usize,
    kernel: TiledFn<R>,
) -> Vec<TopKSet> {
    let lanes = S::LANES;
    let groups = query_groups(nq, lanes, nv_max);
    let packed_len: usize = groups.iter().map(|&(_, nv)| nv * lanes * d).sum();
    // A chunk of about 256 KiB of f32 (L2-resident while every query group sweeps it), a
    // multiple of the tile height, and small enough that every thread gets several.
    let chunk = if o.chunk_rows > 0 {
        o.chunk_rows.div_ceil(mr) * mr
    } else {
        let by_cache = ((1usize << 16) / d.max(1)).max(mr) / mr * mr;
        let by_balance = n.div_ceil(8 * threads).div_ceil(mr) * mr;
        by_cache.min(by_balance).max(mr)
    };
    with_buf(&QUERY_BUF, |qb| {
        let packed_q = qb.get(packed_len);
        pack_queries(queries, nq, d, &groups, lanes, packed_q);
        let job = TiledJob { db, n, d, nq, k, chunk, groups: &groups, packed_q, thr_len: nq.div_ceil(lanes * nv_max) * lanes * nv_max };
        // SAFETY: `o.isa.supported()` was checked by `search`.
        run_workers(n, chunk, threads, |next, nchunks| unsafe { kernel(&job, next, nchunks) })
    })
}

type StreamFn<R> = unsafe fn(&StreamJob<'_, R>, &AtomicUsize, usize) -> TopKSet;

/// What a streaming worker needs.
struct StreamJob<'a, R> {
    db: &'a R,
    n: usize,
    d: usize,
    nq: usize,
    k: usize,
    chunk: usize,
    queries: &'a [f32],
}

#[allow(clippy::too_many_arguments)]
fn stream_search<R: Rows>(queries: &[f32], nq: usize, db: &R, n: usize, d: usize, k: usize, threads: usize, o: Options, kernel: StreamFn<R>) -> Vec<TopKSet> {
    // About 512 KiB of f32 per work item (L2-resident when several query groups reread it).
    let chunk = if o.chunk_rows > 0 {
        o.chunk_rows
    } else {
        let by_cache = ((1usize << 17) / d.max(1)).max(16);
        let by_balance = n.div_ceil(8 * threads).max(16);
        by_cache.min(by_balance)
    };
    let job = StreamJob { db, n, d, nq, k, chunk, queries };
    // SAFETY: `o.isa.supported()` was checked by `search`.
    run_workers(n, chunk, threads, |next, nchunks| unsafe { kernel(&job, next, nchunks) })
}

// ---------------------------------------------------------------------------------------------
// Tiled kernel

/// `MR x (NV * LANES)` scores: database rows of one packed tile (`[d][MR]`) against one packed
/// query group (`[d][NV * LANES]`), accumulated in registers over all `d` coordinates.
#[inline(always)]
unsafe fn tile<S: Simd, const MR: usize, const NV: usize>(xt: *const f32, qg: *const f32, d: usize) -> [[S::V; NV]; MR] {
    let mut acc = [[S::zero(); NV]; MR];
    let mut x = xt;
    let mut q = qg;
    for _ in 0..d {
        let qv: [S::V; NV] = std::array::from_fn(|v| S::load(q.add(v * S::LANES)));
        for row in acc.iter_mut() {
            let b = S::splat(x);
            for v in 0..NV {
                row[v] = S::fma(b, qv[v], row[v]);
            }
            x = x.add(1);
        }
        q = q.add(NV * S::LANES);
    }
    acc
}

/// The lanes of a tile that passed the threshold test: exact insertion, rows in id order.
/// `scores` holds the tile row-major (`w` lanes per row), `masks` the passing lanes per row.
#[cold]
#[inline(never)]
fn admit(scores: &[f32], masks: &[u64], w: usize, id0: usize, q0: usize, tk: &mut TopKSet) {
    for (r, &m) in masks.iter().enumerate() {
        let mut bits = m;
        while bits != 0 {
            let j = bits.trailing_zeros() as usize;
            bits &= bits - 1;
            let q = q0 + j;
            let s = scores[r * w + j];
            if q < tk.nq && s >= tk.thr[q] {
                tk.push(q, s, (id0 + r) as u32);
            }
        }
    }
}

/// Largest tile the admission buffer holds: rows x lanes.
const MAX_MR: usize = 16;
const MAX_W: usize = 64;

/// Sweeps one query group over `ntiles` packed tiles holding `nrows` valid rows from `id0`.
#[inline(always)]
unsafe fn sweep_group<S: Simd, const MR: usize, const NV: usize>(xt: &[f32], ntiles: usize, nrows: usize, id0: usize, d: usize, qg: *const f32, q0: usize, tk: &mut TopKSet) {
    const { assert!(MR <= MAX_MR) };
    let w = NV * S::LANES;
    assert!(w <= MAX_W);
    // Spill space for a tile that has passing lanes (never read before written).
    let mut spill = std::mem::MaybeUninit::<[f32; MAX_MR * MAX_W]>::uninit();
    let buf = spill.as_mut_ptr() as *mut f32;
    for t in 0..ntiles {
        let acc = tile::<S, MR, NV>(xt.as_ptr().add(t * d * MR), qg, d);
        let thr = tk.thr.as_ptr().add(q0);
        let tv: [S::V; NV] = std::array::from_fn(|v| S::load(thr.add(v * S::LANES)));
        // One compare per vector, OR-ed; the scores are also written out (cheap, and it keeps
        // the accumulators out of the rare path so they stay in registers in the product loop).
        let mut any = 0u64;
        for r in 0..MR {
            for v in 0..NV {
                S::store(buf.add(r * w + v * S::LANES), acc[r][v]);
                any |= S::ge_mask(acc[r][v], tv[v]);
            }
        }
        if any != 0 {
            // Rare: per-row lane masks from the written scores (zero-padded rows never pass).
            let valid = (nrows - t * MR).min(MR);
            let mut masks = [0u64; MAX_MR];
            for (r, m) in masks.iter_mut().enumerate().take(valid) {
                for v in 0..NV {
                    *m |= S::ge_mask(S::load(buf.add(r * w + v * S::LANES)), tv[v]) << (v * S::LANES);
                }
            }
            admit(std::slice::from_raw_parts(buf, valid * w), &masks[..valid], w, id0 + t * MR, q0, tk);
        }
    }
}

/// Packs database rows `r0..r1` into tiles of `MR` rows, `[d][MR]` each, zero-padding the last.
/// Rows go four at a time through 4x4 register transposes where the instruction set has them.
/// `rowbuf` holds four widened rows (f16 databases).
#[inline(always)]
unsafe fn pack_tiles<S: Simd, R: Rows, const MR: usize>(db: &R, r0: usize, r1: usize, d: usize, out: &mut [f32], rowbuf: &mut [f32]) -> usize {
    let ntiles = (r1 - r0).div_ceil(MR);
    let (b0, rest) = rowbuf.split_at_mut(d);
    let (b1, rest) = rest.split_at_mut(d);
    let (b2, b3) = rest.split_at_mut(d);
    for t in 0..ntiles {
        let dst = out[t * d * MR..(t + 1) * d * MR].as_mut_ptr();
        let mut r = 0;
        while r + 4 <= MR && r0 + t * MR + r + 4 <= r1 {
            let row = r0 + t * MR + r;
            let rows = [db.row::<S>(row, b0).as_ptr(), db.row::<S>(row + 1, b1).as_ptr(), db.row::<S>(row + 2, b2).as_ptr(), db.row::<S>(row + 3, b3).as_ptr()];
            transpose4_into(rows, d, dst.add(r), MR);
            r += 4;
        }
        for r in r..MR {
            let row = r0 + t * MR + r;
            if row < r1 {
                let src = db.row::<S>(row, b0);
                for (p, &v) in src.iter().enumerate() {
                    *dst.add(p * MR + r) = v;
                }
            } else {
                for p in 0..d {
                    *dst.add(p * MR + r) = 0.0;
                }
            }
        }
    }
    ntiles
}

/// Writes `rows[j][p]` to `dst[p * stride + j]` for j < 4, p < d.
#[inline(always)]
unsafe fn transpose4_into(rows: [*const f32; 4], d: usize, dst: *mut f32, stride: usize) {
    let mut p = 0;
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::*;
        // SSE only (baseline on x86-64), so no target feature is needed here.
        while p + 4 <= d {
            let a = _mm_loadu_ps(rows[0].add(p));
            let b = _mm_loadu_ps(rows[1].add(p));
            let c = _mm_loadu_ps(rows[2].add(p));
            let e = _mm_loadu_ps(rows[3].add(p));
            let ab_lo = _mm_unpacklo_ps(a, b); // a0 b0 a1 b1
            let ab_hi = _mm_unpackhi_ps(a, b); // a2 b2 a3 b3
            let ce_lo = _mm_unpacklo_ps(c, e);
            let ce_hi = _mm_unpackhi_ps(c, e);
            _mm_storeu_ps(dst.add(p * stride), _mm_movelh_ps(ab_lo, ce_lo));
            _mm_storeu_ps(dst.add((p + 1) * stride), _mm_movehl_ps(ce_lo, ab_lo));
            _mm_storeu_ps(dst.add((p + 2) * stride), _mm_movelh_ps(ab_hi, ce_hi));
            _mm_storeu_ps(dst.add((p + 3) * stride), _mm_movehl_ps(ce_hi, ab_hi));
            p += 4;
        }
    }
    for p in p..d {
        for (j, row) in rows.iter().enumerate() {
            *dst.add(p * stride + j) = *row.add(p);
        }
    }
}

/// One tiled worker: takes chunks until none are left. `xt` holds a packed chunk, `rowbuf` one
/// widened row.
#[inline(always)]
unsafe fn tiled_worker<S: Simd, R: Rows, const MR: usize, const NVMAX: usize>(job: &TiledJob<'_, R>, next: &AtomicUsize, nchunks: usize, xt: &mut [f32], rowbuf: &mut [f32]) -> TopKSet {
    let d = job.d;
    let mut tk = TopKSet::new(job.nq, job.k, job.thr_len);
    loop {
        let c = next.fetch_add(1, Ordering::Relaxed);
        if c >= nchunks {
            break;
        }
        let r0 = c * job.chunk;
        let r1 = (r0 + job.chunk).min(job.n);
        let ntiles = pack_tiles::<S, R, MR>(job.db, r0, r1, d, xt, rowbuf);
        let mut off = 0;
        for &(q0, nv) in job.groups {
            let qg = job.packed_q.as_ptr().add(off);
            match nv {
                1 => sweep_group::<S, MR, 1>(xt, ntiles, r1 - r0, r0, d, qg, q0, &mut tk),
                2 if NVMAX >= 2 => sweep_group::<S, MR, 2>(xt, ntiles, r1 - r0, r0, d, qg, q0, &mut tk),
                3 if NVMAX >= 3 => sweep_group::<S, MR, 3>(xt, ntiles, r1 - r0, r0, d, qg, q0, &mut tk),
                4 if NVMAX >= 4 => sweep_group::<S, MR, 4>(xt, ntiles, r1 - r0, r0, d, qg, q0, &mut tk),
                _ => unreachable!("query group of {nv} vectors"),
            }
            off += nv * S::LANES * d;
        }
    }
    tk
}

/// Scratch for one tiled worker, then the worker itself (`f` is the per-ISA entry point).
fn tiled_scratch<R: Rows>(job: &TiledJob<'_, R>, mr: usize, f: impl FnOnce(&mut [f32], &mut [f32]) -> TopKSet) -> TopKSet {
    let mut rowbuf = vec![0.0f32; 4 * job.d + 64];
    with_buf(&TILE_BUF, |tb| f(tb.get(job.chunk.div_ceil(mr) * mr * job.d), &mut rowbuf))
}

// ---------------------------------------------------------------------------------------------
// Streaming kernel (small batches)

/// Scores of row `r` against `NQ` queries (row-major from `q`), `U` accumulators per query so
/// that the FMA latency chains overlap. One row at a time: the database is read as a single
/// sequential stream, which the hardware prefetchers follow (interleaving several rows, or
/// software prefetching, measured 2-3x slower here).
#[inline(always)]
unsafe fn row_dots<S: Simd, R: Rows, const NQ: usize, const U: usize>(db: &R, r: usize, q: *const f32, d: usize) -> [f32; NQ] {
    let l = S::LANES;
    let mut acc = [[S::zero(); U]; NQ];
    let mut p = 0;
    while p + U * l <= d {
        for u in 0..U {
            let x = db.load::<S>(r, p + u * l);
            for i in 0..NQ {
                acc[i][u] = S::fma(S::load(q.add(i * d + p + u * l)), x, acc[i][u]);
            }
        }
        p += U * l;
    }
    while p + l <= d {
        let x = db.load::<S>(r, p);
        for i in 0..NQ {
            acc[i][0] = S::fma(S::load(q.add(i * d + p)), x, acc[i][0]);
        }
        p += l;
    }
    let mut out = [0.0f32; NQ];
    for i in 0..NQ {
        let mut s = 0.0;
        for u in 0..U {
            s += S::hsum(acc[i][u]);
        }
        for p in p..d {
            s += *q.add(i * d + p) * db.get(r, p);
        }
        out[i] = s;
    }
    out
}

#[inline(always)]
unsafe fn stream_rows<S: Simd, R: Rows, const NQ: usize, const U: usize>(db: &R, r0: usize, r1: usize, d: usize, q: *const f32, q0: usize, tk: &mut TopKSet) {
    for r in r0..r1 {
        let s = row_dots::<S, R, NQ, U>(db, r, q, d);
        for i in 0..NQ {
            if s[i] >= *tk.thr.get_unchecked(q0 + i) {
                tk.push(q0 + i, s[i], r as u32);
            }
        }
    }
}

#[inline(always)]
unsafe fn stream_worker<S: Simd, R: Rows>(job: &StreamJob<'_, R>, next: &AtomicUsize, nchunks: usize) -> TopKSet {
    let d = job.d;
    let mut tk = TopKSet::new(job.nq, job.k, job.nq);
    loop {
        let c = next.fetch_add(1, Ordering::Relaxed);
        if c >= nchunks {
            break;
        }
        let r0 = c * job.chunk;
        let r1 = (r0 + job.chunk).min(job.n);
        let mut q0 = 0;
        while q0 < job.nq {
            let m = (job.nq - q0).min(SMALL_BATCH);
            let q = job.queries.as_ptr().add(q0 * d);
            match m {
                1 => stream_rows::<S, R, 1, 4>(job.db, r0, r1, d, q, q0, &mut tk),
                2 => stream_rows::<S, R, 2, 2>(job.db, r0, r1, d, q, q0, &mut tk),
                3 => stream_rows::<S, R, 3, 2>(job.db, r0, r1, d, q, q0, &mut tk),
                _ => stream_rows::<S, R, 4, 2>(job.db, r0, r1, d, q, q0, &mut tk),
            }
            q0 += m;
        }
    }
    tk
}

// ---------------------------------------------------------------------------------------------
// Entry points per instruction set

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::*;
    #[target_feature(enable = "avx512f")]
    unsafe fn tiled_inner<R: Rows>(job: &TiledJob<'_, R>, next: &AtomicUsize, nchunks: usize, xt: &mut [f32], rowbuf: &mut [f32]) -> TopKSet {
        tiled_worker::<simd::Avx512, R, 12, 2>(job, next, nchunks, xt, rowbuf)
    }
    pub(super) unsafe fn tiled<R: Rows>(job: &TiledJob<'_, R>, next: &AtomicUsize, nchunks: usize) -> TopKSet {
        tiled_scratch(job, 12, |xt, rb| unsafe { tiled_inner(job, next, nchunks, xt, rb) })
    }
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn stream<R: Rows>(job: &StreamJob<'_, R>, next: &AtomicUsize, nchunks: usize) -> TopKSet {
        stream_worker::<simd::Avx512, R>(job, next, nchunks)
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;
    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn tiled_inner<R: Rows>(job: &TiledJob<'_, R>, next: &AtomicUsize, nchunks: usize, xt: &mut [f32], rowbuf: &mut [f32]) -> TopKSet {
        tiled_worker::<simd::Avx2, R, 6, 2>(job, next, nchunks, xt, rowbuf)
    }
    pub(super) unsafe fn tiled<R: Rows>(job: &TiledJob<'_, R>, next: &AtomicUsize, nchunks: usize) -> TopKSet {
        tiled_scratch(job, 6, |xt, rb| unsafe { tiled_inner(job, next, nchunks, xt, rb) })
    }
    #[target_feature(enable = "avx2,fma,f16c")]
    pub(super) unsafe fn stream<R: Rows>(job: &StreamJob<'_, R>, next: &AtomicUsize, nchunks: usize) -> TopKSet {
        stream_worker::<simd::Avx2, R>(job, next, nchunks)
    }
}

unsafe fn scalar_tiled<R: Rows>(job: &TiledJob<'_, R>, next: &AtomicUsize, nchunks: usize) -> TopKSet {
    tiled_scratch(job, 4, |xt, rb| unsafe { tiled_worker::<Scalar, R, 4, 1>(job, next, nchunks, xt, rb) })
}

unsafe fn scalar_stream<R: Rows>(job: &StreamJob<'_, R>, next: &AtomicUsize, nchunks: usize) -> TopKSet {
    stream_worker::<Scalar, R>(job, next, nchunks)
}
