//! The contract between the search and the per-architecture kernels, the list of kernels
//! this CPU can run (best first), and the one test battery every compiled kernel passes
//! against the portable reference.
//!
//! A kernel offers one tile of database rows to one group of [`GROUP`] packed queries and
//! keeps each query's two best rows ([`Top2`]). Queries sit in the vector lanes and each
//! database value is broadcast, so database rows stay row-major: a tile is a plain
//! conversion of the map's rows (f16 → f32, i8 → i16), never a transpose, and the top-2
//! test is one vector compare per row against the lanes' second-best score.

use half::f16;

/// Queries per packed group: 2 AVX-512, 4 AVX2 or 8 NEON vectors of f32.
pub(super) const GROUP: usize = 32;
/// Tiles hold a multiple of this many rows (rows past the end are computed, never
/// offered), so kernels run whole row blocks (8 on AVX-512, 4 elsewhere) without a tail.
pub(super) const ROW_PAD: usize = 8;
/// Packed dimensions are zero-padded to a multiple of this, so no kernel has a tail in
/// the dimension either: 16 i8 values fill one NEON register, 16 f32 one AVX-512 register.
pub(super) const DIM_PAD: usize = 16;

/// Score type of a kernel: f32 dot products, or exact i32 ones of quantised vectors.
pub(super) trait Score: Copy + PartialOrd + std::fmt::Debug {
    /// Below every real score.
    const EMPTY: Self;
}

impl Score for f32 {
    const EMPTY: Self = f32::NEG_INFINITY;
}

impl Score for i32 {
    // Real scores are above −127 · 128 · MAX_I8_DIM > i32::MIN.
    const EMPTY: Self = i32::MIN;
}

/// The two best rows of each query of a group, by score (largest first); `u32::MAX`
/// marks "no row yet". Structure of arrays so kernels load 16 lanes of `second` at once.
#[derive(Debug, Clone, PartialEq)]
#[repr(C, align(64))]
pub(super) struct Top2<S> {
    pub best: [S; GROUP],
    pub best_row: [u32; GROUP],
    pub second: [S; GROUP],
    pub second_row: [u32; GROUP],
}

impl<S: Score> Top2<S> {
    pub const EMPTY: Self = Self {
        best: [S::EMPTY; GROUP],
        best_row: [u32::MAX; GROUP],
        second: [S::EMPTY; GROUP],
        second_row: [u32::MAX; GROUP],
    };

    /// Strict comparisons: rows arrive in ascending order, so ties keep the row searched
    /// first, which makes every kernel, encoding and tile size agree. NaN never enters.
    /// Kernels call it only for lanes where `score > second`, which every change needs
    /// (`best ≥ second` always holds).
    #[inline(always)]
    pub fn offer(&mut self, lane: usize, score: S, row: u32) {
        if score > self.best[lane] {
            self.second[lane] = self.best[lane];
            self.second_row[lane] = self.best_row[lane];
            self.best[lane] = score;
            self.best_row[lane] = row;
        } else if score > self.second[lane] {
            self.second[lane] = score;
            self.second_row[lane] = row;
        }
    }

    /// Offers `scores[i]` to lane `first_lane + i` for every set bit `i` of `lanes`.
    #[inline(always)]
    pub fn offer_lanes(&mut self, first_lane: usize, mut lanes: u32, scores: &[S], row: u32) {
        while lanes != 0 {
            let i = lanes.trailing_zeros() as usize;
            self.offer(first_lane + i, scores[i], row);
            lanes &= lanes - 1;
        }
    }
}

/// Offers tile rows `first_row..first_row + rows` to one group of queries.
///
/// `group`: `[dim][GROUP]` f32; `tile`: at least `rows.next_multiple_of(ROW_PAD) × dim`
/// values, row-major; `dim` a multiple of [`DIM_PAD`]; `first_row + rows ≤ u32::MAX`.
///
/// # Safety
/// The CPU must have the features of the kernel's entry in [`f32_kernels`].
pub(super) type F32Run = unsafe fn(&[f32], &[f32], usize, usize, u32, &mut Top2<f32>);

/// Converts `src` into `dst` (equal lengths) for f16 databases.
///
/// # Safety
/// As for [`F32Run`].
pub(super) type F16Convert = unsafe fn(&[f16], &mut [f32]);

/// The integer twin of [`F32Run`] over i16 values in −128..=127, in the query layout of
/// its [`IntKernel`] variant; `tile` holds rows row-major.
///
/// # Safety
/// As for [`F32Run`].
pub(super) type I16Run = unsafe fn(&[i16], &[i16], usize, usize, u32, &mut Top2<i32>);

/// [`I16Run`] over i8 values (queries in −127..=127).
///
/// # Safety
/// As for [`F32Run`].
pub(super) type I8Run = unsafe fn(&[i8], &[i8], usize, usize, u32, &mut Top2<i32>);

