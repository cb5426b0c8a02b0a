//! 2D-3D descriptor matching with the landmark-aware ratio test (HF-Net, section 3.3), and
//! the dot-product kernels that retrieval shares.
//!
//! Matching is the most expensive CPU stage of a frame after inference, so it is computed as
//! one blocked matrix product between L2-normalised query and database descriptors:
//! database rows are converted once per tile into a packed, transposed scratch panel
//! (`dim × PANEL_ROWS`), queries are packed once per call into blocks of `QUERY_BLOCK`, and a
//! register-blocked micro-kernel accumulates `QUERY_BLOCK × PANEL_ROWS` dot products with
//! fixed-size arrays that LLVM turns into vector multiply-adds (NEON on the boards). Nearest
//! neighbours are found by largest dot product, because on unit vectors
//! `‖q − d‖² = 2 − 2·q·d`.
//!
//! The i8 path quantises each query once (per-query scale, symmetric, 127 levels) and
//! accumulates exact integer dot products in i32, so the ranking among database rows is that
//! of the quantised vectors and only the final distances are scaled back to floats.

use half::f16;
use half::slice::HalfFloatSliceExt;

/// Database rows per packed panel: the micro-kernel's vector width (4 NEON registers of f32).
const PANEL_ROWS: usize = 16;
/// Queries per packed block: the micro-kernel's register-blocking height. `QUERY_BLOCK ×
/// PANEL_ROWS` accumulators (16 NEON registers) leave room for the panel loads in the 32
/// vector registers of AArch64.
const QUERY_BLOCK: usize = 4;
/// Largest dimension for which the i8 kernel's i32 accumulation cannot overflow:
/// `127 · 128 · dim < 2³¹`.
pub const MAX_I8_DIM: usize = 131_072;
/// Database rows converted per tile when the caller has no better figure: 256 rows of 128-d
/// f32 are 128 KiB, which stays in the L2 cache of the boards while every query block
/// sweeps it.
pub const DEFAULT_TILE_ROWS: usize = 256;
/// Symmetric quantisation range of the i8 query.
const I8_LEVELS: f32 = 127.0;

/// Reference descriptors exactly as the map file stores them: `n × dim`, row-major.
///
/// The map reader hands these slices straight out of an mmap, so the matcher never copies
/// the database; it converts one tile at a time into its own scratch.
#[derive(Debug, Clone, Copy)]
pub enum DbDescriptors<'a> {
    /// Full-precision rows.
    F32(&'a [f32]),
    /// Half-precision rows (half the map size, converted to f32 per tile).
    F16(&'a [f16]),
    /// Quantised rows; the real value of element `x` is `x as f32 * scale`.
    I8 {
        /// Row-major quantised values.
        data: &'a [i8],
        /// Dequantisation factor shared by every element.
        scale: f32,
    },
}

impl DbDescriptors<'_> {
    /// Number of scalar values stored (rows × dim).
    pub fn value_count(&self) -> usize {
        match self {
            DbDescriptors::F32(values) => values.len(),
            DbDescriptors::F16(values) => values.len(),
            DbDescriptors::I8 { data, .. } => data.len(),
        }
    }

    /// Short encoding name for logs and errors.
    pub fn encoding(&self) -> &'static str {
        match self {
            DbDescriptors::F32(_) => "f32",
            DbDescriptors::F16(_) => "f16",
            DbDescriptors::I8 { .. } => "i8",
        }
    }

    /// Number of rows for descriptors of `dim` values, after checking that the storage is
    /// whole rows, that every row index fits a `u32` and that an i8 scale is usable.
    pub fn rows(&self, dim: usize) -> Result<usize, MatchError> {
        if dim == 0 {
            return Err(MatchError::ZeroDimension);
        }
        if let DbDescriptors::I8 { scale, .. } = self {
            if !(scale.is_finite() && *scale > 0.0) {
                return Err(MatchError::InvalidScale(*scale));
            }
            if dim > MAX_I8_DIM {
                return Err(MatchError::I8DimensionTooLarge {
                    dim,
                    max: MAX_I8_DIM,
                });
            }
        }
        rows_of(self.value_count(), dim, "database descriptors")
    }

    /// Dot product of an f32 vector with database row `row` (real values, i8 scale applied).
    ///
    /// Callers guarantee `query.len() == dim` and `row < rows`.
    pub(crate) fn row_dot(&self, query: &[f32], row: usize, dim: usize) -> f32 {
        let range = row * dim..(row + 1) * dim;
        match self {
            DbDescriptors::F32(values) => dot_f32(query, &values[range]),
            DbDescriptors::F16(values) => dot_f16(query, &values[range]),
            DbDescriptors::I8 { data, scale } => dot_i8(query, &data[range]) * *scale,
        }
    }
}

/// Everything that can be wrong with matcher input.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MatchError {
    /// A descriptor dimension of zero describes nothing.
    #[error("descriptor dimension must be positive")]
    ZeroDimension,
    /// A tile of zero rows would never advance through the database.
    #[error("matcher tile size must be positive")]
    ZeroTile,
    /// The slice is not a whole number of rows.
    #[error("{what}: {len} values is not a multiple of the descriptor dimension {dim}")]
    RaggedDescriptors {
        /// Which input.
        what: &'static str,
        /// Number of values given.
        len: usize,
        /// Expected row length.
        dim: usize,
    },
    /// More rows than `u32` indices can name.
    #[error("{what}: {rows} rows exceed the u32 index range")]
    TooManyRows {
        /// Which input.
        what: &'static str,
        /// Number of rows given.
        rows: usize,
    },
    /// The frame has more keypoints than the matcher was sized for.
    #[error("{queries} query descriptors exceed the matcher capacity of {capacity}")]
    TooManyQueries {
        /// Queries given.
        queries: usize,
        /// Capacity chosen at construction.
        capacity: usize,
    },
    /// `db_point` must name the 3D point of every database row.
    #[error("db_point has {got} entries but the database has {expected} rows")]
    PointCountMismatch {
        /// Entries in `db_point`.
        got: usize,
        /// Database rows.
        expected: usize,
    },
    /// Ratios outside (0, 1] either reject everything or accept everything.
    #[error("ratio test threshold {0} must be in (0, 1]")]
    InvalidRatio(f32),
    /// An i8 scale must turn stored integers into finite, non-degenerate values.
    #[error("i8 descriptor scale {0} must be finite and positive")]
    InvalidScale(f32),
    /// The i8 kernel accumulates in i32, which overflows past this dimension.
    #[error("descriptor dimension {dim} exceeds the i8 kernel limit of {max}")]
    I8DimensionTooLarge {
        /// Dimension given.
        dim: usize,
        /// Largest safe dimension.
        max: usize,
    },
}

/// One accepted 2D-3D correspondence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    /// Index of the query keypoint.
    pub query: u32,
    /// 3D point observed by the nearest database row.
    pub point: u32,
    /// Nearest database row.
    pub db_row: u32,
    /// L2 distance (not squared) between the query and `db_row` descriptors.
    pub distance: f32,
}

/// What happened to the queries of one matching call.
///
/// `queries == matched + rejected_by_ratio + truncated` always holds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct MatchStats {
    /// Queries examined.
    pub queries: usize,
    /// Matches written to the sink.
    pub matched: usize,
    /// Queries whose nearest two rows observe different points and fail the ratio test, or
    /// that have no second neighbour to test against (database of fewer than two rows).
    pub rejected_by_ratio: usize,
    /// Accepted matches dropped because the sink was full (the highest query indices).
    pub truncated: usize,
}

/// Fixed-capacity destination of matches: `try_push` returns `false` instead of growing.
pub trait MatchSink {
    /// Stores `m` if there is room; returns whether it was stored.
    fn try_push(&mut self, m: Match) -> bool;
}

impl<const N: usize> MatchSink for heapless::Vec<Match, N> {
    fn try_push(&mut self, m: Match) -> bool {
        self.push(m).is_ok()
    }
}

/// Heap-backed sink whose capacity is fixed at construction, for capacities too large for
/// the stack (thousands of keypoints). Pushing never reallocates.
#[derive(Debug, Clone)]
pub struct MatchBuffer {
    matches: Vec<Match>,
    capacity: usize,
}

impl MatchBuffer {
    /// Allocates room for `capacity` matches, once.
    pub fn with_capacity(capacity: usize) -> Self {
        Self {
            matches: Vec::with_capacity(capacity),
            capacity,
        }
    }

