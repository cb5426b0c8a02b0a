//! The contract between the search and the per-architecture kernels, the list of kernels
//! this CPU can run (best first), and the one test battery every compiled kernel passes
//! against the portable reference.
//!
//! A kernel offers one tile of database rows to one group of [`GROUP`] packed queries and
//! keeps each query's two best rows ([`Top2`]). Queries sit in the vector lanes and each
//! database value is broadcast against them, so the top-2 test is one vector compare per
//! row against the lanes' second-best score, and a tile only regroups rows by 8 ([`BLOCK`])
//! as it converts them (f16 → f32, i8 → i16 or pairs or quads), so one dimension of 8 rows
//! is one small array.

use half::f16;

/// Queries per packed group: 2 AVX-512, 4 AVX2 or 8 NEON vectors of f32.
pub(super) const GROUP: usize = 32;
/// Database rows per tile block. A tile is whole blocks (rows past the end are computed,
/// never offered), each stored dimension-major — `[k][row]` — so a kernel's broadcasts of
/// one dimension of 8 rows are one small array and need no index arithmetic.
pub(super) const BLOCK: usize = 8;
/// Packed dimensions are zero-padded to a multiple of this, so no kernel has a tail in
/// the dimension: 16 i8 values fill one NEON register, 16 f32 one AVX-512 register.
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

// Kernels read their inputs as arrays (`[[f32; GROUP]]` per dimension and so on) and
// reinterpret them as vectors by value. The dev profile keeps debug assertions on for our
// crates, and there `_mm*_loadu_*` (through `read_unaligned`), `get_unchecked`,
// `pointer::add` and raw-pointer reads all carry UB-check branches, which cost the kernels
// more than half their speed; an array read through a reference carries none.

/// Offers tile rows `first_row..first_row + rows` to one group of queries.
///
/// `group`: one `[f32; GROUP]` per dimension (its length is the padded dimension `dim`,
/// a multiple of [`DIM_PAD`]); `tile`: at least `rows.div_ceil(BLOCK) · dim` entries,
/// block after block, each `[k][row]`; `first_row + rows ≤ u32::MAX`.
///
/// # Safety
/// The CPU must have the features of the kernel's entry in [`f32_kernels`].
pub(super) type F32Run = unsafe fn(&[[f32; GROUP]], &[[f32; BLOCK]], usize, u32, &mut Top2<f32>);

/// Converts `src` into `dst` (equal lengths) for f16 databases.
///
/// # Safety
/// As for [`F32Run`].
pub(super) type F16Convert = unsafe fn(&[f16], &mut [f32]);

/// [`F32Run`] on i16 values in −128..=127: queries `[k][q]`, tile blocks `[k][row]`.
///
/// # Safety
/// As for [`F32Run`].
pub(super) type PlainRun = unsafe fn(&[[i16; GROUP]], &[[i16; BLOCK]], usize, u32, &mut Top2<i32>);

/// [`F32Run`] on pairs of consecutive dimensions (x86 `vpmaddwd`): queries
/// `[k / 2][q][k % 2]` as i16, tile blocks `[k / 2][row]` with both dimensions of a row
/// in one i32 (low half first), ready for a 32-bit broadcast.
///
/// # Safety
/// As for [`F32Run`].
pub(super) type PairRun =
    unsafe fn(&[[i16; 2 * GROUP]], &[[i32; BLOCK]], usize, u32, &mut Top2<i32>);

/// [`F32Run`] on quads of consecutive dimensions (AArch64 `sdot`): queries
/// `[k / 4][q][k % 4]`, tile blocks `[k / 4][row][k % 4]`, all i8.
///
/// # Safety
/// As for [`F32Run`].
pub(super) type QuadRun =
    unsafe fn(&[[i8; 4 * GROUP]], &[[i8; 4 * BLOCK]], usize, u32, &mut Top2<i32>);

/// An f32 kernel and the f16 converter that fills its tiles.
#[derive(Debug, Clone, Copy)]
pub(super) struct F32Kernel {
    pub name: &'static str,
    pub run: F32Run,
    pub convert: F16Convert,
}