/// An f32 kernel and the f16 converter that packs its tiles.
#[derive(Debug, Clone, Copy)]
pub(super) struct F32Kernel {
    pub name: &'static str,
    pub run: F32Run,
    pub convert: F16Convert,
}

/// An integer kernel with the query layout it reads (`k` a dimension, `q` a lane).
#[derive(Debug, Clone, Copy)]
pub(super) enum IntKernel {
    /// Queries `[k][q]` as i16, tile rows i16 (portable, NEON `smlal`).
    Plain16(I16Run),
    /// Queries `[k / 2][q][k % 2]` as i16, tile rows i16 (x86 `vpmaddwd`: one 32-bit
    /// broadcast of a row is two consecutive dimensions).
    Pairs16(I16Run),
    /// Queries `[k / 4][q][k % 4]` as i8, tile rows i8 (AArch64 `sdot`).
    #[cfg_attr(not(target_arch = "aarch64"), allow(dead_code))]
    Quads8(I8Run),
}

impl IntKernel {
    /// Position of dimension `k` of lane `q` in a packed query group.
    #[inline(always)]
    pub fn query_index(&self, k: usize, q: usize) -> usize {
        match self {
            IntKernel::Plain16(_) => k * GROUP + q,
            IntKernel::Pairs16(_) => (k / 2) * GROUP * 2 + q * 2 + k % 2,
            IntKernel::Quads8(_) => (k / 4) * GROUP * 4 + q * 4 + k % 4,
        }
    }
}

/// A named integer kernel.
#[derive(Debug, Clone, Copy)]
pub(super) struct IntEntry {
    pub name: &'static str,
    pub kernel: IntKernel,
}

/// Every f32 kernel this build has and this CPU runs, best first; the portable one last.
/// Only entries whose features were detected are listed, which is what makes calling
/// their `unsafe` functions sound.
pub(super) fn f32_kernels() -> heapless::Vec<F32Kernel, 4> {
    let mut list = heapless::Vec::new();
    #[cfg(target_arch = "x86_64")]
    super::x86::f32_kernels(&mut list);
    #[cfg(target_arch = "aarch64")]
    super::aarch64::f32_kernels(&mut list);
    // Never full: at most three architecture kernels come before it.
    let _ = list.push(super::portable::F32);
    list
}

/// [`f32_kernels`] for the integer path.
pub(super) fn int_kernels() -> heapless::Vec<IntEntry, 4> {
    let mut list = heapless::Vec::new();
    #[cfg(target_arch = "x86_64")]
    super::x86::int_kernels(&mut list);
    #[cfg(target_arch = "aarch64")]
    super::aarch64::int_kernels(&mut list);
    let _ = list.push(super::portable::INT);
    list
}

#[cfg(test)]
mod tests {
    //! The battery: every kernel listed for this CPU against the portable reference, on
    //! odd row counts (partial row blocks), several dimensions, a non-zero first row and a
    //! state carried over from an earlier tile.
    #![allow(clippy::unwrap_used)]

    use super::*;
    use crate::matching::test_support::TestRng;

    fn groups_f32(rng: &mut TestRng, dim: usize, rows: usize) -> (Vec<f32>, Vec<f32>) {
        let group = (0..dim * GROUP).map(|_| rng.normal()).collect();
        let tile = (0..rows.next_multiple_of(ROW_PAD) * dim)
            .map(|_| rng.normal())
            .collect();
        (group, tile)
    }

    /// Runs `run` over two tiles as the search does: rows `7..7 + rows` then the same
    /// tile again (every score ties the first pass, so only the tie rule decides).
    fn two_tiles<S: Score, T>(
        run: impl Fn(&[T], &mut Top2<S>, u32),
        tile: &[T],
        rows: u32,
    ) -> Top2<S> {
        let mut top = Top2::EMPTY;
        run(tile, &mut top, 7);
        run(tile, &mut top, 7 + rows);
        top
    }

