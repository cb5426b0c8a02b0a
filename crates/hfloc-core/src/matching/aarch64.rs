//! AArch64 kernels. NEON is in the baseline of every aarch64 target, so the f32 and i16
//! kernels always run; `sdot` (FEAT_DotProd: Cortex-A55/A76 and later) is detected at run
//! time. Its intrinsics are unstable in Rust 1.95, so it is written as inline assembly.
//!
//! Like the x86 kernels, queries fill the vector lanes and a database row supplies the
//! multiplier: here a whole register of a row's consecutive dimensions, one lane per step
//! (`fmla … v.s[j]`, `smlal … v.h[j]`, `sdot … v.4b[j]`).

use std::arch::aarch64::{
    float32x4_t, int8x16_t, int16x8_t, int32x4_t, vcgtq_f32, vcgtq_s32, vdupq_n_f32, vdupq_n_s32,
    vfmaq_laneq_f32, vget_low_s16, vld1q_f32, vld1q_s8, vld1q_s16, vld1q_s32, vmaxvq_u32,
    vmlal_high_laneq_s16, vmlal_laneq_s16, vst1q_f32, vst1q_s32,
};
use std::arch::is_aarch64_feature_detected;

use super::kernel::{F32Kernel, GROUP, IntEntry, IntKernel, ROW_PAD, Top2};

/// Rows per block and queries per half group, in every kernel here: 4 × 16 queries is
/// 16 accumulators of 4 lanes, half of the 32 vector registers.
const R: usize = 4;
const HALF: usize = 16;
const _: () = assert!(ROW_PAD % R == 0 && GROUP == 2 * HALF);

pub(super) fn f32_kernels<const N: usize>(list: &mut heapless::Vec<F32Kernel, N>) {
    let _ = list.push(F32Kernel {
        name: "neon",
        run: run_f32_neon,
        convert: super::portable::F32.convert,
    });
}

pub(super) fn int_kernels<const N: usize>(list: &mut heapless::Vec<IntEntry, N>) {
    if is_aarch64_feature_detected!("dotprod") {
        let _ = list.push(IntEntry {
            name: "sdot",
            kernel: IntKernel::Quads8(run_i8_sdot),
        });
    }
    let _ = list.push(IntEntry {
        name: "neon",
        kernel: IntKernel::Plain16(run_i16_neon),
    });
}

/// One dimension step of the f32 kernel: 4 query vectors times lane `J` of each row's
/// register of 4 consecutive dimensions.
#[inline(always)]
fn f32_step<const J: i32>(
    acc: &mut [[float32x4_t; 4]; R],
    q: &[float32x4_t; 4],
    d: &[float32x4_t; R],
) {
    for (acc, &d) in acc.iter_mut().zip(d) {
        for (a, &q) in acc.iter_mut().zip(q) {
            *a = vfmaq_laneq_f32::<J>(*a, q, d);
        }
    }
}

/// # Safety
/// NEON only (always present).
#[target_feature(enable = "neon")]
unsafe fn run_f32_neon(
    group: &[f32],
    tile: &[f32],
    dim: usize,
    rows: usize,
    first_row: u32,
    top: &mut Top2<f32>,
) {
    let blocks = rows.div_ceil(R);
    let group = &group[..dim * GROUP];
    let tile = &tile[..blocks * R * dim];
    for half in 0..2 {
        for block in 0..blocks {
            let values = &tile[block * R * dim..(block + 1) * R * dim];
            let mut acc = [[vdupq_n_f32(0.0); 4]; R];
            // Four dimensions per step (dim is a multiple of 16).
            for (k4, q4) in group.chunks_exact(4 * GROUP).enumerate() {
                // SAFETY: each row register reads 4 of the row's `dim` values at 4 · k4.
                let d: [float32x4_t; R] = std::array::from_fn(|r| unsafe {
                    vld1q_f32(values.as_ptr().add(r * dim + 4 * k4))
                });
                // SAFETY: `q4` holds 4 · 32 values; step `j` reads this half's 16 of dim j.
                let q = |j: usize| -> [float32x4_t; 4] {
                    std::array::from_fn(|v| unsafe {
                        vld1q_f32(q4.as_ptr().add(j * GROUP + half * HALF + v * 4))
                    })
                };
                f32_step::<0>(&mut acc, &q(0), &d);
                f32_step::<1>(&mut acc, &q(1), &d);
                f32_step::<2>(&mut acc, &q(2), &d);
                f32_step::<3>(&mut acc, &q(3), &d);
            }
            let valid = R.min(rows - block * R);
            for (row, acc) in (first_row + (block * R) as u32..).zip(&acc[..valid]) {
                for (v, &scores) in acc.iter().enumerate() {
                    let lane = half * HALF + v * 4;
                    // SAFETY: `lane + 4 ≤ 32`.
                    let second = unsafe { vld1q_f32(top.second.as_ptr().add(lane)) };
                    if vmaxvq_u32(vcgtq_f32(scores, second)) != 0 {
                        let mut values = [0.0f32; 4];
                        // SAFETY: `values` holds 4 f32.
                        unsafe { vst1q_f32(values.as_mut_ptr(), scores) };
                        top.offer_lanes(lane, 0b1111, &values, row);
                    }
                }
            }
        }
    }
}

