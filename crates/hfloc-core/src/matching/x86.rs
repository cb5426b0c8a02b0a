//! x86-64 kernels, chosen at run time: x86 builds target the SSE2 baseline, so AVX2 + FMA
//! and AVX-512 exist only in these functions, listed where the CPU has them.
//!
//! f32: `vfmadd231ps` of a query vector by a broadcast database value. Integers:
//! `vpmaddwd` (AVX2, AVX-512BW) on i16 pairs of dimensions — a 32-bit broadcast of a
//! row-major i16 row is two consecutive dimensions — into exact i32 sums. AVX-512 VNNI
//! (`vpdpbusd`, four i8 products a lane) would double the integer rate, but no CPU or
//! emulator available to this project runs it, so there is no untested kernel for it.

use std::arch::is_x86_feature_detected;
use std::arch::x86_64::{
    __m256, __m256i, __m512, __m512i, _CMP_GT_OQ, _mm256_add_epi32, _mm256_castsi256_ps,
    _mm256_cmp_ps, _mm256_cmpgt_epi32, _mm256_fmadd_ps, _mm256_loadu_ps, _mm256_loadu_si256,
    _mm256_madd_epi16, _mm256_movemask_ps, _mm256_set1_epi32, _mm256_set1_ps, _mm256_setzero_ps,
    _mm256_setzero_si256, _mm256_storeu_ps, _mm256_storeu_si256, _mm512_add_epi32,
    _mm512_cmp_ps_mask, _mm512_cmpgt_epi32_mask, _mm512_cvtph_ps, _mm512_fmadd_ps, _mm512_loadu_ps,
    _mm512_loadu_si512, _mm512_madd_epi16, _mm512_set1_epi32, _mm512_set1_ps, _mm512_setzero_ps,
    _mm512_setzero_si512, _mm512_storeu_ps, _mm512_storeu_si512,
};

use half::f16;

use super::kernel::{F32Kernel, GROUP, IntEntry, IntKernel, ROW_PAD, Top2};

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
    if is_x86_feature_detected!("avx512bw") {
        let _ = list.push(IntEntry {
            name: "avx512bw",
            kernel: IntKernel::Pairs16(run_i16_avx512),
        });
    }
    if is_x86_feature_detected!("avx2") {
        let _ = list.push(IntEntry {
            name: "avx2",
            kernel: IntKernel::Pairs16(run_i16_avx2),
        });
    }
}

/// 32 queries (2 vectors) × 8 rows: 16 accumulators, 2 query loads and 8 broadcasts per
/// dimension for 16 multiply-adds, so the two FMA ports, not the loads, set the pace.
///
/// # Safety
/// The CPU must have AVX-512F.
#[target_feature(enable = "avx512f")]
unsafe fn run_f32_avx512(
    group: &[f32],
    tile: &[f32],
    dim: usize,
    rows: usize,
    first_row: u32,
    top: &mut Top2<f32>,
) {
    const R: usize = 8;
    const _: () = assert!(ROW_PAD % R == 0 && GROUP == 32);
    let blocks = rows.div_ceil(R);
    let group = &group[..dim * GROUP];
    let tile = &tile[..blocks * R * dim];
    for block in 0..blocks {
        let values = &tile[block * R * dim..(block + 1) * R * dim];
        let mut acc = [[_mm512_setzero_ps(); 2]; R];
        for (k, q) in group.chunks_exact(GROUP).enumerate() {
            // SAFETY: `q` holds GROUP = 32 values; `values` R rows of `dim` and `k < dim`.
            let (q0, q1) = unsafe {
                (
                    _mm512_loadu_ps(q.as_ptr()),
                    _mm512_loadu_ps(q.as_ptr().add(16)),
                )
            };
            for (r, acc) in acc.iter_mut().enumerate() {
                // SAFETY: r · dim + k < R · dim.
                let d = _mm512_set1_ps(unsafe { *values.get_unchecked(r * dim + k) });
                acc[0] = _mm512_fmadd_ps(q0, d, acc[0]);
                acc[1] = _mm512_fmadd_ps(q1, d, acc[1]);
            }
        }
        let valid = R.min(rows - block * R);
        for (row, acc) in (first_row + (block * R) as u32..).zip(&acc[..valid]) {
            for (half, &scores) in acc.iter().enumerate() {
                // SAFETY: `second` holds 32 values, `half · 16 + 16 ≤ 32`.
                let second = unsafe { _mm512_loadu_ps(top.second.as_ptr().add(half * 16)) };
                let lanes = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(scores, second);
                if lanes != 0 {
                    offer_512(top, half * 16, u32::from(lanes), scores, row);
                }
            }
        }
    }
}