    #[test]
    fn every_f32_kernel_agrees_with_the_portable_reference() {
        let kernels = f32_kernels();
        let reference = kernels[kernels.len() - 1];
        assert_eq!(reference.name, "portable");
        let mut rng = TestRng::new(21);
        for (dim, rows) in [(16usize, 1usize), (16, 13), (32, 8), (128, 37), (256, 64)] {
            let (group, tile) = groups_f32(&mut rng, dim, rows);
            let run_with = |kernel: F32Kernel| {
                two_tiles(
                    |tile, top, first| {
                        // SAFETY: the list holds only kernels whose features were detected;
                        // the sizes follow the `F32Run` contract.
                        unsafe { (kernel.run)(&group, tile, dim, rows, first, top) }
                    },
                    &tile,
                    rows as u32,
                )
            };
            let expected = run_with(reference);
            for kernel in &kernels {
                let got = run_with(*kernel);
                for lane in 0..GROUP {
                    let name = kernel.name;
                    let (e1, e2) = (expected.best[lane], expected.second[lane]);
                    let (g1, g2) = (got.best[lane], got.second[lane]);
                    assert!((g1 - e1).abs() <= 1e-4 * (1.0 + e1.abs()), "{name} {dim}");
                    assert!((g2 - e2).abs() <= 1e-4 * (1.0 + e2.abs()), "{name} {dim}");
                    // Rows agree wherever rounding cannot reorder them.
                    let mut scores: Vec<f32> = (0..rows)
                        .map(|r| {
                            (0..dim)
                                .map(|k| group[k * GROUP + lane] * tile[r * dim + k])
                                .sum()
                        })
                        .collect();
                    scores.sort_by(|a, b| b.total_cmp(a));
                    if rows < 2 || scores[0] - scores[1] > 1e-3 {
                        assert_eq!(got.best_row[lane], expected.best_row[lane], "{name}");
                    }
                    // The second tile repeats the first: its copy of the best row ties it,
                    // loses the tie and becomes the second.
                    assert_eq!(got.second_row[lane], got.best_row[lane] + rows as u32);
                    assert_eq!(got.second[lane], got.best[lane], "{name}");
                }
            }
        }
    }

    #[test]
    fn every_integer_kernel_agrees_exactly_with_the_portable_reference() {
        let kernels = int_kernels();
        let reference = kernels[kernels.len() - 1];
        assert_eq!(reference.name, "portable");
        let mut rng = TestRng::new(22);
        for (dim, rows) in [(16usize, 1usize), (16, 13), (32, 8), (128, 37), (256, 64)] {
            // Extreme values on purpose: −128 rows against ±127 queries.
            let values: Vec<i8> = (0..dim * GROUP).map(|_| rng.below(255) as i8).collect();
            let mut plain = vec![0i8; dim * GROUP];
            for (q, lane) in values.chunks_exact(dim).zip(0..) {
                for (k, &v) in q.iter().enumerate() {
                    plain[k * GROUP + lane] = v.max(-127);
                }
            }
            let tile_i8: Vec<i8> = (0..rows.next_multiple_of(ROW_PAD) * dim)
                .map(|i| {
                    if i % 11 == 0 {
                        -128
                    } else {
                        rng.below(256) as u8 as i8
                    }
                })
                .collect();
            let tile_i16: Vec<i16> = tile_i8.iter().map(|&v| i16::from(v)).collect();
            let run_with = |entry: IntEntry| {
                let mut packed = vec![0i8; dim * GROUP];
                for k in 0..dim {
                    for q in 0..GROUP {
                        packed[entry.kernel.query_index(k, q)] = plain[k * GROUP + q];
                    }
                }
                let wide: Vec<i16> = packed.iter().map(|&v| i16::from(v)).collect();
                match entry.kernel {
                    IntKernel::Plain16(run) | IntKernel::Pairs16(run) => two_tiles(
                        // SAFETY: as in the f32 battery.
                        |tile, top, first| unsafe { run(&wide, tile, dim, rows, first, top) },
                        &tile_i16,
                        rows as u32,
                    ),
                    IntKernel::Quads8(run) => two_tiles(
                        // SAFETY: as in the f32 battery.
                        |tile, top, first| unsafe { run(&packed, tile, dim, rows, first, top) },
                        &tile_i8,
                        rows as u32,
                    ),
                }
            };
            let expected = run_with(reference);
            for entry in &kernels {
                assert_eq!(run_with(*entry), expected, "{} dim {dim}", entry.name);
            }
        }
    }

    #[test]
    fn f16_converters_agree_with_half() {
        let mut rng = TestRng::new(23);
        let src: Vec<f16> = (0..133).map(|_| f16::from_f32(rng.normal())).collect();
        let mut expected = vec![0.0f32; src.len()];
        half::slice::HalfFloatSliceExt::convert_to_f32_slice(&src[..], &mut expected);
        for kernel in f32_kernels() {
            let mut got = vec![0.0f32; src.len()];
            // SAFETY: listed kernels run on this CPU; equal lengths.
            unsafe { (kernel.convert)(&src, &mut got) };
            assert_eq!(got, expected, "{}", kernel.name);
        }
    }

    #[test]
    fn the_list_names_every_kernel_once_with_the_portable_one_last() {
        let names: Vec<&str> = f32_kernels().iter().map(|k| k.name).collect();
        let int_names: Vec<&str> = int_kernels().iter().map(|k| k.name).collect();
        for list in [&names, &int_names] {
            assert_eq!(list.last(), Some(&"portable"));
            let mut unique = list.to_vec();
            unique.dedup();
            assert_eq!(&unique, list);
        }
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            assert_eq!(names[0], "avx512f");
        }
        #[cfg(target_arch = "aarch64")]
        assert_eq!(names[0], "neon");
    }
}
