//! Portable kernels: the reference every SIMD kernel is tested against, the fallback of
//! targets without one, and the single-row dot products retrieval uses.

use half::f16;
use half::slice::HalfFloatSliceExt;

use super::kernel::{BLOCK, F32Kernel, GROUP, IntEntry, IntKernel, Top2};

pub(super) const F32: F32Kernel = F32Kernel {
    name: "portable",
    run: run_f32,
    convert: convert_f16,
};

pub(super) const INT: IntEntry = IntEntry {
    name: "portable",
    kernel: IntKernel::Plain(run_i16),
};

/// The [`F32Run`](super::kernel::F32Run) contract, one block of rows at a time, each dot
/// product summed in dimension order.
///
/// # Safety
/// None: slices are indexed safely.
unsafe fn run_f32(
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
        let mut acc = [[0.0f32; GROUP]; BLOCK];
        for (q, d) in group.iter().zip(units) {
            for (acc, &d) in acc.iter_mut().zip(d) {
                for (a, &q) in acc.iter_mut().zip(q) {
                    *a = fmadd(q, d, *a);
                }
            }
        }
        let valid = BLOCK.min(rows - block * BLOCK);
        for (row, acc) in (first_row + (block * BLOCK) as u32..).zip(&acc[..valid]) {
            for (lane, &score) in acc.iter().enumerate() {
                top.offer(lane, score, row);
            }
        }
    }
}

/// `half`'s bulk converter (F16C or FP16 instructions where it detects them).
///
/// # Safety
/// None.
unsafe fn convert_f16(src: &[f16], dst: &mut [f32]) {
    src.convert_to_f32_slice(dst);
}

/// Integer twin of [`run_f32`]: exact i32 sums ([`MAX_I8_DIM`](super::MAX_I8_DIM) rules
/// overflow out; wrapping only keeps debug overflow checks out of the loop).
///
/// # Safety
/// None: slices are indexed safely.
unsafe fn run_i16(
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
        let mut acc = [[0i32; GROUP]; BLOCK];
        for (q, d) in group.iter().zip(units) {
            for (acc, &d) in acc.iter_mut().zip(d) {
                for (a, &q) in acc.iter_mut().zip(q) {
                    *a = a.wrapping_add(i32::from(q).wrapping_mul(i32::from(d)));
                }
            }
        }
        let valid = BLOCK.min(rows - block * BLOCK);
        for (row, acc) in (first_row + (block * BLOCK) as u32..).zip(&acc[..valid]) {
            for (lane, &score) in acc.iter().enumerate() {
                top.offer(lane, score, row);
            }
        }
    }
}

/// Multiply-add that is fused where the hardware fuses it for free (always on AArch64) and
/// plain elsewhere, because an unfused target would otherwise call a slow libm `fmaf`.
#[inline(always)]
fn fmadd(a: f32, b: f32, c: f32) -> f32 {
    #[cfg(any(target_arch = "aarch64", target_feature = "fma"))]
    {
        a.mul_add(b, c)
    }
    #[cfg(not(any(target_arch = "aarch64", target_feature = "fma")))]
    {
        a * b + c
    }
}

/// Dot product with 16 independent lanes (four NEON accumulators) so the loop vectorises
/// without reassociation flags.
pub(crate) fn dot_f32(a: &[f32], b: &[f32]) -> f32 {
    let len = a.len().min(b.len());
    let (a_chunks, a_tail) = a[..len].as_chunks::<16>();
    let (b_chunks, b_tail) = b[..len].as_chunks::<16>();
    let mut acc = [0.0f32; 16];
    for (x, y) in a_chunks.iter().zip(b_chunks) {
        for ((a, &x), &y) in acc.iter_mut().zip(x).zip(y) {
            *a = fmadd(x, y, *a);
        }
    }
    let tail = a_tail
        .iter()
        .zip(b_tail)
        .fold(0.0, |sum, (&x, &y)| fmadd(x, y, sum));
    sum_lanes(acc) + tail
}

/// `Σ a·(x − mean)` in one pass, for projecting uncentred vectors (PCA) without a scratch
/// copy of the centred vector.
pub(crate) fn dot_centred(a: &[f32], x: &[f32], mean: &[f32]) -> f32 {
    let len = a.len().min(x.len()).min(mean.len());
    let (a_chunks, a_tail) = a[..len].as_chunks::<16>();
    let (x_chunks, x_tail) = x[..len].as_chunks::<16>();
    let (m_chunks, m_tail) = mean[..len].as_chunks::<16>();
    let mut acc = [0.0f32; 16];
    for ((a, x), m) in a_chunks.iter().zip(x_chunks).zip(m_chunks) {
        for (lane, acc_lane) in acc.iter_mut().enumerate() {
            *acc_lane = fmadd(a[lane], x[lane] - m[lane], *acc_lane);
        }
    }
    let tail = a_tail
        .iter()
        .zip(x_tail)
        .zip(m_tail)
        .fold(0.0, |sum, ((&a, &x), &m)| fmadd(a, x - m, sum));
    sum_lanes(acc) + tail
}

/// Dot product against f16 values, converted 64 at a time onto the stack by `half`'s bulk
/// converter (F16C / FP16 instructions where present).
pub(crate) fn dot_f16(a: &[f32], b: &[f16]) -> f32 {
    const CHUNK: usize = 64;
    let mut converted = [0.0f32; CHUNK];
    let mut sum = 0.0;
    for (a, b) in a.chunks(CHUNK).zip(b.chunks(CHUNK)) {
        let len = a.len().min(b.len());
        b[..len].convert_to_f32_slice(&mut converted[..len]);
        sum += dot_f32(&a[..len], &converted[..len]);
    }
    sum
}

/// Dot product against unscaled i8 values (the caller applies the scale).
pub(crate) fn dot_i8(a: &[f32], b: &[i8]) -> f32 {
    let len = a.len().min(b.len());
    let (a_chunks, a_tail) = a[..len].as_chunks::<16>();
    let (b_chunks, b_tail) = b[..len].as_chunks::<16>();
    let mut acc = [0.0f32; 16];
    for (x, y) in a_chunks.iter().zip(b_chunks) {
        for ((a, &x), &y) in acc.iter_mut().zip(x).zip(y) {
            *a = fmadd(x, f32::from(y), *a);
        }
    }
    let tail = a_tail
        .iter()
        .zip(b_tail)
        .fold(0.0, |sum, (&x, &y)| fmadd(x, f32::from(y), sum));
    sum_lanes(acc) + tail
}

/// Pairwise (tree) sum of the 16 lanes, matching how the vector code would reduce.
#[inline(always)]
fn sum_lanes(mut acc: [f32; 16]) -> f32 {
    for width in [8, 4, 2, 1] {
        for lane in 0..width {
            acc[lane] += acc[lane + width];
        }
    }
    acc[0]
}
