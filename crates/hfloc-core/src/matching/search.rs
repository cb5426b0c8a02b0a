//! The nearest-two search behind [`LandmarkMatcher`](super::LandmarkMatcher) and
//! [`mutual_nn_ratio`](super::mutual_nn_ratio): packs the queries once per call, converts
//! the database one tile at a time straight from its segments (no gathered copy), and runs
//! the best kernels this CPU has over every (tile, query group) pair.

use super::kernel::{
    self, BLOCK, DIM_PAD, F32Buffers, F32Kernel, GROUP, IntBuffers, IntEntry, Top2,
};
use super::{DbDescriptors, I8_LEVELS, MatchError, rows_of};

/// One contiguous run of database rows and its row count (validated by the caller).
#[derive(Debug, Clone, Copy)]
pub(super) struct Segment<'a> {
    pub descriptors: DbDescriptors<'a>,
    pub rows: usize,
}

impl<'a> Segment<'a> {
    pub fn f32(values: &'a [f32], rows: usize) -> Self {
        Self {
            descriptors: DbDescriptors::F32(values),
            rows,
        }
    }
}

/// The two best rows of one query as real dot products (i8 scales applied); rows are
/// search positions (segments in order, rows ascending within each).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Neighbours {
    pub best: f32,
    pub best_row: u32,
    pub second: f32,
    pub second_row: u32,
}

impl Neighbours {
    pub fn has_second(&self) -> bool {
        self.second_row != u32::MAX
    }
}

/// All buffers are sized at construction; [`NearestTwo::search`] never allocates.
#[derive(Debug, Clone)]
pub(super) struct NearestTwo {
    dim: usize,
    /// `dim` rounded up to [`DIM_PAD`]; the padding is zero in every packed buffer.
    padded_dim: usize,
    max_queries: usize,
    tile_rows: usize,
    f32_kernel: F32Kernel,
    int_kernel: IntEntry,
    /// Packed queries and one tile for the f32 kernels.
    f32: F32Buffers,
    /// Quantised queries (−127..=127) and one tile in the integer kernel's layout.
    int: IntBuffers,
    /// Per-query factor turning quantised values back into real ones.
    query_scale: Vec<f32>,
    /// One f16 row converted to f32 before it is spread into the tile.
    row: Vec<f32>,
    top_f32: Vec<Top2<f32>>,
    top_i32: Vec<Top2<i32>>,
    /// Whether the last search ran the integer kernels (which state holds its result).
    integer: bool,
    /// The i8 database scale of the last search.
    db_scale: f32,
}