/// An integer kernel, by the layout it reads.
#[derive(Debug, Clone, Copy)]
pub(super) enum IntKernel {
    Plain(PlainRun),
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    Pairs(PairRun),
    #[cfg_attr(not(target_arch = "aarch64"), allow(dead_code))]
    Quads(QuadRun),
}

/// A named integer kernel.
#[derive(Debug, Clone, Copy)]
pub(super) struct IntEntry {
    pub name: &'static str,
    pub kernel: IntKernel,
}

/// Packed queries and one tile for the f32 kernels.
#[derive(Debug, Clone)]
pub(super) struct F32Buffers {
    /// `groups · dim` entries: group after group.
    pub queries: Vec<[f32; GROUP]>,
    /// `blocks · dim` entries.
    pub tile: Vec<[f32; BLOCK]>,
}

impl F32Buffers {
    pub fn new(groups: usize, blocks: usize, dim: usize) -> Self {
        Self {
            queries: vec![[0.0; GROUP]; groups * dim],
            tile: vec![[0.0; BLOCK]; blocks * dim],
        }
    }

    /// Writes query `q`'s values (fewer than `dim` leaves the padding as it is: zero).
    pub fn set_query(&mut self, dim: usize, q: usize, values: impl Iterator<Item = f32>) {
        let group = &mut self.queries[q / GROUP * dim..(q / GROUP + 1) * dim];
        for (unit, v) in group.iter_mut().zip(values) {
            unit[q % GROUP] = v;
        }
    }

    /// Writes tile row `slot` (as for [`Self::set_query`]).
    pub fn set_row(&mut self, dim: usize, slot: usize, values: &[f32]) {
        let block = &mut self.tile[slot / BLOCK * dim..(slot / BLOCK + 1) * dim];
        for (unit, &v) in block.iter_mut().zip(values) {
            unit[slot % BLOCK] = v;
        }
    }

    /// Runs `kernel` on query group `group` and the first `rows` rows of the tile.
    ///
    /// # Safety
    /// `kernel` must come from [`f32_kernels`]; `first_row + rows ≤ u32::MAX`.
    pub unsafe fn run(
        &self,
        kernel: F32Kernel,
        dim: usize,
        group: usize,
        rows: usize,
        first_row: u32,
        top: &mut Top2<f32>,
    ) {
        let queries = &self.queries[group * dim..(group + 1) * dim];
        let tile = &self.tile[..rows.div_ceil(BLOCK) * dim];
        // SAFETY: the caller's guarantees, and the slices follow the `F32Run` contract.
        unsafe { (kernel.run)(queries, tile, rows, first_row, top) }
    }
}

/// Packed quantised queries and one tile in an integer kernel's layout.
#[derive(Debug, Clone)]
pub(super) enum IntBuffers {
    Plain(Vec<[i16; GROUP]>, Vec<[i16; BLOCK]>),
    Pairs(Vec<[i16; 2 * GROUP]>, Vec<[i32; BLOCK]>),
    Quads(Vec<[i8; 4 * GROUP]>, Vec<[i8; 4 * BLOCK]>),
}

impl IntBuffers {
    pub fn new(kernel: IntKernel, groups: usize, blocks: usize, dim: usize) -> Self {
        match kernel {
            IntKernel::Plain(_) => IntBuffers::Plain(
                vec![[0; GROUP]; groups * dim],
                vec![[0; BLOCK]; blocks * dim],
            ),
            IntKernel::Pairs(_) => IntBuffers::Pairs(
                vec![[0; 2 * GROUP]; groups * dim / 2],
                vec![[0; BLOCK]; blocks * dim / 2],
            ),
            IntKernel::Quads(_) => IntBuffers::Quads(
                vec![[0; 4 * GROUP]; groups * dim / 4],
                vec![[0; 4 * BLOCK]; blocks * dim / 4],
            ),
        }
    }