/// One dimension step of the i16 kernel: lane `J` of each row's register of 8 dimensions
/// times the 16 queries' values of that dimension (2 registers, 4 widening halves).
#[inline(always)]
fn i16_step<const J: i32>(acc: &mut [[int32x4_t; 4]; R], q: &[int16x8_t; 2], d: &[int16x8_t; R]) {
    for (acc, &d) in acc.iter_mut().zip(d) {
        acc[0] = vmlal_laneq_s16::<J>(acc[0], vget_low_s16(q[0]), d);
        acc[1] = vmlal_high_laneq_s16::<J>(acc[1], q[0], d);
        acc[2] = vmlal_laneq_s16::<J>(acc[2], vget_low_s16(q[1]), d);
        acc[3] = vmlal_high_laneq_s16::<J>(acc[3], q[1], d);
    }
}

/// Integer kernel without `sdot`: widening multiply-accumulate (`smlal`) by lane.
///
/// # Safety
/// NEON only (always present).
#[target_feature(enable = "neon")]
unsafe fn run_i16_neon(
    group: &[i16],
    tile: &[i16],
    dim: usize,
    rows: usize,
    first_row: u32,
    top: &mut Top2<i32>,
) {
    let blocks = rows.div_ceil(R);
    let group = &group[..dim * GROUP];
    let tile = &tile[..blocks * R * dim];
    for half in 0..2 {
        for block in 0..blocks {
            let values = &tile[block * R * dim..(block + 1) * R * dim];
            let mut acc = [[vdupq_n_s32(0); 4]; R];
            for (k8, q8) in group.chunks_exact(8 * GROUP).enumerate() {
                // SAFETY: each row register reads 8 of the row's `dim` values at 8 · k8.
                let d: [int16x8_t; R] = std::array::from_fn(|r| unsafe {
                    vld1q_s16(values.as_ptr().add(r * dim + 8 * k8))
                });
                // SAFETY: `q8` holds 8 · 32 values; step `j` reads this half's 16 of dim j.
                let q = |j: usize| -> [int16x8_t; 2] {
                    std::array::from_fn(|v| unsafe {
                        vld1q_s16(q8.as_ptr().add(j * GROUP + half * HALF + v * 8))
                    })
                };
                i16_step::<0>(&mut acc, &q(0), &d);
                i16_step::<1>(&mut acc, &q(1), &d);
                i16_step::<2>(&mut acc, &q(2), &d);
                i16_step::<3>(&mut acc, &q(3), &d);
                i16_step::<4>(&mut acc, &q(4), &d);
                i16_step::<5>(&mut acc, &q(5), &d);
                i16_step::<6>(&mut acc, &q(6), &d);
                i16_step::<7>(&mut acc, &q(7), &d);
            }
            offer_i32(
                top,
                half,
                &acc[..R.min(rows - block * R)],
                first_row + (block * R) as u32,
            );
        }
    }
}