impl NearestTwo {
    pub fn new(max_queries: usize, dim: usize, tile: usize) -> Result<Self, MatchError> {
        if dim == 0 {
            return Err(MatchError::ZeroDimension);
        }
        if tile == 0 {
            return Err(MatchError::ZeroTile);
        }
        let padded_dim = dim.next_multiple_of(DIM_PAD);
        let tile_rows = tile.next_multiple_of(BLOCK);
        let groups = max_queries.div_ceil(GROUP);
        let blocks = tile_rows / BLOCK;
        let f32_kernel = kernel::f32_kernels()[0];
        let int_kernel = kernel::int_kernels()[0];
        Ok(Self {
            dim,
            padded_dim,
            max_queries,
            tile_rows,
            f32_kernel,
            int_kernel,
            f32: F32Buffers::new(groups, blocks, padded_dim),
            int: IntBuffers::new(int_kernel.kernel, groups, blocks, padded_dim),
            query_scale: vec![0.0; max_queries],
            row: vec![0.0; padded_dim],
            top_f32: vec![Top2::EMPTY; groups],
            top_i32: vec![Top2::EMPTY; groups],
            integer: false,
            db_scale: 1.0,
        })
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn max_queries(&self) -> usize {
        self.max_queries
    }

    pub fn tile_rows(&self) -> usize {
        self.tile_rows
    }

    /// Names of the f32 and integer kernels this engine runs.
    pub fn kernel_names(&self) -> (&'static str, &'static str) {
        (self.f32_kernel.name, self.int_kernel.name)
    }

    /// Query count after validating `query` against this engine.
    pub fn query_rows(&self, query: &[f32]) -> Result<usize, MatchError> {
        let queries = rows_of(query.len(), self.dim, "query descriptors")?;
        if queries > self.max_queries {
            return Err(MatchError::TooManyQueries {
                queries,
                capacity: self.max_queries,
            });
        }
        Ok(queries)
    }

    /// The result of the last search for query `q` (`q < queries` of that search).
    pub fn neighbours(&self, q: usize) -> Neighbours {
        let (group, lane) = (q / GROUP, q % GROUP);
        if self.integer {
            let top = &self.top_i32[group];
            // Integer scores ranked the rows (exactly); only now turn them into real dot
            // products. i32 → f32 is exact below 2²⁴, i.e. up to dimension 1032.
            let factor = self.query_scale[q] * self.db_scale;
            let real = |s: i32| {
                if s == i32::MIN {
                    f32::NEG_INFINITY
                } else {
                    s as f32 * factor
                }
            };
            Neighbours {
                best: real(top.best[lane]),
                best_row: top.best_row[lane],
                second: real(top.second[lane]),
                second_row: top.second_row[lane],
            }
        } else {
            let top = &self.top_f32[group];
            Neighbours {
                best: top.best[lane],
                best_row: top.best_row[lane],
                second: top.second[lane],
                second_row: top.second_row[lane],
            }
        }
    }

    /// Finds the two best rows over all `segments` (in order) for the first `queries`
    /// rows of `query`. The caller has validated the inputs: one encoding (and one i8
    /// scale) across segments, whole rows, fewer than `u32::MAX` rows in all.
    pub fn search(&mut self, query: &[f32], queries: usize, segments: &[Segment<'_>]) {
        let groups = queries.div_ceil(GROUP);
        let Some(first) = segments.first() else {
            self.integer = false;
            self.top_f32[..groups].fill(Top2::EMPTY);
            return;
        };
        match first.descriptors {
            DbDescriptors::F32(_) | DbDescriptors::F16(_) => {
                self.integer = false;
                self.top_f32[..groups].fill(Top2::EMPTY);
                self.pack_queries_f32(query, queries);
                self.sweep(segments, groups, Self::fill_tile_f32, Self::run_f32);
            }
            DbDescriptors::I8 { scale, .. } => {
                self.integer = true;
                self.db_scale = scale;
                self.top_i32[..groups].fill(Top2::EMPTY);
                self.pack_queries_int(query, queries);
                self.sweep(segments, groups, Self::fill_tile_int, Self::run_int);
            }
        }
    }

    /// The tile loop: fills a tile from the segments (a tile may span several), then
    /// offers it to every query group.
    fn sweep(
        &mut self,
        segments: &[Segment<'_>],
        groups: usize,
        fill: fn(&mut Self, DbDescriptors<'_>, usize, usize, usize),
        run: fn(&mut Self, usize, usize, u32),
    ) {
        let mut segment = 0;
        let mut offset = 0;
        let mut first_row = 0u32;
        loop {
            let mut filled = 0;
            while filled < self.tile_rows && segment < segments.len() {
                let Segment { descriptors, rows } = segments[segment];
                let take = (rows - offset).min(self.tile_rows - filled);
                fill(self, descriptors, offset, take, filled);
                filled += take;
                offset += take;
                if offset == rows {
                    segment += 1;
                    offset = 0;
                }
            }
            if filled == 0 {
                return;
            }
            for group in 0..groups {
                run(self, group, filled, first_row);
            }
            // Fits: the caller checked that all rows have u32 positions.
            first_row += filled as u32;
        }
    }

    /// Converts rows `offset..offset + count` of `db` into tile rows `at..`.
    fn fill_tile_f32(&mut self, db: DbDescriptors<'_>, offset: usize, count: usize, at: usize) {
        let (dim, padded) = (self.dim, self.padded_dim);
        let src = offset * dim..(offset + count) * dim;
        match db {
            DbDescriptors::F32(values) => {
                for (slot, row) in (at..).zip(values[src].chunks_exact(dim)) {
                    self.f32.set_row(padded, slot, row);
                }
            }
            DbDescriptors::F16(values) => {
                let convert = self.f32_kernel.convert;
                for (slot, row) in (at..).zip(values[src].chunks_exact(dim)) {
                    // SAFETY: the kernel list holds only converters this CPU runs; equal
                    // lengths.
                    unsafe { convert(row, &mut self.row[..dim]) };
                    self.f32.set_row(padded, slot, &self.row[..dim]);
                }
            }
            // Not called for i8 databases.
            DbDescriptors::I8 { .. } => {}
        }
    }

    /// i8 rows into the integer tile.
    fn fill_tile_int(&mut self, db: DbDescriptors<'_>, offset: usize, count: usize, at: usize) {
        let DbDescriptors::I8 { data, .. } = db else {
            return;
        };
        let dim = self.dim;
        for (slot, row) in (at..).zip(data[offset * dim..(offset + count) * dim].chunks_exact(dim))
        {
            self.int.set_row(self.padded_dim, slot, row);
        }
    }

    fn run_f32(&mut self, group: usize, rows: usize, first_row: u32) {
        // SAFETY: the kernel list holds only kernels this CPU runs; the caller keeps
        // `first_row + rows` below u32::MAX.
        unsafe {
            self.f32.run(
                self.f32_kernel,
                self.padded_dim,
                group,
                rows,
                first_row,
                &mut self.top_f32[group],
            );
        }
    }

    fn run_int(&mut self, group: usize, rows: usize, first_row: u32) {
        // SAFETY: as in `run_f32`.
        unsafe {
            self.int.run(
                self.int_kernel.kernel,
                self.padded_dim,
                group,
                rows,
                first_row,
                &mut self.top_i32[group],
            );
        }
    }

    /// Packs the queries into groups; lanes past `queries` in the last group are zeroed
    /// (their results are never read).
    fn pack_queries_f32(&mut self, query: &[f32], queries: usize) {
        let (dim, padded) = (self.dim, self.padded_dim);
        for q in 0..queries.div_ceil(GROUP) * GROUP {
            match query.get(q * dim..(q + 1) * dim).filter(|_| q < queries) {
                Some(values) => self.f32.set_query(padded, q, values.iter().copied()),
                None => self.f32.set_query(padded, q, std::iter::repeat_n(0.0, dim)),
            }
        }
    }

    /// Symmetric per-query quantisation to −127..=127. A query of all zeros (or without
    /// finite values) gets scale 0 and scores 0 everywhere.
    fn pack_queries_int(&mut self, query: &[f32], queries: usize) {
        let (dim, padded) = (self.dim, self.padded_dim);
        for q in 0..queries.div_ceil(GROUP) * GROUP {
            let Some(values) = query.get(q * dim..(q + 1) * dim).filter(|_| q < queries) else {
                self.int.set_query(padded, q, std::iter::repeat_n(0, dim));
                continue;
            };
            let max_abs = values.iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let scale = if max_abs.is_finite() && max_abs > 0.0 {
                max_abs / I8_LEVELS
            } else {
                0.0
            };
            self.query_scale[q] = scale;
            let inverse = if scale > 0.0 { 1.0 / scale } else { 0.0 };
            // `as` saturates and maps NaN to 0; the clamp keeps the range symmetric.
            let levels = values
                .iter()
                .map(|&v| (v * inverse).round().clamp(-I8_LEVELS, I8_LEVELS) as i8);
            self.int.set_query(padded, q, levels);
        }
    }
}