    /// Forgets the stored matches, keeping the allocation.
    pub fn clear(&mut self) {
        self.matches.clear();
    }

    /// The stored matches in insertion order.
    pub fn as_slice(&self) -> &[Match] {
        &self.matches
    }

    /// Number of stored matches.
    pub fn len(&self) -> usize {
        self.matches.len()
    }

    /// Whether nothing is stored.
    pub fn is_empty(&self) -> bool {
        self.matches.is_empty()
    }

    /// Most matches this buffer will ever hold.
    pub fn capacity(&self) -> usize {
        self.capacity
    }
}

impl MatchSink for MatchBuffer {
    fn try_push(&mut self, m: Match) -> bool {
        if self.matches.len() < self.capacity {
            self.matches.push(m);
            true
        } else {
            false
        }
    }
}

/// The two best database rows of one query, by dot product (largest first).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Neighbours {
    best: f32,
    best_row: u32,
    second: f32,
    second_row: u32,
}

impl Neighbours {
    const EMPTY: Self = Self {
        best: f32::NEG_INFINITY,
        best_row: u32::MAX,
        second: f32::NEG_INFINITY,
        second_row: u32::MAX,
    };

    /// Strict comparisons: rows arrive in ascending order, so ties keep the lower row, which
    /// makes every encoding and tile size deterministic. NaN scores never enter.
    #[inline(always)]
    fn offer(&mut self, score: f32, row: u32) {
        if score > self.best {
            self.second = self.best;
            self.second_row = self.best_row;
            self.best = score;
            self.best_row = row;
        } else if score > self.second {
            self.second = score;
            self.second_row = row;
        }
    }

    fn has_second(&self) -> bool {
        self.second_row != u32::MAX
    }
}

/// Squared L2 distance between unit vectors from their dot product.
#[inline]
fn squared_distance(dot: f32) -> f32 {
    (2.0 - 2.0 * dot).max(0.0)
}

/// Nearest-two search over packed tiles; the engine behind [`LandmarkMatcher`] and
/// [`mutual_nn_ratio`]. All buffers are sized at construction.
#[derive(Debug, Clone)]
struct NearestTwo {
    dim: usize,
    max_queries: usize,
    tile_rows: usize,
    /// Queries packed as blocks of `[dim][QUERY_BLOCK]`, zero-padded to whole blocks.
    query_f32: Vec<f32>,
    /// Quantised queries in the same layout (values in −127..=127, widened to i16).
    query_i16: Vec<i16>,
    /// Per-query factor turning quantised values back into real ones.
    query_scale: Vec<f32>,
    /// One tile of database rows packed as panels of `[dim][PANEL_ROWS]`.
    panels_f32: Vec<f32>,
    /// The same for the i8 path, widened to i16 for the multiply-accumulate-long kernel.
    panels_i16: Vec<i16>,
    /// Row-major f32 copy of one panel of f16 rows (the bulk converter's destination).
    converted_rows: Vec<f32>,
    /// Result per query.
    neighbours: Vec<Neighbours>,
}

impl NearestTwo {
    fn new(max_queries: usize, dim: usize, tile: usize) -> Result<Self, MatchError> {
        if dim == 0 {
            return Err(MatchError::ZeroDimension);
        }
        if tile == 0 {
            return Err(MatchError::ZeroTile);
        }
        let tile_rows = tile.div_ceil(PANEL_ROWS) * PANEL_ROWS;
        let padded_queries = max_queries.div_ceil(QUERY_BLOCK) * QUERY_BLOCK;
        Ok(Self {
            dim,
            max_queries,
            tile_rows,
            query_f32: vec![0.0; padded_queries * dim],
            query_i16: vec![0; padded_queries * dim],
            query_scale: vec![0.0; max_queries],
            panels_f32: vec![0.0; tile_rows * dim],
            panels_i16: vec![0; tile_rows * dim],
            converted_rows: vec![0.0; PANEL_ROWS * dim],
            neighbours: vec![Neighbours::EMPTY; max_queries],
        })
    }

    /// Query count after validating `query` against this engine.
    fn query_rows(&self, query: &[f32]) -> Result<usize, MatchError> {
        let queries = rows_of(query.len(), self.dim, "query descriptors")?;
        if queries > self.max_queries {
            return Err(MatchError::TooManyQueries {
                queries,
                capacity: self.max_queries,
            });
        }
        Ok(queries)
    }

    /// Fills `self.neighbours[..queries]` with real-valued dot products (i8 scales applied).
    /// Inputs are validated by the caller.
    fn search(&mut self, query: &[f32], queries: usize, db: DbDescriptors<'_>, rows: usize) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: both features were detected just above.
            return unsafe { self.search_avx2_fma(query, queries, db, rows) };
        }
        self.search_with::<false>(query, queries, db, rows);
    }

    /// [`Self::search`] compiled for AVX2 and FMA. x86 builds target the x86-64 baseline
    /// (SSE2), which gives the kernel half the vector width and no fused multiply-add; the
    /// boards' NEON has both in its baseline, so only x86 needs this second copy.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn search_avx2_fma(
        &mut self,
        query: &[f32],
        queries: usize,
        db: DbDescriptors<'_>,
        rows: usize,
    ) {
        self.search_with::<true>(query, queries, db, rows);
    }

    /// The search itself, inlined into each compiled copy; `AVX2` selects the AVX2 + FMA
    /// kernels, so it may be true only where both were detected ([`Self::search_avx2_fma`]).
    #[inline(always)]
    fn search_with<const AVX2: bool>(
        &mut self,
        query: &[f32],
        queries: usize,
        db: DbDescriptors<'_>,
        rows: usize,
    ) {
        let dim = self.dim;
        self.neighbours[..queries].fill(Neighbours::EMPTY);
        if queries == 0 || rows == 0 {
            return;
        }
        let blocks = queries.div_ceil(QUERY_BLOCK);
        match db {
            DbDescriptors::F32(_) | DbDescriptors::F16(_) => {
                pack_queries_f32(
                    query,
                    queries,
                    dim,
                    &mut self.query_f32[..blocks * QUERY_BLOCK * dim],
                );
            }
            DbDescriptors::I8 { .. } => {
                quantise_queries(
                    query,
                    queries,
                    dim,
                    &mut self.query_i16[..blocks * QUERY_BLOCK * dim],
                    &mut self.query_scale[..queries],
                );
            }
        }

        let panel_len = PANEL_ROWS * dim;
        let block_len = QUERY_BLOCK * dim;
        let mut tile_start = 0;
        while tile_start < rows {
            let tile_len = self.tile_rows.min(rows - tile_start);
            let panels = tile_len.div_ceil(PANEL_ROWS);
            for panel in 0..panels {
                let first = tile_start + panel * PANEL_ROWS;
                let count = PANEL_ROWS.min(rows - first);
                let values = first * dim..(first + count) * dim;
                let dst = panel * panel_len..(panel + 1) * panel_len;
                match db {
                    DbDescriptors::F32(src) => {
                        pack_panel_f32(&src[values], count, dim, &mut self.panels_f32[dst])
                    }
                    DbDescriptors::F16(src) => {
                        let converted = &mut self.converted_rows[..count * dim];
                        src[values].convert_to_f32_slice(converted);
                        pack_panel_f32(converted, count, dim, &mut self.panels_f32[dst]);
                    }
                    DbDescriptors::I8 { data, .. } => {
                        pack_panel_i16(&data[values], count, dim, &mut self.panels_i16[dst]);
                    }
                }
            }

            for block in 0..blocks {
                let first_query = block * QUERY_BLOCK;
                let states =
                    &mut self.neighbours[first_query..queries.min(first_query + QUERY_BLOCK)];
                for panel in 0..panels {
                    let first = tile_start + panel * PANEL_ROWS;
                    let valid = PANEL_ROWS.min(rows - first);
                    let panel_range = panel * panel_len..(panel + 1) * panel_len;
                    let block_range = block * block_len..(block + 1) * block_len;
                    let scores = match db {
                        DbDescriptors::F32(_) | DbDescriptors::F16(_) => kernel_f32::<AVX2>(
                            &self.query_f32[block_range],
                            &self.panels_f32[panel_range],
                        ),
                        DbDescriptors::I8 { .. } => {
                            let acc = kernel_i16::<AVX2>(
                                &self.query_i16[block_range],
                                &self.panels_i16[panel_range],
                            );
                            acc.map(|lane| lane.map(|x| x as f32))
                        }
                    };
                    // Row indices fit u32: `rows` was validated by the caller.
                    update_neighbours(states, &scores, valid, first as u32);
                }
            }
            tile_start += tile_len;
        }

        if let DbDescriptors::I8 { scale, .. } = db {
            // Integer scores ranked the rows (exactly up to dim 1032, where i32 → f32 stops
            // being exact); only now turn them into real dot products.
            for (state, query_scale) in self.neighbours[..queries]
                .iter_mut()
                .zip(&self.query_scale[..queries])
            {
                let factor = query_scale * scale;
                state.best *= factor;
                state.second *= factor;
            }
        }
    }
}

