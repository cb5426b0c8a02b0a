//! x86-64 kernels, chosen at run time: x86 builds target the SSE2 baseline, so AVX2 + FMA
//! and AVX-512 exist only in these functions, listed where the CPU has them.
//!
//! f32: `vfmadd231ps` of a query vector by a broadcast database value. Integers:
//! `vpmaddwd` (AVX2, AVX-512BW) of query pairs by a 32-bit broadcast of a row's pair of
//! dimensions, into exact i32 sums. AVX-512 VNNI (`vpdpbusd`, four i8 products per lane)
//! would double the integer rate, but no CPU or emulator available to this project runs it,
//! so there is no untested kernel for it.

use std::arch::is_x86_feature_detected;
use std::arch::x86_64::{
    __m256, __m256i, __m512, __m512i, _CMP_GT_OQ, _mm256_add_epi32, _mm256_castsi256_ps,
    _mm256_cmp_ps, _mm256_cmpgt_epi32, _mm256_fmadd_ps, _mm256_madd_epi16, _mm256_movemask_ps,
    _mm256_set1_epi32, _mm256_set1_ps, _mm256_setzero_ps, _mm256_setzero_si256, _mm512_add_epi32,
    _mm512_cmp_ps_mask, _mm512_cmpgt_epi32_mask, _mm512_cvtph_ps, _mm512_fmadd_ps,
    _mm512_madd_epi16, _mm512_set1_epi32, _mm512_set1_ps, _mm512_setzero_ps, _mm512_setzero_si512,
};
use std::mem::transmute;

use half::f16;

use super::kernel::{BLOCK, F32Kernel, GROUP, IntEntry, IntKernel, Top2};

pub(super) fn f32_kernels<const N: usize>(list: &mut heapless::Vec<F32Kernel, N>) {
    if is_x86_feature_detected!("avx512f") {
        let _ = list.push(F32Kernel {
            name: "avx512f",
            run: run_f32_avx512,
            convert: convert_f16_avx512,
        });
    }
    if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
        let _ = list.push(F32Kernel {
            name: "avx2+fma",
            run: run_f32_avx2,
            convert: super::portable::F32.convert,
        });
    }
}

pub(super) fn int_kernels<const N: usize>(list: &mut heapless::Vec<IntEntry, N>) {
    if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("avx512bw") {
        let _ = list.push(IntEntry {
            name: "avx512bw",
            kernel: IntKernel::Pairs(run_i16_avx512),
        });
    }
    if is_x86_feature_detected!("avx2") {
        let _ = list.push(IntEntry {
            name: "avx2",
            kernel: IntKernel::Pairs(run_i16_avx2),
        });
    }
}

/// 32 queries (2 vectors) × 8 rows: 16 accumulators; per dimension 2 query loads and 8
/// broadcasts feed 16 multiply-adds, so the FMA ports, not the loads, set the pace.
///
/// # Safety
/// The CPU must have AVX-512F.
#[target_feature(enable = "avx512f")]
unsafe fn run_f32_avx512(
    group: &[[f32; GROUP]],
    tile: &[[f32; BLOCK]],
    rows: usize,
    first_row: u32,
    top: &mut Top2<f32>,
) {
    let dim = group.len();
    for (block, units) in tile
        .chunks_exact(dim)
        .take(rows.div_ceil(BLOCK))
        .enumerate()
    {
        let mut acc = [[_mm512_setzero_ps(); 2]; BLOCK];
        for (q, d) in group.iter().zip(units) {
            // SAFETY: 32 f32 are two 512-bit vectors, bit for bit.
            let q: [__m512; 2] = unsafe { transmute(*q) };
            for (acc, &d) in acc.iter_mut().zip(d) {
                let d = _mm512_set1_ps(d);
                acc[0] = _mm512_fmadd_ps(q[0], d, acc[0]);
                acc[1] = _mm512_fmadd_ps(q[1], d, acc[1]);
            }
        }
        let valid = BLOCK.min(rows - block * BLOCK);
        for (row, acc) in (first_row + (block * BLOCK) as u32..).zip(&acc[..valid]) {
            for (half, &scores) in acc.iter().enumerate() {
                // SAFETY: as above.
                let second: [__m512; 2] = unsafe { transmute(top.second) };
                let lanes = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(scores, second[half]);
                if lanes != 0 {
                    // SAFETY: as above.
                    let values: [f32; 16] = unsafe { transmute(scores) };
                    top.offer_lanes(half * 16, u32::from(lanes), &values, row);
                }
            }
        }
    }
}

