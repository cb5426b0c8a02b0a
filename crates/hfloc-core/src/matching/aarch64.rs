//! AArch64 kernels. NEON is in the baseline of every aarch64 target, so the f32 and i16
//! kernels always run; `sdot` (FEAT_DotProd: Cortex-A55/A76 and later) is detected at run
//! time (`crate::sdot`).
//!
//! Every kernel here runs 8 queries × the 8 rows of a block (16 accumulators of 4 lanes,
//! half the vector registers), four times per block; one register of a tile unit holds
//! 4 rows, each multiplied by lane (`fmla … v.s[r]`, `smlal … v.h[r]`, `sdot … v.4b[r]`).

use std::arch::aarch64::{
    float32x4_t, int8x16_t, int16x8_t, int32x4_t, vcgtq_f32, vcgtq_s32, vdupq_n_f32, vdupq_n_s32,
    vfmaq_laneq_f32, vget_low_s16, vmaxvq_u32, vmlal_high_laneq_s16, vmlal_laneq_s16,
};
use std::arch::is_aarch64_feature_detected;
use std::mem::transmute;

use crate::sdot::sdot_lane;

use super::kernel::{BLOCK, F32Kernel, GROUP, IntEntry, IntKernel, Top2};

const _: () = assert!(BLOCK == 8 && GROUP == 32);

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
            kernel: IntKernel::Quads(run_i8_sdot),
        });
    }
    let _ = list.push(IntEntry {
        name: "neon",
        kernel: IntKernel::Plain(run_i16_neon),
    });
}

/// # Safety
/// NEON only (always present).
#[target_feature(enable = "neon")]
unsafe fn run_f32_neon(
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
        f32_quarter::<0>(group, units, valid, first, top);
        f32_quarter::<1>(group, units, valid, first, top);
        f32_quarter::<2>(group, units, valid, first, top);
        f32_quarter::<3>(group, units, valid, first, top);
    }
}

/// Row accumulators += the 8 queries × lane `L` of `d`.
#[target_feature(enable = "neon")]
#[inline]
fn fma_lane<const L: i32>(acc: &mut [float32x4_t; 2], q: &[float32x4_t; 2], d: float32x4_t) {
    acc[0] = vfmaq_laneq_f32::<L>(acc[0], q[0], d);
    acc[1] = vfmaq_laneq_f32::<L>(acc[1], q[1], d);
}

/// Queries `8·Q..8·Q + 8` against one block.
#[target_feature(enable = "neon")]
#[inline]
fn f32_quarter<const Q: usize>(
    group: &[[f32; GROUP]],
    units: &[[f32; BLOCK]],
    valid: usize,
    first_row: u32,
    top: &mut Top2<f32>,
) {
    let mut acc = [[vdupq_n_f32(0.0); 2]; BLOCK];
    for (q, d) in group.iter().zip(units) {
        // SAFETY: 32 f32 are eight 128-bit vectors and 8 f32 two, bit for bit.
        let q: [float32x4_t; 8] = unsafe { transmute(*q) };
        // SAFETY: as above.
        let d: [float32x4_t; 2] = unsafe { transmute(*d) };
        let q = [q[2 * Q], q[2 * Q + 1]];
        fma_lane::<0>(&mut acc[0], &q, d[0]);
        fma_lane::<1>(&mut acc[1], &q, d[0]);
        fma_lane::<2>(&mut acc[2], &q, d[0]);
        fma_lane::<3>(&mut acc[3], &q, d[0]);
        fma_lane::<0>(&mut acc[4], &q, d[1]);
        fma_lane::<1>(&mut acc[5], &q, d[1]);
        fma_lane::<2>(&mut acc[6], &q, d[1]);
        fma_lane::<3>(&mut acc[7], &q, d[1]);
    }
    for (row, acc) in (first_row..).zip(&acc[..valid]) {
        for (v, &scores) in acc.iter().enumerate() {
            let lane = 8 * Q + 4 * v;
            // SAFETY: 32 f32 are eight 128-bit vectors, bit for bit.
            let second: [float32x4_t; 8] = unsafe { transmute(top.second) };
            if vmaxvq_u32(vcgtq_f32(scores, second[lane / 4])) != 0 {
                // SAFETY: as above.
                let values: [f32; 4] = unsafe { transmute(scores) };
                top.offer_lanes(lane, 0b1111, &values, row);
            }
        }
    }
}

/// Integer kernel without `sdot`: widening multiply-accumulate (`smlal`) by lane.
///
/// # Safety
/// NEON only (always present).
#[target_feature(enable = "neon")]
unsafe fn run_i16_neon(
    group: &[[i16; GROUP]],
    tile: &[[i16; BLOCK]],
    rows: usize,
    first_row: u32,
    top: &mut Top2<i32>,
) {
    let dim = group.len();
    for (block, units) in tile
        .chunks_exact(dim)
        .take(rows.div_ceil(BLOCK))
        .enumerate()
    {
        let valid = BLOCK.min(rows - block * BLOCK);
        let first = first_row + (block * BLOCK) as u32;
        i16_quarter::<0>(group, units, valid, first, top);
        i16_quarter::<1>(group, units, valid, first, top);
        i16_quarter::<2>(group, units, valid, first, top);
        i16_quarter::<3>(group, units, valid, first, top);
    }
}

