//! The 3x3 depthwise convolution with its bias and clamp, channel-first (a plane at a time,
//! vectors along the row) or channel-last (a pixel at a time, vectors along the channels).
//!
//! Padding is one pixel of zeros on each side and the stride 1 or 2: the depthwise layers of
//! MobileNetV2. The portable kernel is the reference the vector kernels are tested against.
//!
//! Every kernel computes each output in one arithmetic: the bias, then a fused multiply-add per
//! tap in row-major tap order, so the vector kernels reproduce the portable one exactly (a
//! zero's sign aside) and no output depends on which path computed it. Channel-first, the vector kernels run the
//! interior columns of a row (every tap inside the row), one more vector overlapping the last
//! computes the columns after it, and the first and last columns go back to the portable
//! kernel; rows above or below the image get zero weights, so every row takes the same path.
//! On x86 at stride 1, the rows whose three tap rows all lie inside the input run as one
//! stretch of the flattened plane instead (`inner_rows`).

/// The shape of one convolution: `channels` planes of `in_h x in_w` in, `out_h x out_w` out.
///
/// Columns are always padded by one zero on each side. Rows are padded by `pad_top` zeros
/// above (1 for a whole image, 0 for a band of rows below the first, [`band_rows`]) and by
/// zeros below as far as output row `out_h - 1` reaches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Geometry {
    pub channels: usize,
    pub in_h: usize,
    pub in_w: usize,
    pub stride: usize,
    pub pad_top: usize,
    pub out_h: usize,
}

impl Geometry {
    /// A whole image padded by one pixel on every side: `out_h = (in_h + 2 - 3) / stride + 1`.
    pub fn padded(channels: usize, in_h: usize, in_w: usize, stride: usize) -> Self {
        Self {
            channels,
            in_h,
            in_w,
            stride,
            pad_top: 1,
            out_h: (in_h.max(1) - 1) / stride + 1,
        }
    }

    /// Output columns.
    pub fn out_w(&self) -> usize {
        (self.in_w.max(1) - 1) / self.stride + 1
    }

    pub fn in_plane(&self) -> usize {
        self.in_h * self.in_w
    }

    pub fn out_plane(&self) -> usize {
        self.out_h * self.out_w()
    }
}

/// The input rows `[first, end)` of an image `in_h` rows high that output rows `[a, b)` of a
/// padded 3x3 convolution at `stride` read, and the zero rows above them (1 where the band
/// starts at the image's top edge): the band's own [`Geometry`] is then `in_h = end - first`,
/// `pad_top`, `out_h = b - a`.
pub fn band_rows(stride: usize, in_h: usize, a: usize, b: usize) -> (usize, usize, usize) {
    let top = (stride * a).checked_sub(1);
    let end = (stride * (b.max(a + 1) - 1) + 2).min(in_h);
    match top {
        Some(first) => (first, end, 0),
        None => (0, end, 1),
    }
}

/// The activation after the convolution: `min(max(x, lo), hi)` (ReLU6 is 0 and 6; no clamp is
/// -inf and +inf).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Clamp {
    pub lo: f32,
    pub hi: f32,
}

impl Clamp {
    pub const NONE: Self = Self {
        lo: f32::NEG_INFINITY,
        hi: f32::INFINITY,
    };

    #[inline(always)]
    pub fn apply(self, x: f32) -> f32 {
        x.max(self.lo).min(self.hi)
    }
}

/// Which implementation runs a plane.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kernel {
    /// Scalar code, every architecture: the reference.
    Portable,
    /// AVX2 + FMA, eight outputs per step (x86_64, detected at run time).
    #[cfg(target_arch = "x86_64")]
    Avx2Fma,
    /// NEON, four outputs per step (always present on aarch64).
    #[cfg(target_arch = "aarch64")]
    Neon,
}

impl Kernel {
    /// The fastest kernel this CPU runs.
    pub fn best() -> Self {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            return Self::Avx2Fma;
        }
        #[cfg(target_arch = "aarch64")]
        return Self::Neon;
        #[allow(unreachable_code)]
        Self::Portable
    }

    /// `self` where this CPU has its instructions, else the portable kernel: the variants are
    /// public, so a kernel named by hand must not reach instructions the CPU lacks.
    fn checked(self) -> Self {
        match self {
            #[cfg(target_arch = "x86_64")]
            Self::Avx2Fma if Self::best() != Self::Avx2Fma => Self::Portable,
            kernel => kernel,
        }
    }

    /// Convolves `planes` consecutive channels starting at `first`: `input` holds those
    /// channels' input planes, `output` their output planes, `weights` 9 taps per channel of the
    /// whole convolution (row-major), `bias` one per channel.
    ///
    /// # Panics
    /// If a slice is shorter than the geometry needs (a caller's bug, checked once per call).
    #[allow(clippy::too_many_arguments)] // the plain arguments of a kernel, kept flat on purpose
    pub fn run(
        self,
        geometry: &Geometry,
        first: usize,
        input: &[f32],
        weights: &[f32],
        bias: &[f32],
        clamp: Clamp,
        output: &mut [f32],
    ) {
        let (in_plane, out_plane) = (geometry.in_plane(), geometry.out_plane());
        let planes = output.len() / out_plane.max(1);
        assert!(
            input.len() >= planes * in_plane
                && weights.len() >= (first + planes) * 9
                && bias.len() >= first + planes,
            "depthwise kernel called with short slices"
        );
        let kernel = self.checked();
        for p in 0..planes {
            let c = first + p;
            let taps: &[f32; 9] = weights[c * 9..c * 9 + 9]
                .try_into()
                .unwrap_or_else(|_| unreachable!("nine taps were sliced"));
            let plane_in = &input[p * in_plane..(p + 1) * in_plane];
            let plane_out = &mut output[p * out_plane..(p + 1) * out_plane];
            match kernel {
                Self::Portable => {
                    portable::plane(geometry, plane_in, taps, bias[c], clamp, plane_out)
                }
                // SAFETY: `checked` kept this variant only where AVX2 and FMA are detected; the
                // slices hold whole planes (checked above).
                #[cfg(target_arch = "x86_64")]
                Self::Avx2Fma => unsafe {
                    x86::plane(geometry, plane_in, taps, bias[c], clamp, plane_out)
                },
                // SAFETY: NEON is part of the aarch64 baseline; whole planes, as above.
                #[cfg(target_arch = "aarch64")]
                Self::Neon => unsafe {
                    aarch64::plane(geometry, plane_in, taps, bias[c], clamp, plane_out)
                },
            }
        }
    }
}

