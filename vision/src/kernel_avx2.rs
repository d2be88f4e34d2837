//! AVX2 + FMA implementation of [`crate::kernel::accumulate_scalar`]'s sums, eight pixels at a
//! time in `f32`, each row's sums added into `f64`.
//!
//! This is the crate's only `unsafe` code (the workspace otherwise forbids it): the
//! `#[target_feature]` function is called only after `is_x86_feature_detected!` has confirmed
//! AVX2 and FMA, and every memory access is to a slice element whose index is checked (pixel
//! loads read 8 columns only where the row has them, else go through a copy; table loads use
//! indices clamped to the table in the vector code so that they are read unchecked).
#![allow(unsafe_code)]

use std::arch::x86_64::*;

use crate::fit3d::FrameTable;
use crate::kernel::{Disc, NSUMS};

/// The sums, or `None` when this CPU lacks AVX2 or FMA.
pub fn accumulate(disc: &Disc, table: &FrameTable) -> Option<[f64; NSUMS]> {
    if !(is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma")) {
        return None;
    }
    if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512vl") {
        // SAFETY: the CPU supports the target features of `sums_avx512` (checked above).
        Some(unsafe { sums_avx512(disc, table) })
    } else {
        // SAFETY: the CPU supports the target features of `sums_avx2` (checked above).
        Some(unsafe { sums_avx2(disc, table) })
    }
}