/// Row accumulators += the 8 queries (one i16 register) × lane `L` of `d`.
#[target_feature(enable = "neon")]
#[inline]
fn mlal_lane<const L: i32>(acc: &mut [int32x4_t; 2], q: int16x8_t, d: int16x8_t) {
    acc[0] = vmlal_laneq_s16::<L>(acc[0], vget_low_s16(q), d);
    acc[1] = vmlal_high_laneq_s16::<L>(acc[1], q, d);
}

/// Queries `8·Q..8·Q + 8` against one block.
#[target_feature(enable = "neon")]
#[inline]
fn i16_quarter<const Q: usize>(
    group: &[[i16; GROUP]],
    units: &[[i16; BLOCK]],
    valid: usize,
    first_row: u32,
    top: &mut Top2<i32>,
) {
    let mut acc = [[vdupq_n_s32(0); 2]; BLOCK];
    for (q, d) in group.iter().zip(units) {
        // SAFETY: 32 i16 are four 128-bit vectors and 8 i16 one, bit for bit.
        let q: [int16x8_t; 4] = unsafe { transmute(*q) };
        // SAFETY: as above.
        let d: int16x8_t = unsafe { transmute(*d) };
        let q = q[Q];
        mlal_lane::<0>(&mut acc[0], q, d);
        mlal_lane::<1>(&mut acc[1], q, d);
        mlal_lane::<2>(&mut acc[2], q, d);
        mlal_lane::<3>(&mut acc[3], q, d);
        mlal_lane::<4>(&mut acc[4], q, d);
        mlal_lane::<5>(&mut acc[5], q, d);
        mlal_lane::<6>(&mut acc[6], q, d);
        mlal_lane::<7>(&mut acc[7], q, d);
    }
    offer_i32::<Q>(top, &acc[..valid], first_row);
}

#[target_feature(enable = "neon,dotprod")]
#[inline]
fn sdot_pair<const L: i32>(acc: &mut [int32x4_t; 2], q: &[int8x16_t; 2], d: int8x16_t) {
    acc[0] = sdot_lane::<L>(acc[0], q[0], d);
    acc[1] = sdot_lane::<L>(acc[1], q[1], d);
}

/// `sdot` kernel: each query register is 4 queries × 4 dimensions, each tile register
/// 4 rows × the same 4 dimensions.
///
/// # Safety
/// The CPU must have FEAT_DotProd.
#[target_feature(enable = "neon,dotprod")]
unsafe fn run_i8_sdot(
    group: &[[i8; 4 * GROUP]],
    tile: &[[i8; 4 * BLOCK]],
    rows: usize,
    first_row: u32,
    top: &mut Top2<i32>,
) {
    let quads = group.len();
    for (block, units) in tile
        .chunks_exact(quads)
        .take(rows.div_ceil(BLOCK))
        .enumerate()
    {
        let valid = BLOCK.min(rows - block * BLOCK);
        let first = first_row + (block * BLOCK) as u32;
        sdot_quarter::<0>(group, units, valid, first, top);
        sdot_quarter::<1>(group, units, valid, first, top);
        sdot_quarter::<2>(group, units, valid, first, top);
        sdot_quarter::<3>(group, units, valid, first, top);
    }
}

/// Queries `8·Q..8·Q + 8` against one block.
#[target_feature(enable = "neon,dotprod")]
#[inline]
fn sdot_quarter<const Q: usize>(
    group: &[[i8; 4 * GROUP]],
    units: &[[i8; 4 * BLOCK]],
    valid: usize,
    first_row: u32,
    top: &mut Top2<i32>,
) {
    let mut acc = [[vdupq_n_s32(0); 2]; BLOCK];
    for (q, d) in group.iter().zip(units) {
        // SAFETY: 128 i8 are eight 128-bit vectors and 32 i8 two, bit for bit.
        let q: [int8x16_t; 8] = unsafe { transmute(*q) };
        // SAFETY: as above.
        let d: [int8x16_t; 2] = unsafe { transmute(*d) };
        let q = [q[2 * Q], q[2 * Q + 1]];
        sdot_pair::<0>(&mut acc[0], &q, d[0]);
        sdot_pair::<1>(&mut acc[1], &q, d[0]);
        sdot_pair::<2>(&mut acc[2], &q, d[0]);
        sdot_pair::<3>(&mut acc[3], &q, d[0]);
        sdot_pair::<0>(&mut acc[4], &q, d[1]);
        sdot_pair::<1>(&mut acc[5], &q, d[1]);
        sdot_pair::<2>(&mut acc[6], &q, d[1]);
        sdot_pair::<3>(&mut acc[7], &q, d[1]);
    }
    offer_i32::<Q>(top, &acc[..valid], first_row);
}

/// The top-2 test of the integer kernels for queries `8·Q..8·Q + 8`, rows in order.
#[target_feature(enable = "neon")]
#[inline]
fn offer_i32<const Q: usize>(top: &mut Top2<i32>, acc: &[[int32x4_t; 2]], first_row: u32) {
    for (row, acc) in (first_row..).zip(acc) {
        for (v, &scores) in acc.iter().enumerate() {
            let lane = 8 * Q + 4 * v;
            // SAFETY: 32 i32 are eight 128-bit vectors, bit for bit.
            let second: [int32x4_t; 8] = unsafe { transmute(top.second) };
            if vmaxvq_u32(vcgtq_s32(scores, second[lane / 4])) != 0 {
                // SAFETY: as above.
                let values: [i32; 4] = unsafe { transmute(scores) };
                top.offer_lanes(lane, 0b1111, &values, row);
            }
        }
    }
}