/// Register-blocked `QUERY_BLOCK × PANEL_ROWS` dot products over one packed query block
/// (`[dim][QUERY_BLOCK]`) and one packed panel (`[dim][PANEL_ROWS]`). No horizontal sums:
/// each step broadcasts one query value against a whole vector of database rows.
///
/// Written with intrinsics for NEON and AVX2: LLVM compiled the portable form to scalar
/// multiply-adds on both (`fmadd s…` on AArch64, `vfmadd231ss` on x86), with the
/// accumulators spilled on x86.
#[inline(always)]
fn kernel_f32<const AVX2: bool>(block: &[f32], panel: &[f32]) -> [[f32; PANEL_ROWS]; QUERY_BLOCK] {
    #[cfg(target_arch = "x86_64")]
    if AVX2 {
        // SAFETY: callers pass `AVX2 = true` only where AVX2 and FMA were detected
        // (`search_avx2_fma`, and the kernel test).
        return unsafe { kernel_f32_avx2(block, panel) };
    }
    #[cfg(target_arch = "aarch64")]
    {
        // SAFETY: NEON is part of the AArch64 baseline every aarch64 target of ours has.
        unsafe { kernel_f32_neon(block, panel) }
    }
    #[cfg(not(target_arch = "aarch64"))]
    {
        kernel_f32_portable(block, panel)
    }
}

/// [`kernel_f32`] on NEON: the 4 × 16 accumulators are 16 `float32x4_t` registers, the panel
/// step 4 more, out of AArch64's 32.
#[cfg(target_arch = "aarch64")]
#[target_feature(enable = "neon")]
#[inline]
fn kernel_f32_neon(block: &[f32], panel: &[f32]) -> [[f32; PANEL_ROWS]; QUERY_BLOCK] {
    use std::arch::aarch64::{float32x4_t, vdupq_n_f32, vfmaq_n_f32, vld1q_f32, vst1q_f32};
    const LANES: usize = 4;
    const VECTORS: usize = PANEL_ROWS / LANES;
    let (block, _) = block.as_chunks::<QUERY_BLOCK>();
    let (panel, _) = panel.as_chunks::<PANEL_ROWS>();
    let mut acc: [[float32x4_t; VECTORS]; QUERY_BLOCK] = [[vdupq_n_f32(0.0); VECTORS]; QUERY_BLOCK];
    for (q, d) in block.iter().zip(panel) {
        // SAFETY: `d` holds PANEL_ROWS = VECTORS · LANES values, so every load is in bounds.
        let d: [float32x4_t; VECTORS] =
            std::array::from_fn(|v| unsafe { vld1q_f32(d.as_ptr().add(v * LANES)) });
        for (acc_row, &q_value) in acc.iter_mut().zip(q) {
            for (a, &d_vector) in acc_row.iter_mut().zip(&d) {
                *a = vfmaq_n_f32(*a, d_vector, q_value);
            }
        }
    }
    let mut out = [[0.0f32; PANEL_ROWS]; QUERY_BLOCK];
    for (out_row, acc_row) in out.iter_mut().zip(&acc) {
        for (v, &a) in acc_row.iter().enumerate() {
            // SAFETY: `out_row` holds VECTORS · LANES values, so every store is in bounds.
            unsafe { vst1q_f32(out_row.as_mut_ptr().add(v * LANES), a) };
        }
    }
    out
}

/// [`kernel_f32`] on AVX2 + FMA: the 4 × 16 accumulators are 8 `__m256` registers.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn kernel_f32_avx2(block: &[f32], panel: &[f32]) -> [[f32; PANEL_ROWS]; QUERY_BLOCK] {
    use std::arch::x86_64::{
        __m256, _mm256_fmadd_ps, _mm256_loadu_ps, _mm256_set1_ps, _mm256_setzero_ps,
        _mm256_storeu_ps,
    };
    const LANES: usize = 8;
    const VECTORS: usize = PANEL_ROWS / LANES;
    let (block, _) = block.as_chunks::<QUERY_BLOCK>();
    let (panel, _) = panel.as_chunks::<PANEL_ROWS>();
    let mut acc: [[__m256; VECTORS]; QUERY_BLOCK] = [[_mm256_setzero_ps(); VECTORS]; QUERY_BLOCK];
    for (q, d) in block.iter().zip(panel) {
        // SAFETY: `d` holds PANEL_ROWS = VECTORS · LANES values, so every load is in bounds.
        let d: [__m256; VECTORS] =
            std::array::from_fn(|v| unsafe { _mm256_loadu_ps(d.as_ptr().add(v * LANES)) });
        for (acc_row, &q_value) in acc.iter_mut().zip(q) {
            let q_vector = _mm256_set1_ps(q_value);
            for (a, &d_vector) in acc_row.iter_mut().zip(&d) {
                *a = _mm256_fmadd_ps(q_vector, d_vector, *a);
            }
        }
    }
    let mut out = [[0.0f32; PANEL_ROWS]; QUERY_BLOCK];
    for (out_row, acc_row) in out.iter_mut().zip(&acc) {
        for (v, &a) in acc_row.iter().enumerate() {
            // SAFETY: `out_row` holds VECTORS · LANES values, so every store is in bounds.
            unsafe { _mm256_storeu_ps(out_row.as_mut_ptr().add(v * LANES), a) };
        }
    }
    out
}

/// The portable form of [`kernel_f32`], for targets without a written kernel.
#[cfg_attr(target_arch = "aarch64", allow(dead_code))]
#[inline(always)]
fn kernel_f32_portable(block: &[f32], panel: &[f32]) -> [[f32; PANEL_ROWS]; QUERY_BLOCK] {
    let (block, _) = block.as_chunks::<QUERY_BLOCK>();
    let (panel, _) = panel.as_chunks::<PANEL_ROWS>();
    let mut acc = [[0.0f32; PANEL_ROWS]; QUERY_BLOCK];
    for (q, d) in block.iter().zip(panel) {
        for (acc_row, &q_value) in acc.iter_mut().zip(q) {
            for (a, &d_value) in acc_row.iter_mut().zip(d) {
                *a = fmadd(q_value, d_value, *a);
            }
        }
    }
    acc
}

/// Integer twin of [`kernel_f32`]: i16 inputs holding i8 values, exact i32 accumulation
/// ([`MAX_I8_DIM`] rules overflow out), with intrinsics for the same reason.
#[inline(always)]
fn kernel_i16<const AVX2: bool>(block: &[i16], panel: &[i16]) -> [[i32; PANEL_ROWS]; QUERY_BLOCK] {
    #[cfg(target_arch = "x86_64")]
    if AVX2 {
        // SAFETY: as in `kernel_f32` (the i16 kernel needs AVX2 only).
        return unsafe { kernel_i16_avx2(block, panel) };
    }
    #[cfg(target_arch = "aarch64")]
    {
        // SAFETY: NEON is part of the AArch64 baseline every aarch64 target of ours has.
        unsafe { kernel_i16_neon(block, panel) }
    }
    #[cfg(not(target_arch = "aarch64"))]
    {
        kernel_i16_portable(block, panel)
    }
}

