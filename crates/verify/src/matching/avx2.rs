//! The int8 matching kernel for CPUs with AVX2 but without AVX-512 VNNI (most AMD EPYC before
//! Zen 4, many Intel desktops and laptops). There is no `vpdpbusd` here, so each group of 4
//! dimensions takes `vpsignb` + `vpmaddubsw` + `vpmaddwd`: the query's absolute codes (unsigned)
//! times the database codes carrying the query's sign, summed in pairs to i16 (at most
//! 2 * 127 * 127, so never saturating) and then to i32. The products are exact, so this kernel
//! returns the same similarities as the AVX-512 one.
//!
//! Blocks of 4 database rows x one query panel (16 lanes, two 8-lane halves) keep 8 i32
//! accumulators in registers; each block is folded on the spot into the matcher's running
//! state (per query the best and second-best similarity and the best database index, per
//! database vector the best query), as the AVX-512 kernel does.

use super::{Int8Db, PackedQuery, Top2, LANES};
use std::arch::x86_64::*;

/// Database rows per register block.
const ROWS: usize = 4;

/// 4 database rows (`x`: rows of `g4 * 4` codes) times one query panel (`p`: `g4` groups of
/// 16 lanes x 4 bytes, stored as code + 128): the 4 x 16 exact i32 inner products.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn dot_block(x: *const i8, g4: usize, p: *const u8) -> [[__m256i; 2]; ROWS] {
    let z = _mm256_setzero_si256();
    let (mut a00, mut a01, mut a10, mut a11, mut a20, mut a21, mut a30, mut a31) = (z, z, z, z, z, z, z, z);
    let ones = _mm256_set1_epi16(1);
    let flip = _mm256_set1_epi8(-128);
    let xr = x as *const i32;
    for g in 0..g4 {
        // code + 128 as u8, xor 0x80, is the code as i8 (codes lie in -127..=127).
        let q0 = _mm256_xor_si256(_mm256_loadu_si256(p.add(g * 64) as *const _), flip);
        let q1 = _mm256_xor_si256(_mm256_loadu_si256(p.add(g * 64 + 32) as *const _), flip);
        let (m0, m1) = (_mm256_abs_epi8(q0), _mm256_abs_epi8(q1));
        macro_rules! row {
            ($r:expr, $a0:ident, $a1:ident) => {
                let xv = _mm256_set1_epi32(std::ptr::read_unaligned(xr.add($r * g4 + g)));
                let t0 = _mm256_maddubs_epi16(m0, _mm256_sign_epi8(xv, q0));
                let t1 = _mm256_maddubs_epi16(m1, _mm256_sign_epi8(xv, q1));
                $a0 = _mm256_add_epi32($a0, _mm256_madd_epi16(t0, ones));
                $a1 = _mm256_add_epi32($a1, _mm256_madd_epi16(t1, ones));
            };
        }
        row!(0, a00, a01);
        row!(1, a10, a11);
        row!(2, a20, a21);
        row!(3, a30, a31);
    }
    [[a00, a01], [a10, a11], [a20, a21], [a30, a31]]
}

/// The fused int8 kernel: `sim = acc * scale_q * scale_j` over exact i32 products.
///
/// # Safety
/// The CPU must have AVX2; `q` and `db` must have the same padded dimension (their
/// constructors give the buffers the sizes this reads).
#[target_feature(enable = "avx2")]
pub(super) unsafe fn top2_i8(q: &PackedQuery, db: &Int8Db, out: &mut Top2) {
    let (nd, dp) = (db.n, db.dp);
    let g4 = dp / 4;
    let mut pad = vec![0i8; ROWS * dp];
    let pan = q.panels_u8.as_ptr();
    let qsc = q.scales.as_ptr();
    let neg = _mm256_set1_ps(f32::NEG_INFINITY);
    let lane_ids = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    let qb = out.q_best.as_mut_ptr();
    let qs = out.q_second.as_mut_ptr();
    let qa = out.q_arg.as_mut_ptr() as *mut i32;
    // Panels used: the query count rounded up to 16 (PackedQuery pads to an even count).
    let n_panels = q.n.div_ceil(LANES);
    for j0 in (0..nd).step_by(ROWS) {
        let rows = ROWS.min(nd - j0);
        let x = super::block_rows(&db.codes, j0, rows, ROWS, dp, &mut pad);
        let mut sc = [_mm256_setzero_ps(); ROWS];
        for (r, s) in sc.iter_mut().enumerate().take(rows) {
            *s = _mm256_set1_ps(db.scales[j0 + r]);
        }
        // Database side: per row and half, the lane-wise best similarity and its query.
        let mut best = [[neg; 2]; ROWS];
        let mut arg = [[_mm256_setzero_si256(); 2]; ROWS];
        for p in 0..n_panels {
            let ai = dot_block(x, g4, pan.add(p * dp * LANES));
            let valid = q.n.saturating_sub(p * LANES).min(LANES);
            for c in 0..2 {
                let off = p * LANES + c * 8;
                let n_valid = valid.saturating_sub(c * 8).min(8) as i32;
                if n_valid == 0 {
                    continue;
                }
                // Lanes past the last query never win.
                let live = _mm256_castsi256_ps(_mm256_cmpgt_epi32(_mm256_set1_epi32(n_valid), lane_ids));
                let s_q = _mm256_loadu_ps(qsc.add(off));
                let mut b = _mm256_loadu_ps(qb.add(off));
                let mut s = _mm256_loadu_ps(qs.add(off));
                let mut a = _mm256_loadu_si256(qa.add(off) as *const _);
                let ids = _mm256_add_epi32(lane_ids, _mm256_set1_epi32(off as i32));
                for r in 0..rows {
                    let v = _mm256_mul_ps(_mm256_cvtepi32_ps(ai[r][c]), _mm256_mul_ps(s_q, sc[r]));
                    let v = _mm256_blendv_ps(neg, v, live);
                    // Query side, rows in order so ties keep the earlier database index.
                    let gt = _mm256_cmp_ps::<_CMP_GT_OQ>(v, b);
                    s = _mm256_blendv_ps(_mm256_max_ps(s, v), b, gt);
                    b = _mm256_blendv_ps(b, v, gt);
                    a = _mm256_blendv_epi8(a, _mm256_set1_epi32((j0 + r) as i32), _mm256_castps_si256(gt));
                    // Database side.
                    let gd = _mm256_cmp_ps::<_CMP_GT_OQ>(v, best[r][c]);
                    best[r][c] = _mm256_blendv_ps(best[r][c], v, gd);
                    arg[r][c] = _mm256_blendv_epi8(arg[r][c], ids, _mm256_castps_si256(gd));
                }
                _mm256_storeu_ps(qb.add(off), b);
                _mm256_storeu_ps(qs.add(off), s);
                _mm256_storeu_si256(qa.add(off) as *mut _, a);
            }
        }
        // Merge the lanes of each row.
        for r in 0..rows {
            let mut vb = [0.0f32; 16];
            let mut va = [0i32; 16];
            for c in 0..2 {
                _mm256_storeu_ps(vb.as_mut_ptr().add(c * 8), best[r][c]);
                _mm256_storeu_si256(va.as_mut_ptr().add(c * 8) as *mut _, arg[r][c]);
            }
            out.set_db_best(j0 + r, &vb, &va);
        }
    }
}