#[target_feature(enable = "avx512f")]
#[inline]
fn offer_512(top: &mut Top2<f32>, first_lane: usize, lanes: u32, scores: __m512, row: u32) {
    let mut values = [0.0f32; 16];
    // SAFETY: `values` holds 16 f32.
    unsafe { _mm512_storeu_ps(values.as_mut_ptr(), scores) };
    top.offer_lanes(first_lane, lanes, &values, row);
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
        // SAFETY: 16 halves are 32 bytes, one unaligned 256-bit load; 16 f32 one store.
        unsafe {
            let halves = _mm256_loadu_si256(s.as_ptr().cast::<__m256i>());
            _mm512_storeu_ps(d.as_mut_ptr(), _mm512_cvtph_ps(halves));
        }
    }
    half::slice::HalfFloatSliceExt::convert_to_f32_slice(src_tail, dst_tail);
}

/// 16 queries (2 vectors) × 4 rows: 8 accumulators, the most the 16 AVX2 registers hold
/// beside the loads; the group is swept in two halves.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
unsafe fn run_f32_avx2(
    group: &[f32],
    tile: &[f32],
    dim: usize,
    rows: usize,
    first_row: u32,
    top: &mut Top2<f32>,
) {
    const R: usize = 4;
    const _: () = assert!(ROW_PAD % R == 0 && GROUP == 32);
    let blocks = rows.div_ceil(R);
    let group = &group[..dim * GROUP];
    let tile = &tile[..blocks * R * dim];
    for half in 0..2 {
        for block in 0..blocks {
            let values = &tile[block * R * dim..(block + 1) * R * dim];
            let mut acc = [[_mm256_setzero_ps(); 2]; R];
            for (k, q) in group.chunks_exact(GROUP).enumerate() {
                // SAFETY: `q` holds 32 values and `half · 16 + 16 ≤ 32`.
                let (q0, q1) = unsafe {
                    let q = q.as_ptr().add(half * 16);
                    (_mm256_loadu_ps(q), _mm256_loadu_ps(q.add(8)))
                };
                for (r, acc) in acc.iter_mut().enumerate() {
                    // SAFETY: r · dim + k < R · dim.
                    let d = _mm256_set1_ps(unsafe { *values.get_unchecked(r * dim + k) });
                    acc[0] = _mm256_fmadd_ps(q0, d, acc[0]);
                    acc[1] = _mm256_fmadd_ps(q1, d, acc[1]);
                }
            }
            let valid = R.min(rows - block * R);
            for (row, acc) in (first_row + (block * R) as u32..).zip(&acc[..valid]) {
                for (v, &scores) in acc.iter().enumerate() {
                    let lane = half * 16 + v * 8;
                    // SAFETY: `lane + 8 ≤ 32`.
                    let second = unsafe { _mm256_loadu_ps(top.second.as_ptr().add(lane)) };
                    let lanes = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(scores, second));
                    if lanes != 0 {
                        let mut values = [0.0f32; 8];
                        // SAFETY: `values` holds 8 f32.
                        unsafe { _mm256_storeu_ps(values.as_mut_ptr(), scores) };
                        top.offer_lanes(lane, lanes as u32, &values, row);
                    }
                }
            }
        }
    }
}

/// Reads dimensions `k, k + 1` of a row-major i16 row as one i32 (the pair `vpmaddwd`
/// multiplies by a query pair).
///
/// # Safety
/// `values[index..index + 2]` must be in bounds.
#[inline(always)]
unsafe fn pair(values: &[i16], index: usize) -> i32 {
    // SAFETY: the caller keeps `index + 1` in bounds; the read is unaligned-safe.
    unsafe { values.as_ptr().add(index).cast::<i32>().read_unaligned() }
}