/// [`kernel_i16`] on NEON: widening multiply-accumulate (`smlal`) into 16 `int32x4_t`.
#[cfg(target_arch = "aarch64")]
#[target_feature(enable = "neon")]
#[inline]
fn kernel_i16_neon(block: &[i16], panel: &[i16]) -> [[i32; PANEL_ROWS]; QUERY_BLOCK] {
    use std::arch::aarch64::{int16x4_t, int32x4_t, vdupq_n_s32, vld1_s16, vmlal_n_s16, vst1q_s32};
    const LANES: usize = 4;
    const VECTORS: usize = PANEL_ROWS / LANES;
    let (block, _) = block.as_chunks::<QUERY_BLOCK>();
    let (panel, _) = panel.as_chunks::<PANEL_ROWS>();
    let mut acc: [[int32x4_t; VECTORS]; QUERY_BLOCK] = [[vdupq_n_s32(0); VECTORS]; QUERY_BLOCK];
    for (q, d) in block.iter().zip(panel) {
        // SAFETY: `d` holds PANEL_ROWS = VECTORS · LANES values, so every load is in bounds.
        let d: [int16x4_t; VECTORS] =
            std::array::from_fn(|v| unsafe { vld1_s16(d.as_ptr().add(v * LANES)) });
        for (acc_row, &q_value) in acc.iter_mut().zip(q) {
            for (a, &d_vector) in acc_row.iter_mut().zip(&d) {
                *a = vmlal_n_s16(*a, d_vector, q_value);
            }
        }
    }
    let mut out = [[0i32; PANEL_ROWS]; QUERY_BLOCK];
    for (out_row, acc_row) in out.iter_mut().zip(&acc) {
        for (v, &a) in acc_row.iter().enumerate() {
            // SAFETY: `out_row` holds VECTORS · LANES values, so every store is in bounds.
            unsafe { vst1q_s32(out_row.as_mut_ptr().add(v * LANES), a) };
        }
    }
    out
}

/// [`kernel_i16`] on AVX2: rows widened to i32 once per step, 8 `__m256i` accumulators.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn kernel_i16_avx2(block: &[i16], panel: &[i16]) -> [[i32; PANEL_ROWS]; QUERY_BLOCK] {
    use std::arch::x86_64::{
        __m128i, __m256i, _mm_loadu_si128, _mm256_add_epi32, _mm256_cvtepi16_epi32,
        _mm256_mullo_epi32, _mm256_set1_epi32, _mm256_setzero_si256, _mm256_storeu_si256,
    };
    const LANES: usize = 8;
    const VECTORS: usize = PANEL_ROWS / LANES;
    let (block, _) = block.as_chunks::<QUERY_BLOCK>();
    let (panel, _) = panel.as_chunks::<PANEL_ROWS>();
    let mut acc: [[__m256i; VECTORS]; QUERY_BLOCK] =
        [[_mm256_setzero_si256(); VECTORS]; QUERY_BLOCK];
    for (q, d) in block.iter().zip(panel) {
        // SAFETY: `d` holds PANEL_ROWS = VECTORS · LANES values, so every 8-lane load is in
        // bounds; unaligned loads need no alignment.
        let d: [__m256i; VECTORS] = std::array::from_fn(|v| unsafe {
            _mm256_cvtepi16_epi32(_mm_loadu_si128(d.as_ptr().add(v * LANES).cast::<__m128i>()))
        });
        for (acc_row, &q_value) in acc.iter_mut().zip(q) {
            let q_vector = _mm256_set1_epi32(i32::from(q_value));
            for (a, &d_vector) in acc_row.iter_mut().zip(&d) {
                *a = _mm256_add_epi32(*a, _mm256_mullo_epi32(q_vector, d_vector));
            }
        }
    }
    let mut out = [[0i32; PANEL_ROWS]; QUERY_BLOCK];
    for (out_row, acc_row) in out.iter_mut().zip(&acc) {
        for (v, &a) in acc_row.iter().enumerate() {
            // SAFETY: `out_row` holds VECTORS · LANES values, so every store is in bounds.
            unsafe {
                _mm256_storeu_si256(out_row.as_mut_ptr().add(v * LANES).cast::<__m256i>(), a)
            };
        }
    }
    out
}

/// The portable form of [`kernel_i16`]. Wrapping arithmetic only so the overflow checks of
/// debug builds stay out of the loop.
#[cfg_attr(target_arch = "aarch64", allow(dead_code))]
#[inline(always)]
fn kernel_i16_portable(block: &[i16], panel: &[i16]) -> [[i32; PANEL_ROWS]; QUERY_BLOCK] {
    let (block, _) = block.as_chunks::<QUERY_BLOCK>();
    let (panel, _) = panel.as_chunks::<PANEL_ROWS>();
    let mut acc = [[0i32; PANEL_ROWS]; QUERY_BLOCK];
    for (q, d) in block.iter().zip(panel) {
        for (acc_row, &q_value) in acc.iter_mut().zip(q) {
            for (a, &d_value) in acc_row.iter_mut().zip(d) {
                *a = a.wrapping_add(i32::from(q_value).wrapping_mul(i32::from(d_value)));
            }
        }
    }
    acc
}

