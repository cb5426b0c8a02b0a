//! 2D-3D descriptor matching with the landmark-aware ratio test (HF-Net, section 3.3), and
//! the dot-product kernels that retrieval shares.
//!
//! Matching is the most expensive CPU stage of a frame after inference, so it is computed as
//! one blocked matrix product between L2-normalised query and database descriptors, with
//! each query's two best rows kept as the product is formed. Nearest neighbours are found by
//! largest dot product, because on unit vectors `‖q − d‖² = 2 − 2·q·d`.
//!
//! The database is searched where it lies: a place is a list of [`RowBlock`]s, each one
//! reference image's observation rows straight from the memory-mapped map, converted one
//! tile at a time into the kernels' input type. Layout of the module, as tract keeps its
//! kernels:
//!
//! - `search`: query packing, tiles, the dispatch to kernels and the top-2 state;
//! - `kernel`: the contract a kernel fulfils, the list this CPU runs, and the one test
//!   battery every kernel passes against the portable reference;
//! - `portable`, `x86` (AVX2 + FMA, AVX-512F, AVX-512BW), `aarch64` (NEON, `sdot`): the
//!   kernels, each architecture's chosen at run time.
//!
//! The i8 path quantises each query once (per-query scale, symmetric, 127 levels) and
//! accumulates exact integer dot products in i32, so the ranking among database rows is that
//! of the quantised vectors and only the final distances are scaled back to floats.

#[cfg(target_arch = "aarch64")]
mod aarch64;
mod helper;
mod kernel;
mod portable;
mod projection;
mod search;
#[cfg(test)]
mod tests;
#[cfg(target_arch = "x86_64")]
mod x86;

use half::f16;

pub(crate) use portable::{dot_centred, dot_f16, dot_f32, dot_i8};
pub use projection::{GRID_COLUMNS, GRID_ROWS, ProjectionMatcher, ProjectionSearch};
use search::{NearestTwo, Segment};

/// Largest dimension for which the i8 kernel's i32 accumulation cannot overflow:
/// `127 · 128 · dim < 2³¹`.
pub const MAX_I8_DIM: usize = 131_072;
/// Database rows converted per tile when the caller has no better figure: 256 rows of 128-d
/// f32 are 128 KiB, which stays in the L2 cache of the boards while every query group
/// sweeps it.
pub const DEFAULT_TILE_ROWS: usize = 256;
/// Most row blocks one call searches: a place holds at most [`MAX_PRIORS`] reference
/// images, each searched as one or a few runs of its rows (those whose near-duplicate
/// stand-in is outside the place; `hfloc_runtime`'s localizer).
///
/// [`MAX_PRIORS`]: crate::retrieval::MAX_PRIORS
pub const MAX_ROW_BLOCKS: usize = 64;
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
    /// The operating system refused the matching helper thread.
    #[error("cannot start the matching helper thread: {0}")]
    HelperThread(String),
    /// The frame has more keypoints than the matcher was sized for.
    #[error("{queries} query descriptors exceed the matcher capacity of {capacity}")]
    TooManyQueries {
        /// Queries given.
        queries: usize,
        /// Capacity chosen at construction.
        capacity: usize,
    },
    /// `db_point` (or a row block's `points`) must name the 3D point of every row.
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
    /// Each keypoint needs exactly one descriptor row.
    #[error("{keypoints} keypoints but {descriptors} descriptor rows")]
    KeypointCountMismatch {
        /// Keypoints given.
        keypoints: usize,
        /// Whole descriptor rows given.
        descriptors: usize,
    },
    /// A search radius must be a finite, positive number of pixels.
    #[error("search radius {0} px must be finite and positive")]
    InvalidRadius(f32),
    /// An i8 scale must turn stored integers into finite, non-degenerate values.
    #[error("i8 descriptor scale {0} must be finite and positive")]
    InvalidScale(f32),
    /// Row blocks searched together must share one encoding and one i8 scale, because
    /// the integer kernels rank rows by unscaled dot products.
    #[error("row block {block} is {got}, but the first block is {expected}")]
    MixedBlocks {
        /// Index of the offending block.
        block: usize,
        /// Its encoding (and scale, for i8).
        got: String,
        /// The first block's.
        expected: String,
    },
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
    /// Nearest database row: for row blocks, its block's `first_row` plus its offset.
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

/// One contiguous run of database rows, e.g. one reference image's observations as the
/// map stores them. Rows are reported as `first_row + offset`.
#[derive(Debug, Clone, Copy)]
pub struct RowBlock<'a> {
    /// Row number of the block's first row in [`Match::db_row`].
    pub first_row: u32,
    /// The 3D point each row observes.
    pub points: &'a [u32],
    /// The rows' descriptors (`points.len() × dim` values).
    pub descriptors: DbDescriptors<'a>,
}

/// The row blocks of one search, capacity in the type so building it never allocates.
pub type RowBlocks<'a> = heapless::Vec<RowBlock<'a>, MAX_ROW_BLOCKS>;