impl Kernel {
    /// Channel-last (`[H, W, C]`, tract's layout on aarch64): convolves the output rows from
    /// `first_row` on, as many as `output` holds (`out_w * channels` values each), from the whole
    /// `input`; `taps` holds the weights tap-major (`[3, 3, C]`), `bias` one per channel.
    ///
    /// # Panics
    /// If a slice is shorter than the geometry needs (a caller's bug, checked once per call).
    #[allow(clippy::too_many_arguments)] // the plain arguments of a kernel, kept flat on purpose
    pub fn run_channel_last(
        self,
        geometry: &Geometry,
        first_row: usize,
        input: &[f32],
        taps: &[f32],
        bias: &[f32],
        clamp: Clamp,
        output: &mut [f32],
    ) {
        let c = geometry.channels;
        let row = geometry.out_w() * c;
        assert!(
            input.len() >= geometry.in_plane() * c
                && taps.len() >= 9 * c
                && bias.len() >= c
                && (first_row + output.len() / row.max(1)) <= geometry.out_h,
            "channel-last depthwise kernel called with short slices"
        );
        if row == 0 {
            return;
        }
        let kernel = self.checked();
        for (r, out_row) in output.chunks_exact_mut(row).enumerate() {
            let oy = first_row + r;
            for (ox, out) in out_row.chunks_exact_mut(c).enumerate() {
                let (valid, count) = pixel_taps(geometry, oy, ox);
                let valid = &valid[..count];
                match kernel {
                    Self::Portable => portable::pixel(input, taps, bias, valid, clamp, out),
                    // SAFETY: `checked` kept this variant only where AVX2 and FMA are detected.
                    #[cfg(target_arch = "x86_64")]
                    Self::Avx2Fma => unsafe { x86::pixel(input, taps, bias, valid, clamp, out) },
                    // SAFETY: NEON is part of the aarch64 baseline.
                    #[cfg(target_arch = "aarch64")]
                    Self::Neon => unsafe { aarch64::pixel(input, taps, bias, valid, clamp, out) },
                }
            }
        }
    }
}

/// The taps of output pixel (`oy`, `ox`) that fall inside the image, as (tap, input pixel)
/// index pairs, and how many there are.
#[inline(always)]
fn pixel_taps(geometry: &Geometry, oy: usize, ox: usize) -> ([(usize, usize); 9], usize) {
    let mut valid = [(0, 0); 9];
    let mut count = 0;
    for ky in 0..3 {
        let iy = (oy * geometry.stride + ky).wrapping_sub(geometry.pad_top);
        if iy >= geometry.in_h {
            continue;
        }
        for kx in 0..3 {
            let ix = (ox * geometry.stride + kx).wrapping_sub(1);
            if ix < geometry.in_w {
                valid[count] = (ky * 3 + kx, iy * geometry.in_w + ix);
                count += 1;
            }
        }
    }
    (valid, count)
}

/// The row of `input` that output row `oy` reads with kernel row `ky`, and that row's weights
/// (zero where the row is padding: the in-image row 0 is read instead, and counts nothing).
#[inline(always)]
fn tap_row(geometry: &Geometry, oy: usize, ky: usize, taps: &[f32; 9]) -> (usize, [f32; 3]) {
    let iy = (oy * geometry.stride + ky).wrapping_sub(geometry.pad_top);
    if iy < geometry.in_h {
        (iy, [taps[ky * 3], taps[ky * 3 + 1], taps[ky * 3 + 2]])
    } else {
        (0, [0.0; 3])
    }
}

mod portable {
    use super::{Clamp, Geometry, tap_row};

    /// One output value at column `ox`, every tap bounds-checked. `mul_add` is one instruction
    /// wherever a vector kernel runs (and inlines this); only an x86 CPU without FMA, the
    /// portable kernel's one production use, pays a library call for it.
    #[inline(always)]
    pub(super) fn column(
        geometry: &Geometry,
        rows: [(&[f32], [f32; 3]); 3],
        ox: usize,
        bias: f32,
        clamp: Clamp,
    ) -> f32 {
        let mut acc = bias;
        for (row, w) in rows {
            for (kx, weight) in w.iter().enumerate() {
                let ix = (ox * geometry.stride + kx).wrapping_sub(1);
                if ix < geometry.in_w {
                    acc = weight.mul_add(row[ix], acc);
                }
            }
        }
        clamp.apply(acc)
    }

    /// The columns a vector kernel leaves to the portable one: column 0 (its left tap is
    /// padding) and every column from `from` on (the row's tail).
    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    #[inline(always)]
    pub(super) fn edges(
        geometry: &Geometry,
        rows: [(&[f32], [f32; 3]); 3],
        out_row: &mut [f32],
        from: usize,
        bias: f32,
        clamp: Clamp,
    ) {
        out_row[0] = column(geometry, rows, 0, bias, clamp);
        for (i, value) in out_row.iter_mut().enumerate().skip(from) {
            *value = column(geometry, rows, i, bias, clamp);
        }
    }