    /// Writes query `q`'s quantised values (−127..=127; see [`F32Buffers::set_query`]).
    pub fn set_query(&mut self, dim: usize, q: usize, values: impl Iterator<Item = i8>) {
        let (g, lane) = (q / GROUP, q % GROUP);
        match self {
            IntBuffers::Plain(queries, _) => {
                for (unit, v) in queries[g * dim..(g + 1) * dim].iter_mut().zip(values) {
                    unit[lane] = i16::from(v);
                }
            }
            IntBuffers::Pairs(queries, _) => {
                let units = &mut queries[g * dim / 2..(g + 1) * dim / 2];
                for (k, v) in values.enumerate().take(dim) {
                    units[k / 2][lane * 2 + k % 2] = i16::from(v);
                }
            }
            IntBuffers::Quads(queries, _) => {
                let units = &mut queries[g * dim / 4..(g + 1) * dim / 4];
                for (k, v) in values.enumerate().take(dim) {
                    units[k / 4][lane * 4 + k % 4] = v;
                }
            }
        }
    }

    /// Writes tile row `slot` from i8 values (see [`F32Buffers::set_row`]).
    pub fn set_row(&mut self, dim: usize, slot: usize, values: &[i8]) {
        let (b, r) = (slot / BLOCK, slot % BLOCK);
        match self {
            IntBuffers::Plain(_, tile) => {
                for (unit, &v) in tile[b * dim..(b + 1) * dim].iter_mut().zip(values) {
                    unit[r] = i16::from(v);
                }
            }
            IntBuffers::Pairs(_, tile) => {
                let units = &mut tile[b * dim / 2..(b + 1) * dim / 2];
                for (unit, pair) in units.iter_mut().zip(values.chunks(2)) {
                    let lo = pair.first().map_or(0, |&v| i16::from(v) as u16);
                    let hi = pair.get(1).map_or(0, |&v| i16::from(v) as u16);
                    unit[r] = (u32::from(lo) | (u32::from(hi) << 16)) as i32;
                }
            }
            IntBuffers::Quads(_, tile) => {
                let units = &mut tile[b * dim / 4..(b + 1) * dim / 4];
                for (unit, quad) in units.iter_mut().zip(values.chunks(4)) {
                    unit[r * 4..r * 4 + quad.len()].copy_from_slice(quad);
                }
            }
        }
    }

    /// Runs `kernel` (the one these buffers were made for) as [`F32Buffers::run`] does.
    ///
    /// # Safety
    /// As for [`F32Buffers::run`], with `kernel` from [`int_kernels`].
    pub unsafe fn run(
        &self,
        kernel: IntKernel,
        dim: usize,
        group: usize,
        rows: usize,
        first_row: u32,
        top: &mut Top2<i32>,
    ) {
        let blocks = rows.div_ceil(BLOCK);
        // SAFETY: the caller's guarantees; the slices follow each kernel's contract.
        unsafe {
            match (self, kernel) {
                (IntBuffers::Plain(queries, tile), IntKernel::Plain(run)) => run(
                    &queries[group * dim..(group + 1) * dim],
                    &tile[..blocks * dim],
                    rows,
                    first_row,
                    top,
                ),
                (IntBuffers::Pairs(queries, tile), IntKernel::Pairs(run)) => run(
                    &queries[group * dim / 2..(group + 1) * dim / 2],
                    &tile[..blocks * dim / 2],
                    rows,
                    first_row,
                    top,
                ),
                (IntBuffers::Quads(queries, tile), IntKernel::Quads(run)) => run(
                    &queries[group * dim / 4..(group + 1) * dim / 4],
                    &tile[..blocks * dim / 4],
                    rows,
                    first_row,
                    top,
                ),
                // Buffers are always made for their engine's kernel.
                _ => {}
            }
        }
    }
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

    /// Runs `run` over two tiles as the search does: rows `7..7 + rows`, then the same
    /// tile again (every score ties the first pass, so only the tie rule decides).
    fn two_tiles<S: Score>(run: impl Fn(&mut Top2<S>, u32), rows: usize) -> Top2<S> {
        let mut top = Top2::EMPTY;
        run(&mut top, 7);
        run(&mut top, 7 + rows as u32);
        top
    }