/// Squared L2 distance between unit vectors from their dot product.
#[inline]
fn squared_distance(dot: f32) -> f32 {
    (2.0 - 2.0 * dot).max(0.0)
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

/// Encoding (and i8 scale) of a block, for [`MatchError::MixedBlocks`].
fn describe(db: &DbDescriptors<'_>) -> String {
    match db {
        DbDescriptors::I8 { scale, .. } => format!("i8 with scale {scale}"),
        other => other.encoding().to_string(),
    }
}

/// Whether two blocks can be ranked together by one kernel.
fn same_kind(a: &DbDescriptors<'_>, b: &DbDescriptors<'_>) -> bool {
    match (a, b) {
        (DbDescriptors::I8 { scale: x, .. }, DbDescriptors::I8 { scale: y, .. }) => {
            x.to_bits() == y.to_bits()
        }
        _ => a.encoding() == b.encoding(),
    }
}

/// Per-frame 2D-3D matcher: every scratch buffer is allocated in [`LandmarkMatcher::new`],
/// and matching never allocates.
#[derive(Debug)]
pub struct LandmarkMatcher {
    engine: NearestTwo,
    /// With [`Self::with_helper_thread`]: a second thread and engine for half the queries.
    helper: Option<helper::SearchHelper>,
}

/// Fewest queries worth handing half of to the helper thread (two query groups each).
const MIN_SPLIT_QUERIES: usize = 4 * kernel::GROUP;

impl LandmarkMatcher {
    /// Sizes the matcher for frames of up to `max_queries` descriptors of `dim` values,
    /// converting `tile` database rows at a time (rounded up to a multiple of 8;
    /// [`DEFAULT_TILE_ROWS`] suits 128–256-d descriptors).
    pub fn new(max_queries: usize, dim: usize, tile: usize) -> Result<Self, MatchError> {
        Ok(Self {
            engine: NearestTwo::new(max_queries, dim, tile)?,
            helper: None,
        })
    }

    /// The same matcher searching half of each frame's queries on a second thread, started
    /// here and stopped when the matcher is dropped, with its own engine for them: for a
    /// core that would otherwise sit idle while the frame matches. The matches are the same.
    pub fn with_helper_thread(mut self) -> Result<Self, MatchError> {
        let engine = NearestTwo::new(
            self.engine.max_queries() / 2 + kernel::GROUP,
            self.engine.dim(),
            self.engine.tile_rows(),
        )?;
        self.helper = Some(helper::SearchHelper::start(engine)?);
        Ok(self)
    }

    /// Whether a helper thread searches part of each frame's queries.
    pub fn has_helper_thread(&self) -> bool {
        self.helper.is_some()
    }

    /// Descriptor dimension this matcher was built for.
    pub fn dim(&self) -> usize {
        self.engine.dim()
    }

    /// Most query descriptors accepted per call.
    pub fn max_queries(&self) -> usize {
        self.engine.max_queries()
    }

    /// Database rows converted per tile (a multiple of 8).
    pub fn tile_rows(&self) -> usize {
        self.engine.tile_rows()
    }

    /// The kernels this CPU runs: (f32 and f16 databases, i8 databases), e.g.
    /// `("avx512f", "avx512bw")`, for logs and benchmark reports.
    pub fn kernels(&self) -> (&'static str, &'static str) {
        self.engine.kernel_names()
    }

    /// Matches each query (`nq × dim`, L2-normalised) to its nearest row of one contiguous
    /// database, whose row `r` observes 3D point `db_point[r]`: [`Self::match_row_blocks`]
    /// with a single block starting at row 0.
    pub fn match_landmark_aware<S: MatchSink + ?Sized>(
        &mut self,
        query: &[f32],
        db: DbDescriptors<'_>,
        db_point: &[u32],
        ratio: f32,
        out: &mut S,
    ) -> Result<MatchStats, MatchError> {
        let rows = db.rows(self.engine.dim())?;
        if db_point.len() != rows {
            return Err(MatchError::PointCountMismatch {
                got: db_point.len(),
                expected: rows,
            });
        }
        let mut blocks = RowBlocks::new();
        // Never full: the capacity is at least 1.
        let _ = blocks.push(RowBlock {
            first_row: 0,
            points: db_point,
            descriptors: db,
        });
        self.match_row_blocks(query, &blocks, ratio, out)
    }

    /// Matches each query (`nq × dim`, L2-normalised) to its nearest row over all `blocks`
    /// with the landmark-aware ratio test, appending at most one [`Match`] per query to
    /// `out`, in ascending query order. The blocks are read in place, never copied.
    ///
    /// Rule, per query, with `d1 ≤ d2` the L2 distances to the two nearest rows:
    /// - both rows observe the same 3D point: accepted without a ratio test, because their
    ///   similarity is not ambiguity about the landmark;
    /// - otherwise accepted only if `d1 < ratio · d2` — on distances, not squared distances
    ///   (HF-Net uses 0.9). It is evaluated as `d1² < ratio² · d2²`, which is equivalent.
    ///
    /// The second neighbour is the second-nearest *row*, not the nearest row of a different
    /// point. Fewer than two rows in all offer no second neighbour, so every query is
    /// rejected. Ties go to the row searched first: blocks in order, rows ascending within a
    /// block (so, for one block, the lowest row). Rows are assumed L2-normalised (the map
    /// compiler writes them so); distances come from `2 − 2·dot`. All blocks must share one
    /// encoding and, for i8, one scale.
    ///
    /// When `out` fills up, later accepted matches are dropped and counted in
    /// [`MatchStats::truncated`].
    pub fn match_row_blocks<S: MatchSink + ?Sized>(
        &mut self,
        query: &[f32],
        blocks: &RowBlocks<'_>,
        ratio: f32,
        out: &mut S,
    ) -> Result<MatchStats, MatchError> {
        check_ratio(ratio)?;
        let queries = self.engine.query_rows(query)?;
        let dim = self.engine.dim();
        let mut segments: heapless::Vec<Segment<'_>, MAX_ROW_BLOCKS> = heapless::Vec::new();
        // Search position where each block starts.
        let mut starts = [0u32; MAX_ROW_BLOCKS];
        let mut total = 0usize;
        for (index, block) in blocks.iter().enumerate() {
            let rows = block.descriptors.rows(dim)?;
            if block.points.len() != rows {
                return Err(MatchError::PointCountMismatch {
                    got: block.points.len(),
                    expected: rows,
                });
            }
            if u32::try_from(u64::from(block.first_row) + rows as u64).is_err() {
                return Err(MatchError::TooManyRows {
                    what: "row block",
                    rows: block.first_row as usize + rows,
                });
            }
            if let Some(first) = blocks.first()
                && !same_kind(&first.descriptors, &block.descriptors)
            {
                return Err(MatchError::MixedBlocks {
                    block: index,
                    got: describe(&block.descriptors),
                    expected: describe(&first.descriptors),
                });
            }
            starts[index] = total as u32;
            total += rows;
            // u32::MAX itself marks "no row" in the search.
            if total >= u32::MAX as usize {
                return Err(MatchError::TooManyRows {
                    what: "row blocks",
                    rows: total,
                });
            }
            // Never full: `blocks` has the same capacity.
            let _ = segments.push(Segment {
                descriptors: block.descriptors,
                rows,
            });
        }
        // Queries from `split` on were searched by the helper's engine, if any.
        let split = match &mut self.helper {
            Some(helper) if queries >= MIN_SPLIT_QUERIES => {
                // The first part, whole groups, at least as large as the second.
                let split = queries.div_ceil(kernel::GROUP).div_ceil(2) * kernel::GROUP;
                debug_assert!(queries - split <= helper.max_queries());
                helper.search(&mut self.engine, query, queries, split, &segments);
                split
            }
            _ => {
                self.engine.search(query, queries, &segments);
                queries
            }
        };

        let starts = &starts[..blocks.len()];
        // (point, reported row) of a search position.
        let resolve = |position: u32| {
            let block = starts.partition_point(|&s| s <= position) - 1;
            let offset = (position - starts[block]) as usize;
            let block = &blocks[block];
            (block.points[offset], block.first_row + offset as u32)
        };
        let ratio_squared = ratio * ratio;
        let mut stats = MatchStats {
            queries,
            ..MatchStats::default()
        };
        for query_index in 0..queries {
            let found = match &self.helper {
                Some(helper) if query_index >= split => {
                    helper.engine().neighbours(query_index - split)
                }
                _ => self.engine.neighbours(query_index),
            };
            if !found.has_second() {
                stats.rejected_by_ratio += 1;
                continue;
            }
            let (point, db_row) = resolve(found.best_row);
            let same_point = point == resolve(found.second_row).0;
            let d1_squared = squared_distance(found.best);
            let distinctive = d1_squared < ratio_squared * squared_distance(found.second);
            if !same_point && !distinctive {
                stats.rejected_by_ratio += 1;
                continue;
            }
            let accepted = Match {
                // Fits: `query_rows` checked that query indices fit u32.
                query: query_index as u32,
                point,
                db_row,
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
    forward.search(a, rows_a, &[Segment::f32(b, rows_b)]);
    let mut backward = NearestTwo::new(rows_b, dim, DEFAULT_TILE_ROWS)?;
    backward.search(b, rows_b, &[Segment::f32(a, rows_a)]);

    let ratio_squared = ratio * ratio;
    let mut pairs = Vec::new();
    for i in 0..rows_a {
        let found = forward.neighbours(i);
        let j = found.best_row;
        let mutual = backward.neighbours(j as usize).best_row as usize == i;
        if mutual && squared_distance(found.best) < ratio_squared * squared_distance(found.second) {
            // Fits: `rows_of` checked that row indices fit u32.
            pairs.push((i as u32, j));
        }
    }
    Ok(pairs)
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