// The same body compiled twice: for AVX2 + FMA, and with AVX-512VL as well, whose 32 vector
// registers leave more room beside the 16 row sums.
macro_rules! sums_body {
    ($disc:ident, $table:ident) => {{
        let disc: &Disc = $disc;
        let table: &FrameTable = $table;
        let (a0, b0) = table.model;
        let width = disc.frame.width;
        let pixels = &disc.frame.pixels[..];
        let entries = &table.entries[..];
        let last_entry = (entries.len() - 1) as i32;
        let r2_max = (disc.r_max * disc.r_max) as f32;
        let lane = _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0);
        let va0 = _mm256_set1_ps(a0 as f32);
        let vb0 = _mm256_set1_ps(b0 as f32);
        let vr2 = _mm256_set1_ps(r2_max);
        let vinv = _mm256_set1_ps(table.inv_step as f32);
        let mut total = [_mm256_setzero_pd(); NSUMS];
        let mut tmp: [u16; 8];
        let mut jj = [0i32; 8];
        for row in (disc.rows.0..=disc.rows.1).step_by(disc.row_step) {
            let Some((c0, c1, dy)) = disc.span(row) else {
                continue;
            };
            let line = &pixels[row * width..(row + 1) * width];
            let vdy = _mm256_set1_ps(dy as f32);
            let vdy2 = _mm256_set1_ps((dy * dy) as f32);
            let mut acc = [_mm256_setzero_ps(); NSUMS];
            let mut col = c0;
            while col <= c1 {
                let n = (c1 + 1 - col).min(8);
                // Eight pixels as f32 (a copy where the row has fewer than eight left).
                let src: &[u16] = if col + 8 <= width {
                    &line[col..col + 8]
                } else {
                    tmp = [0; 8];
                    tmp[..width - col].copy_from_slice(&line[col..width]);
                    &tmp
                };
                // SAFETY: `src` holds eight u16, the 16 bytes read.
                let raw = unsafe { _mm_loadu_si128(src.as_ptr() as *const __m128i) };
                let v = _mm256_cvtepi32_ps(_mm256_cvtepu16_epi32(raw));
                let dx = _mm256_add_ps(_mm256_set1_ps((col as f64 - disc.cx) as f32), lane);
                let r2 = _mm256_fmadd_ps(dx, dx, vdy2);
                // Inside the disc and this row's span.
                let inside = _mm256_and_ps(
                    _mm256_cmp_ps::<_CMP_LT_OQ>(r2, vr2),
                    _mm256_cmp_ps::<_CMP_LT_OQ>(lane, _mm256_set1_ps(n as f32)),
                );
                let st = _mm256_mul_ps(_mm256_sqrt_ps(_mm256_min_ps(r2, vr2)), vinv);
                let j = _mm256_max_epi32(
                    _mm256_min_epi32(_mm256_cvttps_epi32(st), _mm256_set1_epi32(last_entry)),
                    _mm256_setzero_si256(),
                );
                let u = _mm256_sub_ps(st, _mm256_cvtepi32_ps(j));
                // SAFETY: `jj` holds eight i32, the 32 bytes written.
                unsafe { _mm256_storeu_si256(jj.as_mut_ptr() as *mut __m256i, j) };
                // Gather the eight entries as the halves of eight registers and transpose: pair k
                // holds entry elements 0-3 (half 0) or 4-7 (half 1) of lanes k and k + 4.
                macro_rules! pair {
                    ($k:expr, $half:expr) => {{
                        // SAFETY: the indices were clamped to 0..=last_entry in `j` above, and
                        // each half holds four of an entry's eight f32.
                        unsafe {
                            let lo = &entries.get_unchecked(jj[$k] as usize)[4 * $half..];
                            let hi = &entries.get_unchecked(jj[$k + 4] as usize)[4 * $half..];
                            _mm256_insertf128_ps::<1>(
                                _mm256_castps128_ps256(_mm_loadu_ps(lo.as_ptr())),
                                _mm_loadu_ps(hi.as_ptr()),
                            )
                        }
                    }};
                }
                let (p0, p1, p2, p3) = (pair!(0, 0), pair!(1, 0), pair!(2, 0), pair!(3, 0));
                let (p4, p5, p6, p7) = (pair!(0, 1), pair!(1, 1), pair!(2, 1), pair!(3, 1));
                let [t0, dt, q0, dq] = transpose4(p0, p1, p2, p3);
                let [w0, dw, z0, dz] = transpose4(p4, p5, p6, p7);
                let t = _mm256_fmadd_ps(u, dt, t0);
                let q = _mm256_fmadd_ps(u, dq, q0);
                let w = _mm256_and_ps(_mm256_fmadd_ps(u, dw, w0), inside);
                let tz = _mm256_fmadd_ps(u, dz, z0);
                let d = _mm256_sub_ps(v, vb0);
                let err = _mm256_fnmadd_ps(va0, t, d);
                let gx = _mm256_mul_ps(q, dx);
                let gy = _mm256_mul_ps(q, vdy);
                // Constant indices, so that the sums stay in registers.
                let (wt, wz) = (_mm256_mul_ps(w, t), _mm256_mul_ps(w, tz));
                let (wgx, wgy) = (_mm256_mul_ps(w, gx), _mm256_mul_ps(w, gy));
                let we = _mm256_mul_ps(w, err);
                let wd = _mm256_mul_ps(w, d);
                acc[0] = _mm256_fmadd_ps(wt, t, acc[0]);
                acc[1] = _mm256_add_ps(wt, acc[1]);
                acc[2] = _mm256_fmadd_ps(wt, tz, acc[2]);
                acc[3] = _mm256_add_ps(w, acc[3]);
                acc[4] = _mm256_add_ps(wz, acc[4]);
                acc[5] = _mm256_fmadd_ps(wz, tz, acc[5]);
                acc[6] = _mm256_fmadd_ps(wgx, gx, acc[6]);
                acc[7] = _mm256_fmadd_ps(wgy, gy, acc[7]);
                acc[8] = _mm256_fmadd_ps(wt, err, acc[8]);
                acc[9] = _mm256_add_ps(we, acc[9]);
                acc[10] = _mm256_fmadd_ps(wgx, err, acc[10]);
                acc[11] = _mm256_fmadd_ps(wgy, err, acc[11]);
                acc[12] = _mm256_fmadd_ps(wz, err, acc[12]);
                acc[13] = _mm256_fmadd_ps(we, err, acc[13]);
                acc[14] = _mm256_add_ps(wd, acc[14]);
                acc[15] = _mm256_fmadd_ps(wd, d, acc[15]);
                col += 8;
            }
            for (tot, a) in total.iter_mut().zip(&acc) {
                let lo = _mm256_cvtps_pd(_mm256_castps256_ps128(*a));
                let hi = _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(*a));
                *tot = _mm256_add_pd(*tot, _mm256_add_pd(lo, hi));
            }
        }
        let mut out = [0.0f64; NSUMS];
        for (o, t) in out.iter_mut().zip(&total) {
            let mut l = [0.0f64; 4];
            // SAFETY: `l` holds four f64, the 32 bytes written.
            unsafe { _mm256_storeu_pd(l.as_mut_ptr(), *t) };
            *o = (l[0] + l[1]) + (l[2] + l[3]);
        }
        out
    }};
}

#[target_feature(enable = "avx2,fma")]
fn sums_avx2(disc: &Disc, table: &FrameTable) -> [f64; NSUMS] {
    sums_body!(disc, table)
}

#[target_feature(enable = "avx2,fma,avx512f,avx512vl")]
fn sums_avx512(disc: &Disc, table: &FrameTable) -> [f64; NSUMS] {
    sums_body!(disc, table)
}

/// Transpose of four 4-vectors held in both 128-bit halves: output k holds element k.
#[inline]
#[target_feature(enable = "avx2")]
fn transpose4(a: __m256, b: __m256, c: __m256, d: __m256) -> [__m256; 4] {
    let t0 = _mm256_unpacklo_ps(a, b);
    let t1 = _mm256_unpackhi_ps(a, b);
    let t2 = _mm256_unpacklo_ps(c, d);
    let t3 = _mm256_unpackhi_ps(c, d);
    [
        _mm256_shuffle_ps::<0x44>(t0, t2),
        _mm256_shuffle_ps::<0xEE>(t0, t2),
        _mm256_shuffle_ps::<0x44>(t1, t3),
        _mm256_shuffle_ps::<0xEE>(t1, t3),
    ]
}