    const SHAPES: [(usize, usize); 5] = [(16, 1), (16, 13), (32, 8), (128, 37), (256, 64)];

    #[test]
    fn every_f32_kernel_agrees_with_the_portable_reference() {
        let kernels = f32_kernels();
        let reference = kernels[kernels.len() - 1];
        assert_eq!(reference.name, "portable");
        let mut rng = TestRng::new(21);
        for (dim, rows) in SHAPES {
            let query: Vec<f32> = (0..GROUP * dim).map(|_| rng.normal()).collect();
            let db: Vec<f32> = (0..rows * dim).map(|_| rng.normal()).collect();
            let mut buffers = F32Buffers::new(1, rows.div_ceil(BLOCK), dim);
            for (q, values) in query.chunks_exact(dim).enumerate() {
                buffers.set_query(dim, q, values.iter().copied());
            }
            for (slot, values) in db.chunks_exact(dim).enumerate() {
                buffers.set_row(dim, slot, values);
            }
            let run_with = |kernel: F32Kernel| {
                // SAFETY: listed kernels run on this CPU; few rows.
                two_tiles(
                    |top, first| unsafe { buffers.run(kernel, dim, 0, rows, first, top) },
                    rows,
                )
            };
            let expected = run_with(reference);
            for kernel in &kernels {
                let got = run_with(*kernel);
                let name = kernel.name;
                for (lane, q) in query.chunks_exact(dim).enumerate() {
                    let (e1, e2) = (expected.best[lane], expected.second[lane]);
                    let (g1, g2) = (got.best[lane], got.second[lane]);
                    assert!((g1 - e1).abs() <= 1e-4 * (1.0 + e1.abs()), "{name} {dim}");
                    assert!((g2 - e2).abs() <= 1e-4 * (1.0 + e2.abs()), "{name} {dim}");
                    // Rows agree wherever rounding cannot reorder them.
                    let mut scores: Vec<f32> = db
                        .chunks_exact(dim)
                        .map(|row| row.iter().zip(q).map(|(a, b)| a * b).sum())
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
        for (dim, rows) in SHAPES {
            // Extreme values on purpose: −128 in rows against ±127 queries.
            let query: Vec<i8> = (0..GROUP * dim)
                .map(|_| (rng.below(255) as i32 - 127) as i8)
                .collect();
            let db: Vec<i8> = (0..rows * dim)
                .map(|i| {
                    if i % 11 == 0 {
                        -128
                    } else {
                        rng.below(256) as u8 as i8
                    }
                })
                .collect();
            let run_with = |entry: IntEntry| {
                let mut buffers = IntBuffers::new(entry.kernel, 1, rows.div_ceil(BLOCK), dim);
                for (q, values) in query.chunks_exact(dim).enumerate() {
                    buffers.set_query(dim, q, values.iter().copied());
                }
                for (slot, values) in db.chunks_exact(dim).enumerate() {
                    buffers.set_row(dim, slot, values);
                }
                // SAFETY: listed kernels run on this CPU; few rows.
                two_tiles(
                    |top, first| unsafe { buffers.run(entry.kernel, dim, 0, rows, first, top) },
                    rows,
                )
            };
            let expected = run_with(reference);
            for (lane, q) in query.chunks_exact(dim).enumerate() {
                let exact = db
                    .chunks_exact(dim)
                    .map(|row| {
                        row.iter()
                            .zip(q)
                            .map(|(&a, &b)| i32::from(a) * i32::from(b))
                            .sum::<i32>()
                    })
                    .max();
                assert_eq!(Some(expected.best[lane]), exact, "portable, dim {dim}");
            }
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
        eprintln!("kernels on this CPU: f32 {names:?}, integer {int_names:?}");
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
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512bw") {
            assert_eq!(int_names[0], "avx512bw");
        }
        #[cfg(target_arch = "aarch64")]
        {
            assert_eq!(names[0], "neon");
            let sdot = std::arch::is_aarch64_feature_detected!("dotprod");
            assert_eq!(int_names[0], if sdot { "sdot" } else { "neon" });
        }
    }
}