    /// The three input rows and weights of output row `oy`.
    #[inline(always)]
    pub(super) fn rows<'a>(
        geometry: &Geometry,
        input: &'a [f32],
        taps: &[f32; 9],
        oy: usize,
    ) -> [(&'a [f32], [f32; 3]); 3] {
        let w = geometry.in_w;
        [0, 1, 2].map(|ky| {
            let (iy, weights) = tap_row(geometry, oy, ky, taps);
            (&input[iy * w..(iy + 1) * w], weights)
        })
    }

    /// One channel-last output pixel: `out` holds its channels, `valid` its (tap, pixel) pairs.
    pub(super) fn pixel(
        input: &[f32],
        taps: &[f32],
        bias: &[f32],
        valid: &[(usize, usize)],
        clamp: Clamp,
        out: &mut [f32],
    ) {
        let c = out.len();
        out.copy_from_slice(&bias[..c]);
        for &(tap, px) in valid {
            let (w, x) = (&taps[tap * c..(tap + 1) * c], &input[px * c..(px + 1) * c]);
            for ((o, w), x) in out.iter_mut().zip(w).zip(x) {
                *o = w.mul_add(*x, *o);
            }
        }
        for o in out {
            *o = clamp.apply(*o);
        }
    }

    pub(super) fn plane(
        geometry: &Geometry,
        input: &[f32],
        taps: &[f32; 9],
        bias: f32,
        clamp: Clamp,
        output: &mut [f32],
    ) {
        let out_w = geometry.out_w();
        for (oy, out_row) in output.chunks_exact_mut(out_w).enumerate() {
            let rows = rows(geometry, input, taps, oy);
            for (ox, out) in out_row.iter_mut().enumerate() {
                *out = column(geometry, rows, ox, bias, clamp);
            }
        }
    }
}

/// The columns `[1, end)` whose taps all lie inside the row, for vectors of `lanes` outputs:
/// returns how many outputs from column 1 on the vector loop covers.
#[inline(always)]
fn vector_columns(geometry: &Geometry, lanes: usize) -> usize {
    // Output ox reads input columns stride*ox - 1 ..= stride*ox + 1; a vector of `lanes`
    // outputs from ox also loads whole vectors, up to stride*(ox + lanes) - 1 + 1 for stride 2
    // (its deinterleaving loads) and ox + lanes for stride 1.
    let w = geometry.in_w;
    let mut n = 0;
    while {
        let ox = 1 + n;
        let last_read = if geometry.stride == 1 {
            ox + lanes
        } else {
            2 * ox + 2 * lanes - 1
        };
        last_read < w
    } {
        n += lanes;
    }
    n
}

/// The start of one more vector of `lanes` outputs after the `covered` columns from column 1
/// on ([`vector_columns`]), overlapping the last of them: the largest start whose loads stay
/// inside the row, when it reaches past them. Its columns past `1 + covered` then need no
/// portable kernel, which leaves at most the last column (its right tap is padding) instead of
/// up to `lanes` columns: on the deep layers' narrow planes (20 and 40 columns) those scalar
/// columns cost more than the vectors.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[inline(always)]
fn overlapping_vector(geometry: &Geometry, lanes: usize, covered: usize) -> Option<usize> {
    if covered == 0 {
        return None;
    }
    // The largest start that `vector_columns`' condition admits.
    let w = geometry.in_w;
    let last = if geometry.stride == 1 {
        w - lanes - 1
    } else {
        (w - 2 * lanes) / 2
    };
    (last + lanes > 1 + covered).then_some(last)
}

/// The output rows `[first, end)` of a stride-1 geometry whose three tap rows all lie inside
/// the input (output row `oy` reads input rows `oy - pad_top ..= oy + 2 - pad_top`): every
/// row of a band but at the image's top and bottom edges.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn inner_rows(geometry: &Geometry) -> (usize, usize) {
    let first = geometry.pad_top.min(geometry.out_h);
    let end = (geometry.in_h + geometry.pad_top)
        .saturating_sub(2)
        .min(geometry.out_h);
    (first, end.max(first))
}

// The row kernels load and store through fixed-size arrays taken by reference and
// reinterpreted by value, each load bounds-checked once, a predictable branch. They were
// written when the dev profile kept debug assertions on for this crate, where `pointer::add`
// and raw-pointer accesses carry UB-check branches that spilled every vector to the stack
// (the same finding as `hfloc_core::matching::kernel`). The crate now builds without them
// (the root Cargo.toml), and x86's flat stretch, whose bounds hold for the whole plane, loads
// raw.

/// `N` values of `row` from `at`, as an array.
#[inline(always)]
fn lanes<const N: usize>(row: &[f32], at: usize) -> [f32; N] {
    match row.get(at..at + N).map(<&[f32; N]>::try_from) {
        Some(Ok(values)) => *values,
        _ => unreachable!("vector_columns keeps every load inside the row"),
    }
}

/// The `N` outputs of `row` from `at`, as an array to assign.
#[inline(always)]
fn lanes_mut<const N: usize>(row: &mut [f32], at: usize) -> &mut [f32; N] {
    match row.get_mut(at..at + N).map(<&mut [f32; N]>::try_from) {
        Some(Ok(values)) => values,
        _ => unreachable!("vector_columns keeps every store inside the row"),
    }
}