/// F16C's 16-wide form: `vcvtph2ps` of 16 halves into one AVX-512 register.
///
/// # Safety
/// The CPU must have AVX-512F.
#[target_feature(enable = "avx512f")]
unsafe fn convert_f16_avx512(src: &[f16], dst: &mut [f32]) {
    let len = src.len().min(dst.len());
    let (src_chunks, src_tail) = src[..len].as_chunks::<16>();
    let (dst_chunks, dst_tail) = dst[..len].as_chunks_mut::<16>();
    for (s, d) in src_chunks.iter().zip(dst_chunks) {
        // SAFETY: 16 halves are one 256-bit vector and 16 f32 one 512-bit vector, bit for
        // bit.
        unsafe {
            let halves: __m256i = transmute(*s);
            *d = transmute::<__m512, [f32; 16]>(_mm512_cvtph_ps(halves));
        }
    }
    half::slice::HalfFloatSliceExt::convert_to_f32_slice(src_tail, dst_tail);
}

/// The f32 kernel on AVX2: 16 queries (2 vectors) × 4 rows, 8 accumulators, the most the 16
/// registers hold beside the operands; a block is swept in four quarters.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
unsafe fn run_f32_avx2(
    group: &[[f32; GROUP]],
    tile: &[[f32; BLOCK]],
    rows: usize,
    first_row: u32,
    top: &mut Top2<f32>,
) {
    let dim = group.len();
    for (block, units) in tile
        .chunks_exact(dim)
        .take(rows.div_ceil(BLOCK))
        .enumerate()
    {
        let valid = BLOCK.min(rows - block * BLOCK);
        let first = first_row + (block * BLOCK) as u32;
        f32_avx2_quarter::<0, 0>(group, units, valid, first, top);
        f32_avx2_quarter::<0, 1>(group, units, valid, first, top);
        f32_avx2_quarter::<1, 0>(group, units, valid, first, top);
        f32_avx2_quarter::<1, 1>(group, units, valid, first, top);
    }
}

/// Queries `16·H..16·H + 16` against rows `4·S..4·S + 4` of one block.
#[target_feature(enable = "avx2,fma")]
#[inline]
fn f32_avx2_quarter<const H: usize, const S: usize>(
    group: &[[f32; GROUP]],
    units: &[[f32; BLOCK]],
    valid: usize,
    first_row: u32,
    top: &mut Top2<f32>,
) {
    let mut acc = [[_mm256_setzero_ps(); 2]; 4];
    for (q, d) in group.iter().zip(units) {
        // SAFETY: 32 f32 are four 256-bit vectors, bit for bit.
        let q: [__m256; 4] = unsafe { transmute(*q) };
        for (acc, &d) in acc.iter_mut().zip(&d[4 * S..4 * S + 4]) {
            let d = _mm256_set1_ps(d);
            acc[0] = _mm256_fmadd_ps(q[2 * H], d, acc[0]);
            acc[1] = _mm256_fmadd_ps(q[2 * H + 1], d, acc[1]);
        }
    }
    let rows = valid.saturating_sub(4 * S).min(4);
    for (row, acc) in (first_row + 4 * S as u32..).zip(&acc[..rows]) {
        for (v, &scores) in acc.iter().enumerate() {
            let lane = 16 * H + 8 * v;
            // SAFETY: as above.
            let second: [__m256; 4] = unsafe { transmute(top.second) };
            let lanes = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(scores, second[lane / 8]));
            if lanes != 0 {
                // SAFETY: as above.
                let values: [f32; 8] = unsafe { transmute(scores) };
                top.offer_lanes(lane, lanes as u32, &values, row);
            }
        }
    }
}

