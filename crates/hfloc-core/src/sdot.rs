//! `sdot` by element (FEAT_DotProd: Cortex-A55, A76 and later), the one 8-bit dot product of
//! aarch64 both the matching kernels and hfloc-net's int8 convolutions use. Its intrinsics are
//! unstable in Rust 1.95, so it is written as inline assembly, once, here.

use std::arch::aarch64::{int8x16_t, int32x4_t};

/// `sdot acc.4s, a.16b, b.4b[L]`: each 32-bit lane `i` of `acc` gains the dot product of bytes
/// `4i..4i + 4` of `a` with bytes `4L..4L + 4` of `b`, all signed.
///
/// # Safety
/// Callable without `unsafe` only from code compiled with `neon,dotprod`; elsewhere the CPU
/// must have FEAT_DotProd (`is_aarch64_feature_detected!("dotprod")`).
#[target_feature(enable = "neon,dotprod")]
#[inline]
pub fn sdot_lane<const L: i32>(acc: int32x4_t, a: int8x16_t, b: int8x16_t) -> int32x4_t {
    let mut acc = acc;
    // SAFETY: a register-only instruction of FEAT_DotProd, which this function requires.
    unsafe {
        std::arch::asm!(
            "sdot {acc:v}.4s, {a:v}.16b, {b:v}.4b[{lane}]",
            acc = inout(vreg) acc,
            a = in(vreg) a,
            b = in(vreg) b,
            lane = const L,
            options(pure, nomem, nostack, preserves_flags),
        );
    }
    acc
}