/// Channels `from..c` (fewer than one vector) of a channel-last pixel, for the vector kernels.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[inline(always)]
fn portable_tail(
    input: &[f32],
    taps: &[f32],
    bias: &[f32],
    valid: &[(usize, usize)],
    clamp: Clamp,
    from: usize,
    c: usize,
) -> [f32; 8] {
    let mut out = [0.0f32; 8];
    for (i, o) in out.iter_mut().enumerate().take(c - from) {
        let k = from + i;
        let mut acc = bias[k];
        for &(tap, px) in valid {
            acc = taps[tap * c + k].mul_add(input[px * c + k], acc);
        }
        *o = clamp.apply(acc);
    }
    out
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::{
        Clamp, Geometry, inner_rows, lanes, lanes_mut, overlapping_vector, portable, portable_tail,
        vector_columns,
    };

    #[inline(always)]
    fn load(row: &[f32], at: usize) -> __m256 {
        // SAFETY: [f32; 8] and __m256 have the same size and every bit pattern is valid.
        unsafe { std::mem::transmute::<[f32; 8], __m256>(lanes::<8>(row, at)) }
    }

    /// Even and odd elements of the 16 floats `a ++ b`, each with its middle two 64-bit
    /// pairs swapped: `[a0 a2 b0 b2 | a4 a6 b4 b6]` for the even ones. Every tap's inputs
    /// come in this order, so a stride-2 sum is formed lane by lane in it and put in order
    /// once ([`pairs_in_order`]), not once per load pair: the lane-crossing permute is the
    /// costly shuffle.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn deinterleave_pair_swapped(a: __m256, b: __m256) -> (__m256, __m256) {
        let even = _mm256_shuffle_ps::<0b10_00_10_00>(a, b);
        let odd = _mm256_shuffle_ps::<0b11_01_11_01>(a, b);
        (even, odd)
    }

    /// 64-bit pairs [p0 p1 p2 p3] -> [p0 p2 p1 p3].
    #[inline]
    #[target_feature(enable = "avx2")]
    fn pairs_in_order(v: __m256) -> __m256 {
        _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(v)))
    }

    /// The left, centre and right taps' inputs of output columns `ox .. ox + 8`; at stride 2
    /// in [`deinterleave_pair_swapped`]'s lane order.
    macro_rules! row_loads {
        ($stride:expr, $row:expr, $ox:expr) => {{
            let (row, ox): (&[f32], usize) = ($row, $ox);
            if $stride == 1 {
                (load(row, ox - 1), load(row, ox), load(row, ox + 1))
            } else {
                let base = 2 * ox;
                let (centre, right) =
                    deinterleave_pair_swapped(load(row, base), load(row, base + 8));
                let (_, left) = deinterleave_pair_swapped(load(row, base - 2), load(row, base + 6));
                (left, centre, right)
            }
        }};
    }

    /// One kernel row's three taps (`w`, vectors) times the row's input at output columns
    /// `ox .. ox + 8`, added to `acc` by fused multiply-adds. A macro, not a function: a
    /// `target_feature` function is not inlined at this profile's opt-level, and the call
    /// spilled every vector.
    macro_rules! row_taps {
        ($stride:expr, $acc:expr, $row:expr, $ox:expr, $w:expr) => {{
            let (row, ox, w): (&[f32], usize, &[__m256; 3]) = ($row, $ox, $w);
            let (left, centre, right) = row_loads!($stride, row, ox);
            let acc = _mm256_fmadd_ps(w[0], left, $acc);
            let acc = _mm256_fmadd_ps(w[1], centre, acc);
            _mm256_fmadd_ps(w[2], right, acc)
        }};
    }

    /// One channel-last output pixel, eight channels per step (see `portable::pixel`).
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn pixel(
        input: &[f32],
        taps: &[f32],
        bias: &[f32],
        valid: &[(usize, usize)],
        clamp: Clamp,
        out: &mut [f32],
    ) {
        let c = out.len();
        let (lo, hi) = (_mm256_set1_ps(clamp.lo), _mm256_set1_ps(clamp.hi));
        let mut k = 0;
        while k + 8 <= c {
            let mut acc = load(bias, k);
            for &(tap, px) in valid {
                acc = _mm256_fmadd_ps(load(taps, tap * c + k), load(input, px * c + k), acc);
            }
            let value = _mm256_min_ps(_mm256_max_ps(acc, lo), hi);
            // SAFETY: as in `load`.
            *lanes_mut::<8>(out, k) = unsafe { std::mem::transmute::<__m256, [f32; 8]>(value) };
            k += 8;
        }
        if k < c {
            let tail = portable_tail(input, taps, bias, valid, clamp, k, c);
            out[k..].copy_from_slice(&tail[..c - k]);
        }
    }

    /// # Safety
    /// The CPU has AVX2 and FMA; `input` and `output` are whole planes of `geometry`.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn plane(
        geometry: &Geometry,
        input: &[f32],
        taps: &[f32; 9],
        bias: f32,
        clamp: Clamp,
        output: &mut [f32],
    ) {
        if geometry.stride == 1 {
            plane_strided::<1>(geometry, input, taps, bias, clamp, output);
        } else {
            plane_strided::<2>(geometry, input, taps, bias, clamp, output);
        }
    }

    #[target_feature(enable = "avx2,fma")]
    fn plane_strided<const STRIDE: usize>(
        geometry: &Geometry,
        input: &[f32],
        taps: &[f32; 9],
        bias: f32,
        clamp: Clamp,
        output: &mut [f32],
    ) {
        let out_w = geometry.out_w();
        let vector = vector_columns(geometry, 8);
        let overlap = overlapping_vector(geometry, 8, vector);
        let (lo, hi, b) = (
            _mm256_set1_ps(clamp.lo),
            _mm256_set1_ps(clamp.hi),
            _mm256_set1_ps(bias),
        );
        let zero = [_mm256_setzero_ps(); 3];
        let mut weights = [zero; 3];
        for (ky, row) in weights.iter_mut().enumerate() {
            for (kx, w) in row.iter_mut().enumerate() {
                *w = _mm256_set1_ps(taps[ky * 3 + kx]);
            }
        }
        // At stride 1 the inner rows run as one flat stretch; the rows at the image's top and
        // bottom edges, and planes too narrow or short for it, run a row at a time.
        let (first, end) = inner_rows(geometry);
        let flat = STRIDE == 1 && geometry.in_w >= 8 && (end - first) * geometry.in_w >= 10;
        if flat {
            // SAFETY: AVX2 and FMA are enabled here; the conditions are the ones just checked.
            unsafe { inner_rows_flat(geometry, input, taps, &weights, bias, clamp, output) };
        }
        for (oy, out_row) in output.chunks_exact_mut(out_w).enumerate() {
            if flat && (first..end).contains(&oy) {
                continue;
            }
            let rows = portable::rows(geometry, input, taps, oy);
            // Rows outside the image read row 0 with zero weights (see `tap_row`).
            let w = [0, 1, 2].map(|ky| {
                if rows[ky].1 == [0.0; 3] {
                    &zero
                } else {
                    &weights[ky]
                }
            });
            let mut ox = 1;
            // The clamped outputs of columns `ox .. ox + 8`, in order.
            macro_rules! columns {
                ($ox:expr) => {{
                    let acc = row_taps!(STRIDE, b, rows[0].0, $ox, w[0]);
                    let acc = row_taps!(STRIDE, acc, rows[1].0, $ox, w[1]);
                    let acc = row_taps!(STRIDE, acc, rows[2].0, $ox, w[2]);
                    let acc = if STRIDE == 2 {
                        pairs_in_order(acc)
                    } else {
                        acc
                    };
                    _mm256_min_ps(_mm256_max_ps(acc, lo), hi)
                }};
            }
            while ox < 1 + vector {
                let value = columns!(ox);
                // SAFETY: as in `load`.
                *lanes_mut::<8>(out_row, ox) =
                    unsafe { std::mem::transmute::<__m256, [f32; 8]>(value) };
                ox += 8;
            }
            if let Some(last) = overlap {
                // SAFETY: as in `load`.
                let value = unsafe { std::mem::transmute::<__m256, [f32; 8]>(columns!(last)) };
                out_row[ox..last + 8].copy_from_slice(&value[ox - last..]);
                ox = last + 8;
            }
            portable::edges(geometry, rows, out_row, ox, bias, clamp);
        }
    }

    /// Stride 1: the [`inner_rows`] as one stretch of the flattened plane. Output `o` reads
    /// input `o + (ky - pad_top) * w + kx - 1` at every tap, so vectors of 8 consecutive
    /// outputs run across row ends; the left tap of a row's first column and the right tap of
    /// its last read the neighbouring row's input, masked to zero (a fused multiply-add of zero
    /// leaves the sum as skipping the tap does). Only the stretch's first and last values go to
    /// the portable kernel, so a 20- or 40-column row costs its vectors and nothing per row.
    /// The loads and stores are raw: the bounds are checked once, here, for the whole stretch.
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA; the geometry has stride 1 and at least 8 columns, and its
    /// inner rows hold at least 10 values.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn inner_rows_flat(
        geometry: &Geometry,
        input: &[f32],
        taps: &[f32; 9],
        weights: &[[__m256; 3]; 3],
        bias: f32,
        clamp: Clamp,
        output: &mut [f32],
    ) {
        let w = geometry.in_w;
        let (first, end) = inner_rows(geometry);
        let (start, stop) = (first * w, end * w);
        // The last vector ends one value before the stretch does, its right taps at input
        // (end + 2 - pad_top) * w - 1; the first starts one after, its left taps at input 0.
        assert!(
            geometry.stride == 1
                && w >= 8
                && stop >= start + 10
                && first >= geometry.pad_top
                && stop <= output.len()
                && (end + 2 - geometry.pad_top) * w <= input.len(),
            "flat depthwise stretch outside its planes"
        );
        let below = geometry.pad_top * w + 1;
        let last_start = stop - 9;
        let (lo, hi, b) = (
            _mm256_set1_ps(clamp.lo),
            _mm256_set1_ps(clamp.hi),
            _mm256_set1_ps(bias),
        );
        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let (zero, last_column, width, eight) = (
            _mm256_setzero_si256(),
            _mm256_set1_epi32(w as i32 - 1),
            _mm256_set1_epi32(w as i32),
            _mm256_set1_epi32(8),
        );
        // Columns of lanes `c .. c + 8` with `c < 2 w - 8`, brought back into the row (w >= 8).
        macro_rules! wrapped {
            ($columns:expr) => {{
                let columns = $columns;
                _mm256_sub_epi32(
                    columns,
                    _mm256_and_si256(_mm256_cmpgt_epi32(columns, last_column), width),
                )
            }};
        }
        // The columns of output lanes `o .. o + 8`.
        macro_rules! columns_at {
            ($o:expr) => {
                wrapped!(_mm256_add_epi32(_mm256_set1_epi32(($o % w) as i32), lane))
            };
        }
        let (x, y) = (input.as_ptr(), output.as_mut_ptr());
        // The 8 outputs from `o`, clamped, for lanes in `columns`.
        macro_rules! vector {
            ($o:expr, $columns:expr) => {{
                let columns = $columns;
                let first_column = _mm256_castsi256_ps(_mm256_cmpeq_epi32(columns, zero));
                let last = _mm256_castsi256_ps(_mm256_cmpeq_epi32(columns, last_column));
                // SAFETY: input `o - below .. o - below + 2 w + 10` lies inside `input` for
                // every `o` the loops below reach (the assertion above).
                let mut row = unsafe { x.add($o - below) };
                let mut acc = b;
                for row_weights in weights {
                    // SAFETY: as above.
                    let (left, centre, right) = unsafe {
                        (
                            _mm256_andnot_ps(first_column, _mm256_loadu_ps(row)),
                            _mm256_loadu_ps(row.add(1)),
                            _mm256_andnot_ps(last, _mm256_loadu_ps(row.add(2))),
                        )
                    };
                    acc = _mm256_fmadd_ps(row_weights[0], left, acc);
                    acc = _mm256_fmadd_ps(row_weights[1], centre, acc);
                    acc = _mm256_fmadd_ps(row_weights[2], right, acc);
                    // Wrapping: after the last kernel row it points past the taps read.
                    row = row.wrapping_add(w);
                }
                _mm256_min_ps(_mm256_max_ps(acc, lo), hi)
            }};
        }
        // Two vectors a step, two independent chains of nine dependent multiply-adds (8 %
        // faster than one in the bench's cache-resident planes).
        let mut o = start + 1;
        let mut columns = columns_at!(o);
        while o + 16 < stop {
            let next = wrapped!(_mm256_add_epi32(columns, eight));
            let (here, after) = (vector!(o, columns), vector!(o + 8, next));
            // SAFETY: `o + 16 < stop <= output.len()`.
            unsafe {
                _mm256_storeu_ps(y.add(o), here);
                _mm256_storeu_ps(y.add(o + 8), after);
            }
            columns = wrapped!(_mm256_add_epi32(next, eight));
            o += 16;
        }
        if o + 8 < stop {
            let here = vector!(o, columns);
            // SAFETY: `o + 8 < stop`.
            unsafe { _mm256_storeu_ps(y.add(o), here) };
            o += 8;
        }
        if o < stop - 1 {
            // One more vector, overlapping the one before, ends the stretch.
            let here = vector!(last_start, columns_at!(last_start));
            // SAFETY: `last_start + 8 = stop - 1`.
            unsafe { _mm256_storeu_ps(y.add(last_start), here) };
        }
        for (oy, ox) in [(first, 0), (end - 1, w - 1)] {
            let rows = portable::rows(geometry, input, taps, oy);
            output[oy * w + ox] = portable::column(geometry, rows, ox, bias, clamp);
        }
    }
}