/// `vpmaddwd` on 512 bits: 32 queries (2 vectors of 16 pairs) × 8 rows, 16 accumulators.
///
/// # Safety
/// The CPU must have AVX-512F and AVX-512BW.
#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn run_i16_avx512(
    group: &[i16],
    tile: &[i16],
    dim: usize,
    rows: usize,
    first_row: u32,
    top: &mut Top2<i32>,
) {
    const R: usize = 8;
    const _: () = assert!(ROW_PAD % R == 0 && GROUP == 32);
    let blocks = rows.div_ceil(R);
    let group = &group[..dim * GROUP];
    let tile = &tile[..blocks * R * dim];
    for block in 0..blocks {
        let values = &tile[block * R * dim..(block + 1) * R * dim];
        let mut acc = [[_mm512_setzero_si512(); 2]; R];
        // Pairs of dimensions: `2 · GROUP` i16 per step (dim is even: a multiple of 16).
        for (p, q) in group.chunks_exact(2 * GROUP).enumerate() {
            // SAFETY: `q` holds 64 i16, two 512-bit loads.
            let (q0, q1) = unsafe {
                (
                    _mm512_loadu_si512(q.as_ptr().cast::<__m512i>()),
                    _mm512_loadu_si512(q.as_ptr().add(32).cast::<__m512i>()),
                )
            };
            for (r, acc) in acc.iter_mut().enumerate() {
                // SAFETY: r · dim + 2p + 1 < R · dim.
                let d = _mm512_set1_epi32(unsafe { pair(values, r * dim + 2 * p) });
                acc[0] = _mm512_add_epi32(acc[0], _mm512_madd_epi16(q0, d));
                acc[1] = _mm512_add_epi32(acc[1], _mm512_madd_epi16(q1, d));
            }
        }
        let valid = R.min(rows - block * R);
        for (row, acc) in (first_row + (block * R) as u32..).zip(&acc[..valid]) {
            for (half, &scores) in acc.iter().enumerate() {
                // SAFETY: `half · 16 + 16 ≤ 32`.
                let second = unsafe {
                    _mm512_loadu_si512(top.second.as_ptr().add(half * 16).cast::<__m512i>())
                };
                let lanes = _mm512_cmpgt_epi32_mask(scores, second);
                if lanes != 0 {
                    let mut values = [0i32; 16];
                    // SAFETY: `values` holds 16 i32.
                    unsafe { _mm512_storeu_si512(values.as_mut_ptr().cast::<__m512i>(), scores) };
                    top.offer_lanes(half * 16, u32::from(lanes), &values, row);
                }
            }
        }
    }
}

/// `vpmaddwd` on 256 bits: 16 queries (2 vectors of 8 pairs) × 4 rows per half group.
///
/// # Safety
/// The CPU must have AVX2.
#[target_feature(enable = "avx2")]
unsafe fn run_i16_avx2(
    group: &[i16],
    tile: &[i16],
    dim: usize,
    rows: usize,
    first_row: u32,
    top: &mut Top2<i32>,
) {
    const R: usize = 4;
    const _: () = assert!(ROW_PAD % R == 0 && GROUP == 32);
    let blocks = rows.div_ceil(R);
    let group = &group[..dim * GROUP];
    let tile = &tile[..blocks * R * dim];
    for half in 0..2 {
        for block in 0..blocks {
            let values = &tile[block * R * dim..(block + 1) * R * dim];
            let mut acc = [[_mm256_setzero_si256(); 2]; R];
            for (p, q) in group.chunks_exact(2 * GROUP).enumerate() {
                // SAFETY: `q` holds 64 i16; this half's 32 start at `half · 32`.
                let (q0, q1) = unsafe {
                    let q = q.as_ptr().add(half * 32);
                    (
                        _mm256_loadu_si256(q.cast::<__m256i>()),
                        _mm256_loadu_si256(q.add(16).cast::<__m256i>()),
                    )
                };
                for (r, acc) in acc.iter_mut().enumerate() {
                    // SAFETY: r · dim + 2p + 1 < R · dim.
                    let d = _mm256_set1_epi32(unsafe { pair(values, r * dim + 2 * p) });
                    acc[0] = _mm256_add_epi32(acc[0], _mm256_madd_epi16(q0, d));
                    acc[1] = _mm256_add_epi32(acc[1], _mm256_madd_epi16(q1, d));
                }
            }
            let valid = R.min(rows - block * R);
            for (row, acc) in (first_row + (block * R) as u32..).zip(&acc[..valid]) {
                for (v, &scores) in acc.iter().enumerate() {
                    let lane = half * 16 + v * 8;
                    // SAFETY: `lane + 8 ≤ 32`.
                    let second = unsafe {
                        _mm256_loadu_si256(top.second.as_ptr().add(lane).cast::<__m256i>())
                    };
                    let beats = _mm256_cmpgt_epi32(scores, second);
                    let lanes = _mm256_movemask_ps(_mm256_castsi256_ps(beats));
                    if lanes != 0 {
                        let mut values = [0i32; 8];
                        // SAFETY: `values` holds 8 i32.
                        unsafe {
                            _mm256_storeu_si256(values.as_mut_ptr().cast::<__m256i>(), scores)
                        };
                        top.offer_lanes(lane, lanes as u32, &values, row);
                    }
                }
            }
        }
    }
}

// The 256-bit types are named so the imports above stay in use on every configuration.
#[allow(dead_code)]
type _Vectors = (__m256, __m256i, __m512, __m512i);