/// Folds one kernel result into the per-query state. Most panels cannot beat the current
/// second best once the search is under way, so a cheap maximum skips them.
#[inline(always)]
fn update_neighbours(
    states: &mut [Neighbours],
    scores: &[[f32; PANEL_ROWS]; QUERY_BLOCK],
    valid: usize,
    first_row: u32,
) {
    for (state, row_scores) in states.iter_mut().zip(scores) {
        let row_scores = &row_scores[..valid];
        let top = row_scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        if top > state.second {
            for (offset, &score) in (0u32..).zip(row_scores) {
                state.offer(score, first_row + offset);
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

/// Transposes up to `QUERY_BLOCK` queries at a time into `[dim][QUERY_BLOCK]` blocks,
/// zero-padding the last block.
fn pack_queries_f32(query: &[f32], queries: usize, dim: usize, out: &mut [f32]) {
    for (block_index, block) in out.chunks_exact_mut(QUERY_BLOCK * dim).enumerate() {
        for lane in 0..QUERY_BLOCK {
            let q = block_index * QUERY_BLOCK + lane;
            if q < queries {
                let src = &query[q * dim..(q + 1) * dim];
                for (d, &value) in src.iter().enumerate() {
                    block[d * QUERY_BLOCK + lane] = value;
                }
            } else {
                for d in 0..dim {
                    block[d * QUERY_BLOCK + lane] = 0.0;
                }
            }
        }
    }
}

/// Symmetric per-query quantisation to −127..=127 in the packed block layout. A query of all
/// zeros (or without finite values) gets scale 0 and scores 0 against every row.
fn quantise_queries(
    query: &[f32],
    queries: usize,
    dim: usize,
    out: &mut [i16],
    scales: &mut [f32],
) {
    for (block_index, block) in out.chunks_exact_mut(QUERY_BLOCK * dim).enumerate() {
        for lane in 0..QUERY_BLOCK {
            let q = block_index * QUERY_BLOCK + lane;
            if q < queries {
                let src = &query[q * dim..(q + 1) * dim];
                let max_abs = src.iter().fold(0.0f32, |m, v| m.max(v.abs()));
                let scale = if max_abs.is_finite() && max_abs > 0.0 {
                    max_abs / I8_LEVELS
                } else {
                    0.0
                };
                let inverse = if scale > 0.0 { 1.0 / scale } else { 0.0 };
                for (d, &value) in src.iter().enumerate() {
                    // `as` saturates and maps NaN to 0; the clamp keeps the range symmetric.
                    block[d * QUERY_BLOCK + lane] =
                        (value * inverse).round().clamp(-I8_LEVELS, I8_LEVELS) as i16;
                }
                scales[q] = scale;
            } else {
                for d in 0..dim {
                    block[d * QUERY_BLOCK + lane] = 0;
                }
            }
        }
    }
}

/// Transposes `count ≤ PANEL_ROWS` row-major rows into one `[dim][PANEL_ROWS]` panel,
/// zero-padding missing rows (their scores are never read).
fn pack_panel_f32(rows: &[f32], count: usize, dim: usize, panel: &mut [f32]) {
    for lane in 0..PANEL_ROWS {
        if lane < count {
            for (d, &value) in rows[lane * dim..(lane + 1) * dim].iter().enumerate() {
                panel[d * PANEL_ROWS + lane] = value;
            }
        } else {
            for d in 0..dim {
                panel[d * PANEL_ROWS + lane] = 0.0;
            }
        }
    }
}

/// i8 twin of [`pack_panel_f32`], widening to i16.
fn pack_panel_i16(rows: &[i8], count: usize, dim: usize, panel: &mut [i16]) {
    for lane in 0..PANEL_ROWS {
        if lane < count {
            for (d, &value) in rows[lane * dim..(lane + 1) * dim].iter().enumerate() {
                panel[d * PANEL_ROWS + lane] = i16::from(value);
            }
        } else {
            for d in 0..dim {
                panel[d * PANEL_ROWS + lane] = 0;
            }
        }
    }
}

/// Row count of `len` values of `dim`-dimensional rows, or why there is none.
fn rows_of(len: usize, dim: usize, what: &'static str) -> Result<usize, MatchError> {
    if dim == 0 {
        return Err(MatchError::ZeroDimension);
    }
    if !len.is_multiple_of(dim) {
        return Err(MatchError::RaggedDescriptors { what, len, dim });
    }
    let rows = len / dim;
    if u32::try_from(rows).is_err() {
        return Err(MatchError::TooManyRows { what, rows });
    }
    Ok(rows)
}

fn check_ratio(ratio: f32) -> Result<(), MatchError> {
    if ratio > 0.0 && ratio <= 1.0 {
        Ok(())
    } else {
        Err(MatchError::InvalidRatio(ratio))
    }
}

/// Per-frame 2D-3D matcher: every scratch buffer is allocated in [`LandmarkMatcher::new`],
/// and [`LandmarkMatcher::match_landmark_aware`] never allocates.
#[derive(Debug, Clone)]
pub struct LandmarkMatcher {
    engine: NearestTwo,
}

impl LandmarkMatcher {
    /// Sizes the matcher for frames of up to `max_queries` descriptors of `dim` values,
    /// converting `tile` database rows at a time (rounded up to a multiple of 16;
    /// [`DEFAULT_TILE_ROWS`] suits 128–256-d descriptors on the boards).
    pub fn new(max_queries: usize, dim: usize, tile: usize) -> Result<Self, MatchError> {
        Ok(Self {
            engine: NearestTwo::new(max_queries, dim, tile)?,
        })
    }

    /// Descriptor dimension this matcher was built for.
    pub fn dim(&self) -> usize {
        self.engine.dim
    }

    /// Most query descriptors accepted per call.
    pub fn max_queries(&self) -> usize {
        self.engine.max_queries
    }

    /// Database rows converted per tile (a multiple of 16).
    pub fn tile_rows(&self) -> usize {
        self.engine.tile_rows
    }

    /// Matches each query (`nq × dim`, L2-normalised) to its nearest database row with the
    /// landmark-aware ratio test, appending at most one [`Match`] per query to `out`, in
    /// ascending query order.
    ///
    /// Rule, per query, with `d1 ≤ d2` the L2 distances to the two nearest database rows:
    /// - both rows observe the same 3D point (`db_point` equal): accepted without a ratio
    ///   test, because their similarity is not ambiguity about the landmark;
    /// - otherwise accepted only if `d1 < ratio · d2` — on distances, not squared distances
    ///   (HF-Net uses 0.9). It is evaluated as `d1² < ratio² · d2²`, which is equivalent.
    ///
    /// The second neighbour is the second-nearest *row*, not the nearest row of a different
    /// point. A database of fewer than two rows offers no second neighbour, so every query
    /// is rejected. Ties go to the lower row index. Database rows are assumed L2-normalised
    /// (the map compiler writes them so); distances come from `2 − 2·dot`.
    ///
    /// When `out` fills up, later accepted matches are dropped and counted in
    /// [`MatchStats::truncated`].
    pub fn match_landmark_aware<S: MatchSink + ?Sized>(
        &mut self,
        query: &[f32],
        db: DbDescriptors<'_>,
        db_point: &[u32],
        ratio: f32,
        out: &mut S,
    ) -> Result<MatchStats, MatchError> {
        check_ratio(ratio)?;
        let queries = self.engine.query_rows(query)?;
        let rows = db.rows(self.engine.dim)?;
        if db_point.len() != rows {
            return Err(MatchError::PointCountMismatch {
                got: db_point.len(),
                expected: rows,
            });
        }
        self.engine.search(query, queries, db, rows);

        let ratio_squared = ratio * ratio;
        let mut stats = MatchStats {
            queries,
            ..MatchStats::default()
        };
        for (query_index, found) in (0u32..).zip(&self.engine.neighbours[..queries]) {
            if !found.has_second() {
                stats.rejected_by_ratio += 1;
                continue;
            }
            let point = db_point[found.best_row as usize];
            let same_point = point == db_point[found.second_row as usize];
            let d1_squared = squared_distance(found.best);
            let distinctive = d1_squared < ratio_squared * squared_distance(found.second);
            if !same_point && !distinctive {
                stats.rejected_by_ratio += 1;
                continue;
            }
            let accepted = Match {
                query: query_index,
                point,
                db_row: found.best_row,
                distance: d1_squared.sqrt(),
            };
            if out.try_push(accepted) {
                stats.matched += 1;
            } else {
                stats.truncated += 1;
            }
        }
        Ok(stats)
    }
}

/// Mutual nearest neighbours with Lowe's ratio test between the descriptors of two images
/// (`a`: `na × dim`, `b`: `nb × dim`, both L2-normalised), for the host map compiler.
///
/// Returns `(i, j)` pairs, ascending in `i`, where row `j` of `b` is the nearest to row `i`
/// of `a`, row `i` is the nearest to row `j`, and `d1 < ratio · d2` for `i`'s two nearest
/// rows of `b` (on distances, not squared). With fewer than two rows in `b` there is no ratio
/// test to pass and nothing is returned.
///
/// Host-side: it allocates two search engines sized to the inputs and the result vector.
/// The two directions run as separate searches over the same kernels.
pub fn mutual_nn_ratio(
    a: &[f32],
    b: &[f32],
    dim: usize,
    ratio: f32,
) -> Result<Vec<(u32, u32)>, MatchError> {
    check_ratio(ratio)?;
    let rows_a = rows_of(a.len(), dim, "first image descriptors")?;
    let rows_b = rows_of(b.len(), dim, "second image descriptors")?;
    if rows_a == 0 || rows_b < 2 {
        return Ok(Vec::new());
    }
    let mut forward = NearestTwo::new(rows_a, dim, DEFAULT_TILE_ROWS)?;
    forward.search(a, rows_a, DbDescriptors::F32(b), rows_b);
    let mut backward = NearestTwo::new(rows_b, dim, DEFAULT_TILE_ROWS)?;
    backward.search(b, rows_b, DbDescriptors::F32(a), rows_a);

    let ratio_squared = ratio * ratio;
    let mut pairs = Vec::new();
    for (i, found) in (0u32..).zip(&forward.neighbours[..rows_a]) {
        let j = found.best_row;
        let mutual = backward.neighbours[j as usize].best_row == i;
        if mutual && squared_distance(found.best) < ratio_squared * squared_distance(found.second) {
            pairs.push((i, j));
        }
    }
    Ok(pairs)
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

#[cfg(test)]
pub(crate) mod test_support {
    //! Deterministic random data for tests, without an external RNG crate, and an
    //! allocation counter proving that hot paths never touch the heap.

    pub use hfloc_testkit::allocations_during;

    #[global_allocator]
    static COUNTING_ALLOCATOR: hfloc_testkit::CountingAllocator = hfloc_testkit::CountingAllocator;

    /// SplitMix64: tiny, well-mixed, reproducible.
    #[derive(Debug, Clone)]
    pub struct TestRng(u64);

    impl TestRng {
        pub fn new(seed: u64) -> Self {
            Self(seed)
        }

        pub fn next_u64(&mut self) -> u64 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^ (z >> 31)
        }

        /// Uniform in [0, 1).
        pub fn uniform(&mut self) -> f32 {
            (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
        }

        /// Standard normal (Box-Muller).
        pub fn normal(&mut self) -> f32 {
            let u1 = self.uniform().max(1e-7);
            let u2 = self.uniform();
            (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
        }

        pub fn below(&mut self, n: u32) -> u32 {
            (self.next_u64() % u64::from(n)) as u32
        }
    }

    pub fn normalise(v: &mut [f32]) {
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        if norm > 0.0 {
            v.iter_mut().for_each(|x| *x /= norm);
        }
    }

    /// `rows × dim` random unit vectors.
    pub fn random_unit_rows(rng: &mut TestRng, rows: usize, dim: usize) -> Vec<f32> {
        let mut data: Vec<f32> = (0..rows * dim).map(|_| rng.normal()).collect();
        data.chunks_exact_mut(dim).for_each(normalise);
        data
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::test_support::{TestRng, allocations_during, normalise, random_unit_rows};
    use super::*;

    fn to_f16(values: &[f32]) -> Vec<f16> {
        values.iter().map(|&v| f16::from_f32(v)).collect()
    }

    fn to_i8(values: &[f32]) -> (Vec<i8>, f32) {
        let max_abs = values.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let scale = max_abs / 127.0;
        (
            values.iter().map(|v| (v / scale).round() as i8).collect(),
            scale,
        )
    }

    /// Straightforward f64 reference: every query's dot with every row, fully sorted.
    fn reference_scores(query: &[f32], db: &[f32], dim: usize) -> Vec<Vec<(f64, u32)>> {
        query
            .chunks_exact(dim)
            .map(|q| {
                let mut scores: Vec<(f64, u32)> = db
                    .chunks_exact(dim)
                    .zip(0u32..)
                    .map(|(row, index)| {
                        (
                            q.iter()
                                .zip(row)
                                .map(|(&a, &b)| f64::from(a) * f64::from(b))
                                .sum(),
                            index,
                        )
                    })
                    .collect();
                scores.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.cmp(&y.1)));
                scores
            })
            .collect()
    }

    fn run(
        matcher: &mut LandmarkMatcher,
        query: &[f32],
        db: DbDescriptors<'_>,
        points: &[u32],
        ratio: f32,
    ) -> (Vec<Match>, MatchStats) {
        let mut out = MatchBuffer::with_capacity(query.len() / matcher.dim());
        let stats = matcher
            .match_landmark_aware(query, db, points, ratio, &mut out)
            .unwrap();
        (out.as_slice().to_vec(), stats)
    }

    #[test]
    fn blocked_search_finds_the_same_two_neighbours_as_a_naive_reference() {
        let mut rng = TestRng::new(7);
        // Odd sizes on purpose: partial query blocks, partial panels, a dimension that is not a
        // multiple of 16, and tiles that do not divide the database.
        for &(queries, rows, dim, tile) in &[
            (37, 203, 37, 48),
            (64, 1000, 128, 256),
            (5, 17, 16, 1),
            (1, 2, 3, 500),
        ] {
            let query = random_unit_rows(&mut rng, queries, dim);
            let db = random_unit_rows(&mut rng, rows, dim);
            let reference = reference_scores(&query, &db, dim);
            // Both compiled copies of the search (on x86: baseline, and the AVX2 + FMA one that
            // `search` dispatches to where the CPU has them).
            let mut portable = NearestTwo::new(queries, dim, tile).unwrap();
            portable.search_with::<false>(&query, queries, DbDescriptors::F32(&db), rows);
            let mut dispatched = NearestTwo::new(queries, dim, tile).unwrap();
            dispatched.search(&query, queries, DbDescriptors::F32(&db), rows);
            let found = portable.neighbours[..queries]
                .iter()
                .chain(&dispatched.neighbours[..queries]);
            for (found, expected) in found.zip(reference.iter().cycle()) {
                let separated = expected[0].0 - expected[1].0 > 1e-4
                    && (expected.len() < 3 || expected[1].0 - expected[2].0 > 1e-4);
                if separated {
                    assert_eq!(
                        (found.best_row, found.second_row),
                        (expected[0].1, expected[1].1)
                    );
                }
                assert!((f64::from(found.best) - expected[0].0).abs() < 1e-4);
                assert!((f64::from(found.second) - expected[1].0).abs() < 1e-4);
            }
        }
    }

    #[test]
    fn simd_kernels_agree_with_the_portable_kernels() {
        #[cfg(target_arch = "x86_64")]
        if !(std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma"))
        {
            return; // this CPU only ever runs the portable kernels
        }
        let mut rng = TestRng::new(13);
        for dim in [1, 3, 16, 128, 257] {
            let block: Vec<f32> = (0..QUERY_BLOCK * dim).map(|_| rng.normal()).collect();
            let panel: Vec<f32> = (0..PANEL_ROWS * dim).map(|_| rng.normal()).collect();
            let expected = kernel_f32_portable(&block, &panel);
            // `true` selects AVX2 on x86 (detected above); aarch64 always takes NEON.
            let got = kernel_f32::<true>(&block, &panel);
            for (got_row, expected_row) in got.iter().zip(&expected) {
                for (g, e) in got_row.iter().zip(expected_row) {
                    assert!(
                        (g - e).abs() <= 1e-4 * (1.0 + e.abs()),
                        "dim {dim}: {g} vs {e}"
                    );
                }
            }
            let small = |rng: &mut TestRng| rng.below(255) as i16 - 127;
            let block: Vec<i16> = (0..QUERY_BLOCK * dim).map(|_| small(&mut rng)).collect();
            let panel: Vec<i16> = (0..PANEL_ROWS * dim).map(|_| small(&mut rng)).collect();
            assert_eq!(
                kernel_i16::<true>(&block, &panel),
                kernel_i16_portable(&block, &panel),
                "dim {dim}"
            );
        }
    }

    #[test]
    fn landmark_aware_matches_agree_with_a_naive_reference_on_random_data() {
        let mut rng = TestRng::new(11);
        let (queries, rows, dim) = (300, 700, 64);
        let db = random_unit_rows(&mut rng, rows, dim);
        // Every point seen by about three rows, so both branches of the rule are exercised.
        let points: Vec<u32> = (0..rows).map(|_| rng.below(230)).collect();
        // Queries near database rows, with enough noise that many fail the ratio test.
        let mut query = Vec::with_capacity(queries * dim);
        for _ in 0..queries {
            let base = rng.below(rows as u32) as usize;
            let noise = 0.05 + 0.25 * rng.uniform();
            let mut q: Vec<f32> = db[base * dim..(base + 1) * dim]
                .iter()
                .map(|&v| v + noise * rng.normal())
                .collect();
            normalise(&mut q);
            query.extend_from_slice(&q);
        }
        let ratio = 0.9;
        let mut matcher = LandmarkMatcher::new(queries, dim, 64).unwrap();
        let (matches, stats) = run(
            &mut matcher,
            &query,
            DbDescriptors::F32(&db),
            &points,
            ratio,
        );
        assert_eq!(
            stats.queries,
            stats.matched + stats.rejected_by_ratio + stats.truncated
        );

        let reference = reference_scores(&query, &db, dim);
        let mut checked = 0;
        let mut accepted_via_same_point = 0;
        for (q, scores) in reference.iter().enumerate() {
            let (s1, r1) = scores[0];
            let (s2, r2) = scores[1];
            let d1 = (2.0 - 2.0 * s1).max(0.0).sqrt();
            let d2 = (2.0 - 2.0 * s2).max(0.0).sqrt();
            let clear = s1 - s2 > 1e-4
                && s2 - scores[2].0 > 1e-4
                && (d1 - f64::from(ratio) * d2).abs() > 1e-4;
            if !clear {
                continue;
            }
            checked += 1;
            let same_point = points[r1 as usize] == points[r2 as usize];
            accepted_via_same_point += usize::from(same_point && d1 >= f64::from(ratio) * d2);
            let expected = same_point || d1 < f64::from(ratio) * d2;
            let got = matches.iter().find(|m| m.query as usize == q);
            assert_eq!(got.is_some(), expected, "query {q}");
            if let Some(m) = got {
                assert_eq!((m.db_row, m.point), (r1, points[r1 as usize]));
                assert!((f64::from(m.distance) - d1).abs() < 1e-3);
            }
        }
        assert!(checked > queries * 9 / 10, "only {checked} clear queries");
        assert!(stats.matched > 0 && stats.rejected_by_ratio > 0);
        assert!(
            accepted_via_same_point > 0,
            "the same-point branch was never needed"
        );
    }

    /// Database of point pairs and queries whose fate is clear-cut, so quantisation cannot
    /// change any decision.
    fn clear_margin_scene() -> ClearMarginScene {
        let mut rng = TestRng::new(3);
        let (rows, dim) = (320, 128);
        let db = random_unit_rows(&mut rng, rows, dim);
        // Rows 2k and 2k+1 observe point 1000 + k for even k; for odd k they observe
        // different points.
        let points: Vec<u32> = (0..rows as u32)
            .map(|r| {
                if (r / 2) % 2 == 0 {
                    1000 + r / 2
                } else {
                    5000 + r
                }
            })
            .collect();
        let mut query = Vec::new();
        let mut expected = Vec::new();
        let row = |r: usize| &db[r * dim..(r + 1) * dim];
        for pair in 0..rows / 2 {
            let (a, b) = (2 * pair, 2 * pair + 1);
            // 1. Close to a single row: accepted, whatever the points.
            let mut near: Vec<f32> = row(a).iter().map(|&v| v + 0.02 * rng.normal()).collect();
            normalise(&mut near);
            query.extend_from_slice(&near);
            expected.push(Some((a as u32, points[a])));
            // 2. Between two rows (barely closer to a): the ratio test fails, so it is accepted only
            //    when both rows observe the same point.
            let mut between: Vec<f32> = row(a)
                .iter()
                .zip(row(b))
                .map(|(&x, &y)| 0.51 * x + 0.49 * y)
                .collect();
            normalise(&mut between);
            query.extend_from_slice(&between);
            expected.push((points[a] == points[b]).then_some((a as u32, points[a])));
        }
        ClearMarginScene {
            db,
            points,
            query,
            expected,
        }
    }

    struct ClearMarginScene {
        db: Vec<f32>,
        points: Vec<u32>,
        query: Vec<f32>,
        /// Per query: the expected `(db_row, point)`, or `None` for a rejection.
        expected: Vec<Option<(u32, u32)>>,
    }

    #[test]
    fn f32_f16_and_i8_databases_give_the_same_matches_when_margins_are_clear() {
        let ClearMarginScene {
            db,
            points,
            query,
            expected,
        } = clear_margin_scene();
        let dim = 128;
        let db_f16 = to_f16(&db);
        let (db_i8, scale) = to_i8(&db);
        let mut matcher = LandmarkMatcher::new(expected.len(), dim, 100).unwrap();
        let encodings = [
            DbDescriptors::F32(&db),
            DbDescriptors::F16(&db_f16),
            DbDescriptors::I8 {
                data: &db_i8,
                scale,
            },
        ];
        let mut results = Vec::new();
        for db in encodings {
            let (matches, stats) = run(&mut matcher, &query, db, &points, 0.9);
            let got: Vec<Option<(u32, u32)>> = (0..expected.len() as u32)
                .map(|q| {
                    matches
                        .iter()
                        .find(|m| m.query == q)
                        .map(|m| (m.db_row, m.point))
                })
                .collect();
            assert_eq!(got, expected, "{} database", db.encoding());
            assert_eq!(stats.truncated, 0);
            results.push(matches);
        }
        for other in &results[1..] {
            for (x, y) in results[0].iter().zip(other) {
                assert!((x.distance - y.distance).abs() < 0.02, "{x:?} vs {y:?}");
            }
        }
    }

    #[test]
    fn same_point_neighbours_skip_the_ratio_test_and_different_points_do_not() {
        let dim = 4;
        let db = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        let mut query = [0.6, 0.55, 0.0, 0.0];
        normalise(&mut query);
        let mut matcher = LandmarkMatcher::new(1, dim, 16).unwrap();
        // Rows 0 and 1 nearly equidistant: same point → accepted, different → rejected.
        let (matches, _) = run(
            &mut matcher,
            &query,
            DbDescriptors::F32(&db),
            &[7, 7, 8],
            0.9,
        );
        assert_eq!(matches.len(), 1);
        assert_eq!((matches[0].db_row, matches[0].point), (0, 7));
        let (matches, stats) = run(
            &mut matcher,
            &query,
            DbDescriptors::F32(&db),
            &[7, 9, 8],
            0.9,
        );
        assert!(matches.is_empty());
        assert_eq!(stats.rejected_by_ratio, 1);
    }

    #[test]
    fn ratio_test_compares_distances_not_squared_distances() {
        // d1/d2 = 0.87, so d1²/d2² ≈ 0.757: a threshold of 0.85 rejects it on distances but
        // would accept it on squared distances.
        let dim = 2;
        let target_ratio: f32 = 0.87;
        // Query at angle 0; rows at angles giving chord distances d = 2 sin(θ/2).
        let d2: f32 = 1.0;
        let d1 = target_ratio * d2;
        let angle = |d: f32| 2.0 * (d / 2.0).asin();
        let (a1, a2) = (angle(d1), -angle(d2));
        let db = [a1.cos(), a1.sin(), a2.cos(), a2.sin()];
        let query = [1.0, 0.0];
        let mut matcher = LandmarkMatcher::new(1, dim, 16).unwrap();
        let (matches, _) = run(&mut matcher, &query, DbDescriptors::F32(&db), &[1, 2], 0.9);
        assert_eq!(matches.len(), 1, "0.87 < 0.9 on distances");
        assert!((matches[0].distance - d1).abs() < 1e-5);
        let (matches, _) = run(&mut matcher, &query, DbDescriptors::F32(&db), &[1, 2], 0.85);
        assert!(
            matches.is_empty(),
            "0.87 > 0.85 on distances, though 0.757 < 0.85 squared"
        );
    }

    #[test]
    fn full_sink_truncates_the_highest_query_indices_and_counts_them() {
        let ClearMarginScene {
            db,
            points,
            query,
            expected,
        } = clear_margin_scene();
        let accepted = expected.iter().filter(|e| e.is_some()).count();
        let mut matcher = LandmarkMatcher::new(expected.len(), 128, 256).unwrap();
        let mut out: heapless::Vec<Match, 10> = heapless::Vec::new();
        let stats = matcher
            .match_landmark_aware(&query, DbDescriptors::F32(&db), &points, 0.9, &mut out)
            .unwrap();
        assert_eq!(stats.matched, 10);
        assert_eq!(stats.truncated, accepted - 10);
        let first_ten: Vec<u32> = expected
            .iter()
            .zip(0u32..)
            .filter(|(e, _)| e.is_some())
            .map(|(_, q)| q)
            .take(10)
            .collect();
        assert_eq!(out.iter().map(|m| m.query).collect::<Vec<_>>(), first_ten);
    }

    #[test]
    fn databases_with_fewer_than_two_rows_reject_every_query() {
        let mut matcher = LandmarkMatcher::new(2, 2, 16).unwrap();
        let query = [1.0, 0.0, 0.0, 1.0];
        for db in [&[][..], &[1.0, 0.0][..]] {
            let points = vec![0; db.len() / 2];
            let (matches, stats) = run(&mut matcher, &query, DbDescriptors::F32(db), &points, 0.9);
            assert!(matches.is_empty());
            assert_eq!(
                stats,
                MatchStats {
                    queries: 2,
                    matched: 0,
                    rejected_by_ratio: 2,
                    truncated: 0
                }
            );
        }
    }

    #[test]
    fn bad_inputs_are_reported_not_panicked_on() {
        let mut matcher = LandmarkMatcher::new(2, 4, 16).unwrap();
        let mut out = MatchBuffer::with_capacity(4);
        let db = [0.0f32; 8];
        let q = [0.0f32; 4];
        let mut call = |query: &[f32], db: DbDescriptors<'_>, points: &[u32], ratio: f32| {
            matcher
                .match_landmark_aware(query, db, points, ratio, &mut out)
                .unwrap_err()
        };
        assert!(matches!(
            call(&[0.0; 5], DbDescriptors::F32(&db), &[0, 1], 0.9),
            MatchError::RaggedDescriptors { .. }
        ));
        assert!(matches!(
            call(&[0.0; 12], DbDescriptors::F32(&db), &[0, 1], 0.9),
            MatchError::TooManyQueries { .. }
        ));
        assert!(matches!(
            call(&q, DbDescriptors::F32(&db[..7]), &[0, 1], 0.9),
            MatchError::RaggedDescriptors { .. }
        ));
        assert!(matches!(
            call(&q, DbDescriptors::F32(&db), &[0], 0.9),
            MatchError::PointCountMismatch { .. }
        ));
        assert!(matches!(
            call(&q, DbDescriptors::F32(&db), &[0, 1], 0.0),
            MatchError::InvalidRatio(_)
        ));
        assert!(matches!(
            call(&q, DbDescriptors::F32(&db), &[0, 1], f32::NAN),
            MatchError::InvalidRatio(_)
        ));
        let i8_db = [0i8; 8];
        assert!(matches!(
            call(
                &q,
                DbDescriptors::I8 {
                    data: &i8_db,
                    scale: -1.0
                },
                &[0, 1],
                0.9
            ),
            MatchError::InvalidScale(_)
        ));
        assert_eq!(
            LandmarkMatcher::new(2, 0, 16).unwrap_err(),
            MatchError::ZeroDimension
        );
        assert_eq!(
            LandmarkMatcher::new(2, 4, 0).unwrap_err(),
            MatchError::ZeroTile
        );
    }

    #[test]
    fn matcher_is_reusable_across_calls_of_different_sizes() {
        let mut rng = TestRng::new(5);
        let dim = 32;
        let db = random_unit_rows(&mut rng, 90, dim);
        let points: Vec<u32> = (0..90).collect();
        let big = random_unit_rows(&mut rng, 40, dim);
        let mut matcher = LandmarkMatcher::new(40, dim, 32).unwrap();
        let (alone, _) = run(
            &mut matcher,
            &big[..3 * dim],
            DbDescriptors::F32(&db),
            &points,
            1.0,
        );
        run(&mut matcher, &big, DbDescriptors::F32(&db), &points, 1.0);
        let (again, _) = run(
            &mut matcher,
            &big[..3 * dim],
            DbDescriptors::F32(&db),
            &points,
            1.0,
        );
        assert_eq!(alone, again);
    }

    #[test]
    fn ties_go_to_the_lowest_row_in_every_encoding() {
        let dim = 16;
        let mut row = [0.0f32; 16];
        row[0] = 1.0;
        let db: Vec<f32> = row.iter().cycle().take(dim * 40).copied().collect();
        let points: Vec<u32> = vec![3; 40];
        let db_f16 = to_f16(&db);
        let (db_i8, scale) = to_i8(&db);
        let mut matcher = LandmarkMatcher::new(1, dim, 16).unwrap();
        for db in [
            DbDescriptors::F32(&db),
            DbDescriptors::F16(&db_f16),
            DbDescriptors::I8 {
                data: &db_i8,
                scale,
            },
        ] {
            let (matches, _) = run(&mut matcher, &row, db, &points, 0.9);
            assert_eq!(matches.len(), 1);
            assert_eq!(matches[0].db_row, 0, "{}", db.encoding());
        }
    }

    #[test]
    fn mutual_nn_ratio_keeps_mutual_distinctive_pairs_only() {
        let mut rng = TestRng::new(9);
        let dim = 48;
        let a = random_unit_rows(&mut rng, 50, dim);
        // b: noisy copies of a's rows 0..40 in reverse order, plus two near-duplicates of a's
        // row 45 (ambiguous, fails the ratio test) and random rows.
        let mut b = Vec::new();
        for i in (0..40).rev() {
            let mut v: Vec<f32> = a[i * dim..(i + 1) * dim]
                .iter()
                .map(|&x| x + 0.05 * rng.normal())
                .collect();
            normalise(&mut v);
            b.extend_from_slice(&v);
        }
        for _ in 0..2 {
            let mut v: Vec<f32> = a[45 * dim..46 * dim]
                .iter()
                .map(|&x| x + 0.01 * rng.normal())
                .collect();
            normalise(&mut v);
            b.extend_from_slice(&v);
        }
        b.extend_from_slice(&random_unit_rows(&mut rng, 10, dim));
        let pairs = mutual_nn_ratio(&a, &b, dim, 0.8).unwrap();
        let expected: Vec<(u32, u32)> = (0..40u32).map(|i| (i, 39 - i)).collect();
        assert_eq!(pairs, expected);
        assert_eq!(mutual_nn_ratio(&a, &b[..dim], dim, 0.8).unwrap(), vec![]);
        assert!(mutual_nn_ratio(&a, &b[..dim - 1], dim, 0.8).is_err());
    }

    #[test]
    fn row_dot_kernels_agree_across_encodings() {
        let mut rng = TestRng::new(13);
        let dim = 150; // several 64-chunks plus a tail
        let q = random_unit_rows(&mut rng, 1, dim);
        let db = random_unit_rows(&mut rng, 3, dim);
        let db_f16 = to_f16(&db);
        let (db_i8, scale) = to_i8(&db);
        for row in 0..3 {
            let exact: f32 = q.iter().zip(&db[row * dim..]).map(|(a, b)| a * b).sum();
            let f32_dot = DbDescriptors::F32(&db).row_dot(&q, row, dim);
            let f16_dot = DbDescriptors::F16(&db_f16).row_dot(&q, row, dim);
            let i8_dot = DbDescriptors::I8 {
                data: &db_i8,
                scale,
            }
            .row_dot(&q, row, dim);
            assert!((f32_dot - exact).abs() < 1e-5);
            assert!((f16_dot - exact).abs() < 2e-3);
            assert!((i8_dot - exact).abs() < 2e-2);
        }
        let mean = vec![0.25f32; dim];
        let centred: Vec<f32> = q.iter().map(|x| x - 0.25).collect();
        assert!((dot_centred(&db[..dim], &q, &mean) - dot_f32(&db[..dim], &centred)).abs() < 1e-5);
    }

    #[test]
    fn matching_does_not_allocate_after_construction() {
        assert!(
            allocations_during(|| drop(std::hint::black_box(vec![0u8; 16]))).0 > 0,
            "the counter must see allocations"
        );
        let ClearMarginScene {
            db,
            points,
            query,
            expected,
        } = clear_margin_scene();
        let db_f16 = to_f16(&db);
        let (db_i8, scale) = to_i8(&db);
        let mut matcher = LandmarkMatcher::new(expected.len(), 128, 64).unwrap();
        let mut buffer = MatchBuffer::with_capacity(expected.len());
        let mut fixed: heapless::Vec<Match, 64> = heapless::Vec::new();
        for db in [
            DbDescriptors::F32(&db),
            DbDescriptors::F16(&db_f16),
            DbDescriptors::I8 {
                data: &db_i8,
                scale,
            },
        ] {
            buffer.clear();
            fixed.clear();
            let (allocations, ()) = allocations_during(|| {
                matcher
                    .match_landmark_aware(&query, db, &points, 0.9, &mut buffer)
                    .unwrap();
                matcher
                    .match_landmark_aware(&query, db, &points, 0.9, &mut fixed)
                    .unwrap();
            });
            assert_eq!(allocations, 0, "{} database", db.encoding());
            assert!(!buffer.is_empty() && fixed.is_full());
        }
    }

    /// Rough throughput of the three encodings at frame scale. Run with
    /// `cargo test --release -p hfloc-core matching_throughput -- --ignored --nocapture`.
    #[test]
    #[ignore = "measurement, not a test"]
    fn matching_throughput() {
        let mut rng = TestRng::new(1);
        let (queries, rows, dim) = (2000, 10_000, 128);
        let db = random_unit_rows(&mut rng, rows, dim);
        // Noisy observations of database rows, so a realistic share passes the ratio test.
        let mut query = Vec::with_capacity(queries * dim);
        for _ in 0..queries {
            let base = rng.below(rows as u32) as usize;
            let mut q: Vec<f32> = db[base * dim..(base + 1) * dim]
                .iter()
                .map(|&v| v + 0.1 * rng.normal())
                .collect();
            normalise(&mut q);
            query.extend_from_slice(&q);
        }
        let points: Vec<u32> = (0..rows as u32).map(|r| r / 3).collect();
        let db_f16 = to_f16(&db);
        let (db_i8, scale) = to_i8(&db);
        let mut matcher = LandmarkMatcher::new(queries, dim, DEFAULT_TILE_ROWS).unwrap();
        let mut out = MatchBuffer::with_capacity(queries);
        for db in [
            DbDescriptors::F32(&db),
            DbDescriptors::F16(&db_f16),
            DbDescriptors::I8 {
                data: &db_i8,
                scale,
            },
        ] {
            let mut best = f64::INFINITY;
            for _ in 0..3 {
                out.clear();
                let start = std::time::Instant::now();
                matcher
                    .match_landmark_aware(&query, db, &points, 0.9, &mut out)
                    .unwrap();
                best = best.min(start.elapsed().as_secs_f64());
            }
            let gmacs = (queries * rows * dim) as f64 / best / 1e9;
            eprintln!(
                "{:>3}: {:.1} ms ({gmacs:.1} GMAC/s), {} matches",
                db.encoding(),
                best * 1e3,
                out.len()
            );
        }
    }
}