#[cfg(target_arch = "aarch64")]
mod aarch64 {
    use std::arch::aarch64::*;

    use super::{
        Clamp, Geometry, lanes, lanes_mut, overlapping_vector, portable, portable_tail,
        vector_columns,
    };

    #[inline(always)]
    fn load(row: &[f32], at: usize) -> float32x4_t {
        // SAFETY: [f32; 4] and float32x4_t have the same size and every bit pattern is valid.
        unsafe { std::mem::transmute::<[f32; 4], float32x4_t>(lanes::<4>(row, at)) }
    }

    /// The left, centre and right taps' inputs of output columns `ox .. ox + 4`.
    macro_rules! row_loads {
        ($stride:expr, $row:expr, $ox:expr) => {{
            let (row, ox): (&[f32], usize) = ($row, $ox);
            if $stride == 1 {
                (load(row, ox - 1), load(row, ox), load(row, ox + 1))
            } else {
                let (here, next) = (load(row, 2 * ox), load(row, 2 * ox + 4));
                let (before, after) = (load(row, 2 * ox - 2), load(row, 2 * ox + 2));
                (
                    vuzp2q_f32(before, after),
                    vuzp1q_f32(here, next),
                    vuzp2q_f32(here, next),
                )
            }
        }};
    }

    /// One channel-last output pixel, four channels per step (see `portable::pixel`).
    #[target_feature(enable = "neon")]
    pub(super) unsafe fn pixel(
        input: &[f32],
        taps: &[f32],
        bias: &[f32],
        valid: &[(usize, usize)],
        clamp: Clamp,
        out: &mut [f32],
    ) {
        let c = out.len();
        let (lo, hi) = (vdupq_n_f32(clamp.lo), vdupq_n_f32(clamp.hi));
        let mut k = 0;
        while k + 4 <= c {
            let mut acc = load(bias, k);
            for &(tap, px) in valid {
                acc = vfmaq_f32(acc, load(taps, tap * c + k), load(input, px * c + k));
            }
            let value = vminq_f32(vmaxq_f32(acc, lo), hi);
            // SAFETY: as in `load`.
            *lanes_mut::<4>(out, k) =
                unsafe { std::mem::transmute::<float32x4_t, [f32; 4]>(value) };
            k += 4;
        }
        if k < c {
            let tail = portable_tail(input, taps, bias, valid, clamp, k, c);
            out[k..].copy_from_slice(&tail[..c - k]);
        }
    }