/// `sdot v.4s, q.16b, d.4b[J]`: each lane of `acc` (one query) gains the dot product of
/// that query's 4 dimensions in `q` with the row's 4 dimensions in lane `J` of `d`.
#[target_feature(enable = "neon,dotprod")]
#[inline]
fn sdot<const J: i32>(acc: int32x4_t, q: int8x16_t, d: int8x16_t) -> int32x4_t {
    let mut acc = acc;
    // SAFETY: a register-only instruction of FEAT_DotProd, which this function requires.
    unsafe {
        std::arch::asm!(
            "sdot {acc:v}.4s, {q:v}.16b, {d:v}.4b[{j}]",
            acc = inout(vreg) acc,
            q = in(vreg) q,
            d = in(vreg) d,
            j = const J,
            options(pure, nomem, nostack, preserves_flags),
        );
    }
    acc
}

#[target_feature(enable = "neon,dotprod")]
#[inline]
fn i8_step<const J: i32>(acc: &mut [[int32x4_t; 4]; R], q: &[int8x16_t; 4], d: &[int8x16_t; R]) {
    for (acc, &d) in acc.iter_mut().zip(d) {
        for (a, &q) in acc.iter_mut().zip(q) {
            *a = sdot::<J>(*a, q, d);
        }
    }
}

/// `sdot` kernel: queries in quads of dimensions (`[k / 4][q][k % 4]`), each register 4
/// queries × 4 dimensions; a row register is 16 dimensions, one quad per lane.
///
/// # Safety
/// The CPU must have FEAT_DotProd.
#[target_feature(enable = "neon,dotprod")]
unsafe fn run_i8_sdot(
    group: &[i8],
    tile: &[i8],
    dim: usize,
    rows: usize,
    first_row: u32,
    top: &mut Top2<i32>,
) {
    let blocks = rows.div_ceil(R);
    let group = &group[..dim * GROUP];
    let tile = &tile[..blocks * R * dim];
    for half in 0..2 {
        for block in 0..blocks {
            let values = &tile[block * R * dim..(block + 1) * R * dim];
            let mut acc = [[vdupq_n_s32(0); 4]; R];
            // 16 dimensions (4 quads of 4 · GROUP bytes) per step.
            for (k16, q16) in group.chunks_exact(16 * GROUP).enumerate() {
                // SAFETY: each row register reads 16 of the row's `dim` values at 16 · k16.
                let d: [int8x16_t; R] = std::array::from_fn(|r| unsafe {
                    vld1q_s8(values.as_ptr().add(r * dim + 16 * k16))
                });
                // SAFETY: quad `j` of `q16` holds 4 · 32 bytes, this half's 64 at half · 64.
                let q = |j: usize| -> [int8x16_t; 4] {
                    std::array::from_fn(|v| unsafe {
                        vld1q_s8(q16.as_ptr().add(j * 4 * GROUP + half * 4 * HALF + v * 16))
                    })
                };
                i8_step::<0>(&mut acc, &q(0), &d);
                i8_step::<1>(&mut acc, &q(1), &d);
                i8_step::<2>(&mut acc, &q(2), &d);
                i8_step::<3>(&mut acc, &q(3), &d);
            }
            offer_i32(
                top,
                half,
                &acc[..R.min(rows - block * R)],
                first_row + (block * R) as u32,
            );
        }
    }
}

/// The top-2 test of the integer kernels: rows in order, 4 lanes at a time.
#[target_feature(enable = "neon")]
#[inline]
fn offer_i32(top: &mut Top2<i32>, half: usize, acc: &[[int32x4_t; 4]], first_row: u32) {
    for (row, acc) in (first_row..).zip(acc) {
        for (v, &scores) in acc.iter().enumerate() {
            let lane = half * HALF + v * 4;
            // SAFETY: `lane + 4 ≤ 32`.
            let second = unsafe { vld1q_s32(top.second.as_ptr().add(lane)) };
            if vmaxvq_u32(vcgtq_s32(scores, second)) != 0 {
                let mut values = [0i32; 4];
                // SAFETY: `values` holds 4 i32.
                unsafe { vst1q_s32(values.as_mut_ptr(), scores) };
                top.offer_lanes(lane, 0b1111, &values, row);
            }
        }
    }
}