/// `vpmaddwd` on 512 bits: 32 queries (2 vectors of 16 pairs) × 8 rows, 16 accumulators.
///
/// # Safety
/// The CPU must have AVX-512F and AVX-512BW.
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn run_i16_avx512(
    group: &[[i16; 2 * GROUP]],
    tile: &[[i32; BLOCK]],
    rows: usize,
    first_row: u32,
    top: &mut Top2<i32>,
) {
    let pairs = group.len();
    for (block, units) in tile
        .chunks_exact(pairs)
        .take(rows.div_ceil(BLOCK))
        .enumerate()
    {
        let mut acc = [[_mm512_setzero_si512(); 2]; BLOCK];
        for (q, d) in group.iter().zip(units) {
            // SAFETY: 64 i16 are two 512-bit vectors, bit for bit.
            let q: [__m512i; 2] = unsafe { transmute(*q) };
            for (acc, &d) in acc.iter_mut().zip(d) {
                let d = _mm512_set1_epi32(d);
                acc[0] = _mm512_add_epi32(acc[0], _mm512_madd_epi16(q[0], d));
                acc[1] = _mm512_add_epi32(acc[1], _mm512_madd_epi16(q[1], d));
            }
        }
        let valid = BLOCK.min(rows - block * BLOCK);
        for (row, acc) in (first_row + (block * BLOCK) as u32..).zip(&acc[..valid]) {
            for (half, &scores) in acc.iter().enumerate() {
                // SAFETY: 32 i32 are two 512-bit vectors, bit for bit.
                let second: [__m512i; 2] = unsafe { transmute(top.second) };
                let lanes = _mm512_cmpgt_epi32_mask(scores, second[half]);
                if lanes != 0 {
                    // SAFETY: as above.
                    let values: [i32; 16] = unsafe { transmute(scores) };
                    top.offer_lanes(half * 16, u32::from(lanes), &values, row);
                }
            }
        }
    }
}

/// `vpmaddwd` on 256 bits: 16 queries (2 vectors of 8 pairs) × 4 rows per quarter block.
///
/// # Safety
/// The CPU must have AVX2.
#[target_feature(enable = "avx2")]
unsafe fn run_i16_avx2(
    group: &[[i16; 2 * GROUP]],
    tile: &[[i32; BLOCK]],
    rows: usize,
    first_row: u32,
    top: &mut Top2<i32>,
) {
    let pairs = group.len();
    for (block, units) in tile
        .chunks_exact(pairs)
        .take(rows.div_ceil(BLOCK))
        .enumerate()
    {
        let valid = BLOCK.min(rows - block * BLOCK);
        let first = first_row + (block * BLOCK) as u32;
        i16_avx2_quarter::<0, 0>(group, units, valid, first, top);
        i16_avx2_quarter::<0, 1>(group, units, valid, first, top);
        i16_avx2_quarter::<1, 0>(group, units, valid, first, top);
        i16_avx2_quarter::<1, 1>(group, units, valid, first, top);
    }
}

/// Queries `16·H..16·H + 16` against rows `4·S..4·S + 4` of one block.
#[target_feature(enable = "avx2")]
#[inline]
fn i16_avx2_quarter<const H: usize, const S: usize>(
    group: &[[i16; 2 * GROUP]],
    units: &[[i32; BLOCK]],
    valid: usize,
    first_row: u32,
    top: &mut Top2<i32>,
) {
    let mut acc = [[_mm256_setzero_si256(); 2]; 4];
    for (q, d) in group.iter().zip(units) {
        // SAFETY: 64 i16 are four 256-bit vectors, bit for bit.
        let q: [__m256i; 4] = unsafe { transmute(*q) };
        for (acc, &d) in acc.iter_mut().zip(&d[4 * S..4 * S + 4]) {
            let d = _mm256_set1_epi32(d);
            acc[0] = _mm256_add_epi32(acc[0], _mm256_madd_epi16(q[2 * H], d));
            acc[1] = _mm256_add_epi32(acc[1], _mm256_madd_epi16(q[2 * H + 1], d));
        }
    }
    let rows = valid.saturating_sub(4 * S).min(4);
    for (row, acc) in (first_row + 4 * S as u32..).zip(&acc[..rows]) {
        for (v, &scores) in acc.iter().enumerate() {
            let lane = 16 * H + 8 * v;
            // SAFETY: 32 i32 are four 256-bit vectors, bit for bit.
            let second: [__m256i; 4] = unsafe { transmute(top.second) };
            let beats = _mm256_cmpgt_epi32(scores, second[lane / 8]);
            let lanes = _mm256_movemask_ps(_mm256_castsi256_ps(beats));
            if lanes != 0 {
                // SAFETY: as above.
                let values: [i32; 8] = unsafe { transmute(scores) };
                top.offer_lanes(lane, lanes as u32, &values, row);
            }
        }
    }
}