    /// # Safety
    /// `input` and `output` are whole planes of `geometry` (NEON is always present).
    #[target_feature(enable = "neon")]
    pub(super) unsafe fn plane(
        geometry: &Geometry,
        input: &[f32],
        taps: &[f32; 9],
        bias: f32,
        clamp: Clamp,
        output: &mut [f32],
    ) {
        if geometry.stride == 1 {
            plane_strided::<1>(geometry, input, taps, bias, clamp, output);
        } else {
            plane_strided::<2>(geometry, input, taps, bias, clamp, output);
        }
    }

    #[target_feature(enable = "neon")]
    fn plane_strided<const STRIDE: usize>(
        geometry: &Geometry,
        input: &[f32],
        taps: &[f32; 9],
        bias: f32,
        clamp: Clamp,
        output: &mut [f32],
    ) {
        let out_w = geometry.out_w();
        let vector = vector_columns(geometry, 4);
        let overlap = overlapping_vector(geometry, 4, vector);
        let (lo, hi, b) = (
            vdupq_n_f32(clamp.lo),
            vdupq_n_f32(clamp.hi),
            vdupq_n_f32(bias),
        );
        for (oy, out_row) in output.chunks_exact_mut(out_w).enumerate() {
            let rows = portable::rows(geometry, input, taps, oy);
            let mut ox = 1;
            // The clamped outputs of columns `ox .. ox + 4`.
            macro_rules! columns {
                ($ox:expr) => {{
                    let mut acc = b;
                    for (row, w) in rows {
                        let (left, centre, right) = row_loads!(STRIDE, row, $ox);
                        acc = vfmaq_n_f32(acc, left, w[0]);
                        acc = vfmaq_n_f32(acc, centre, w[1]);
                        acc = vfmaq_n_f32(acc, right, w[2]);
                    }
                    vminq_f32(vmaxq_f32(acc, lo), hi)
                }};
            }
            while ox < 1 + vector {
                let value = columns!(ox);
                // SAFETY: as in `load`.
                *lanes_mut::<4>(out_row, ox) =
                    unsafe { std::mem::transmute::<float32x4_t, [f32; 4]>(value) };
                ox += 4;
            }
            if let Some(last) = overlap {
                // SAFETY: as in `load`.
                let value = unsafe { std::mem::transmute::<float32x4_t, [f32; 4]>(columns!(last)) };
                out_row[ox..last + 4].copy_from_slice(&value[ox - last..]);
                ox = last + 4;
            }
            portable::edges(geometry, rows, out_row, ox, bias, clamp);
        }
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

    use super::*;

    /// A deterministic pseudo-random sequence in [-1, 1).
    fn values(seed: u64, n: usize) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    /// The convolution written from its definition, in f64.
    fn direct(
        g: &Geometry,
        input: &[f32],
        weights: &[f32],
        bias: &[f32],
        clamp: Clamp,
    ) -> Vec<f32> {
        let mut out = Vec::new();
        for c in 0..g.channels {
            for oy in 0..g.out_h {
                for ox in 0..g.out_w() {
                    let mut acc = f64::from(bias[c]);
                    for ky in 0..3 {
                        for kx in 0..3 {
                            let iy = (oy * g.stride + ky) as isize - g.pad_top as isize;
                            let ix = (ox * g.stride + kx) as isize - 1;
                            if iy >= 0
                                && ix >= 0
                                && (iy as usize) < g.in_h
                                && (ix as usize) < g.in_w
                            {
                                acc += f64::from(weights[c * 9 + ky * 3 + kx])
                                    * f64::from(
                                        input
                                            [c * g.in_plane() + iy as usize * g.in_w + ix as usize],
                                    );
                            }
                        }
                    }
                    out.push((acc as f32).max(clamp.lo).min(clamp.hi));
                }
            }
        }
        out
    }

    fn run(
        kernel: Kernel,
        g: &Geometry,
        input: &[f32],
        weights: &[f32],
        bias: &[f32],
        clamp: Clamp,
    ) -> Vec<f32> {
        let mut out = vec![f32::NAN; g.channels * g.out_plane()];
        kernel.run(g, 0, input, weights, bias, clamp, &mut out);
        out
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn every_kernel_matches_the_definition_at_every_size_stride_and_border() {
        for stride in [1, 2] {
            for in_h in 1..7 {
                for in_w in 1..41 {
                    let g = Geometry::padded(3, in_h, in_w, stride);
                    let input = values((in_h * 100 + in_w) as u64, g.channels * g.in_plane());
                    let weights = values(7, g.channels * 9);
                    let bias = values(11, g.channels);
                    for clamp in [Clamp::NONE, Clamp { lo: 0.0, hi: 0.5 }] {
                        let want = direct(&g, &input, &weights, &bias, clamp);
                        for kernel in [Kernel::Portable, Kernel::best()] {
                            let got = run(kernel, &g, &input, &weights, &bias, clamp);
                            assert!(
                                max_diff(&got, &want) < 1e-5,
                                "{kernel:?} stride {stride} {in_w}x{in_h}: off by {}",
                                max_diff(&got, &want)
                            );
                        }
                    }
                }
            }
        }
    }

    /// `[C, H, W]` planes to `[H, W, C]`.
    fn channel_last(planes: &[f32], c: usize, hw: usize) -> Vec<f32> {
        (0..hw * c).map(|i| planes[(i % c) * hw + i / c]).collect()
    }

    #[test]
    fn channel_last_kernels_match_the_definition_at_every_size_stride_and_channel_count() {
        for stride in [1, 2] {
            for channels in [1, 3, 8, 13, 20] {
                for (in_h, in_w) in [(1, 1), (2, 5), (5, 2), (6, 7), (9, 16)] {
                    let g = Geometry::padded(channels, in_h, in_w, stride);
                    let input = values(
                        (channels * 1000 + in_h * 10 + in_w) as u64,
                        channels * g.in_plane(),
                    );
                    let weights = values(17, channels * 9);
                    let bias = values(19, channels);
                    let clamp = Clamp { lo: -0.3, hi: 0.4 };
                    let want = channel_last(
                        &direct(&g, &input, &weights, &bias, clamp),
                        channels,
                        g.out_plane(),
                    );
                    let hwc = channel_last(&input, channels, g.in_plane());
                    let taps = channel_last(&weights, channels, 9);
                    for kernel in [Kernel::Portable, Kernel::best()] {
                        let mut got = vec![f32::NAN; want.len()];
                        // Two chunks of rows, as the executor splits them.
                        let split = g.out_h / 2 * g.out_w() * channels;
                        let (top, bottom) = got.split_at_mut(split);
                        kernel.run_channel_last(&g, 0, &hwc, &taps, &bias, clamp, top);
                        kernel.run_channel_last(&g, g.out_h / 2, &hwc, &taps, &bias, clamp, bottom);
                        assert!(
                            max_diff(&got, &want) < 1e-5,
                            "{kernel:?} stride {stride} {channels}x{in_h}x{in_w}: off by {}",
                            max_diff(&got, &want)
                        );
                    }
                }
            }
        }
    }

    /// One arithmetic in every kernel: the vector kernels' outputs equal the portable
    /// kernel's at every position (`==`, so a zero may differ only in its sign), whole images
    /// and bands without the top padding row, at both strides and every width the paths split
    /// at (the flat stretch, the row vectors, the overlapping vector and the scalar columns).
    #[test]
    fn vector_kernels_reproduce_the_portable_kernel_exactly() {
        for stride in [1, 2] {
            for in_w in 1..60 {
                for (in_h, pad_top) in [(1, 1), (2, 1), (3, 0), (4, 1), (5, 0), (9, 1), (9, 0)] {
                    let out_h = if pad_top == 1 {
                        Geometry::padded(1, in_h, in_w, stride).out_h
                    } else {
                        (in_h - 2).div_ceil(stride)
                    };
                    let g = Geometry {
                        channels: 2,
                        in_h,
                        in_w,
                        stride,
                        pad_top,
                        out_h,
                    };
                    let input = values((in_w * 10 + in_h) as u64, g.channels * g.in_plane());
                    let (weights, bias) = (values(3, g.channels * 9), values(5, g.channels));
                    let clamp = Clamp { lo: -0.5, hi: 0.5 };
                    let want = run(Kernel::Portable, &g, &input, &weights, &bias, clamp);
                    let got = run(Kernel::best(), &g, &input, &weights, &bias, clamp);
                    for (i, (got, want)) in got.iter().zip(&want).enumerate() {
                        assert!(
                            got == want,
                            "stride {stride}, {in_w}x{in_h}, pad {pad_top}, output {i}: {got} != {want}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn bands_of_rows_reproduce_the_whole_image_in_both_layouts() {
        for stride in [1, 2] {
            for (in_h, band) in [(9, 1), (10, 2), (11, 3), (16, 4), (7, 7)] {
                let whole = Geometry::padded(5, in_h, 13, stride);
                let plane = whole.in_plane();
                let input = values((in_h * 7 + band) as u64, 5 * plane);
                let (weights, bias) = (values(23, 5 * 9), values(29, 5));
                let want = direct(&whole, &input, &weights, &bias, Clamp::NONE);
                let taps = channel_last(&weights, 5, 9);
                let mut got = vec![f32::NAN; want.len()];
                let mut got_last = vec![f32::NAN; want.len()];
                let mut a = 0;
                while a < whole.out_h {
                    let b = (a + band).min(whole.out_h);
                    let (first, end, pad_top) = band_rows(stride, in_h, a, b);
                    let g = Geometry {
                        in_h: end - first,
                        pad_top,
                        out_h: b - a,
                        ..whole
                    };
                    let rows: Vec<f32> = (0..5)
                        .flat_map(|c| input[c * plane + first * 13..c * plane + end * 13].to_vec())
                        .collect();
                    let out = run(Kernel::best(), &g, &rows, &weights, &bias, Clamp::NONE);
                    for c in 0..5 {
                        let (dst, src) = (c * whole.out_plane() + a * g.out_w(), c * g.out_plane());
                        got[dst..dst + g.out_plane()]
                            .copy_from_slice(&out[src..src + g.out_plane()]);
                    }
                    let hwc = channel_last(&rows, 5, g.in_plane());
                    let row = g.out_w() * 5;
                    Kernel::best().run_channel_last(
                        &g,
                        0,
                        &hwc,
                        &taps,
                        &bias,
                        Clamp::NONE,
                        &mut got_last[a * row..b * row],
                    );
                    a = b;
                }
                let tag = format!("stride {stride}, {in_h} rows in bands of {band}");
                assert!(
                    max_diff(&got, &want) < 1e-5,
                    "{tag}: off by {}",
                    max_diff(&got, &want)
                );
                let want_last = channel_last(&want, 5, whole.out_plane());
                assert!(
                    max_diff(&got_last, &want_last) < 1e-5,
                    "{tag}, channel-last"
                );
            }
        }
    }

    #[test]
    fn a_channel_range_reads_its_own_weights_and_bias() {
        let g = Geometry::padded(4, 5, 19, 2);
        let input = values(3, g.channels * g.in_plane());
        let weights = values(5, g.channels * 9);
        let bias = values(9, g.channels);
        let whole = run(Kernel::best(), &g, &input, &weights, &bias, Clamp::NONE);
        let mut tail = vec![0.0; 2 * g.out_plane()];
        Kernel::best().run(
            &g,
            2,
            &input[2 * g.in_plane()..],
            &weights,
            &bias,
            Clamp::NONE,
            &mut tail,
        );
        assert_eq!(tail, whole[2 * g.out_plane()..]);
    }

    #[test]
    fn output_size_is_the_padded_convolutions() {
        let g = Geometry::padded(1, 480, 639, 2);
        assert_eq!((g.out_h, g.out_w()), (240, 320));
        let g = Geometry::padded(1, 60, 80, 1);
        assert_eq!((g.out_h, g.out_w()), (60, 80));
    }
}
