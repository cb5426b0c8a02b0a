//! The integer product of [`super::QConv`]: int8 activations times int8 weights into i32,
//! requantised to int8 in the store.
//!
//! The product is `out[o][p] = requant(sum_k w[o][k] * (a[k][p] - a0))` over the activations
//! `a` (K values per pixel: one per input channel, or per input channel and kernel tap, read
//! channel-first or channel-last, [`Rows`]), stored in either layout ([`Output`]). VNNI
//! (`vpdpbusd`) multiplies unsigned by signed bytes, four along K per 32-bit lane, so the
//! activations are offset to unsigned (`u = a + 128`) and packed, a block of pixels at a time,
//! into 16-pixel groups of four K values each; the offset and the zero point fold into one
//! per-channel constant ([`Requant::offset`]). aarch64's `sdot` multiplies signed bytes: it
//! reads the same packing without the offset, and its constant folds the signed zero point
//! instead ([`QKernel::offsets`]). One pass of the
//! packed block serves every output channel, and the result is scaled, rounded and saturated
//! before it is stored, so no i32 tensor is ever written (tract's lowering writes it and runs
//! a dozen passes over it).

/// Pixels packed at a time: the packed block (K x this many bytes; 288 KiB for the 3x3 head
/// convolutions' K of 1,152) stays in L2 while every output channel reads it.
pub const BLOCK_PIXELS: usize = 256;

/// Pixels per packed group: one 512-bit vector of 32-bit lanes.
const GROUP: usize = 16;

/// Bytes of one packed group for one quad of K: 16 pixels x 4 values.
const QUAD_BYTES: usize = GROUP * 4;

/// How each output channel's i32 sum becomes an int8 value:
/// `saturate_i8(round_ties_even((sum + offset) * multiplier) + output_zero)`, with the product
/// taken as [`Rounding`] says.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Requant {
    /// `a_scale * w_scale[o] / out_scale`.
    pub multiplier: f32,
    /// The bias minus the input zero point, as the kernel reads the activations (unsigned or
    /// signed), times the channel's weight sum ([`QKernel::offsets`]).
    pub offset: i32,
}

/// How the product of a sum and its multiplier is rounded, as tract 0.23 rounds it: a
/// per-tensor scale in fixed point (`QScale`: the exact product, rounded once), per-channel
/// scales by an f32 multiply (the `Scale` operator: the product rounds to f32 first). The two
/// differ at near-ties: 5 x 0.1f32 is 0.500000007 exactly, 0.5 in f32. So the 3x3 convolutions
/// give tract's integers bit for bit; the 1x1 products still round a few near-ties the other
/// way (179 of the 312,000 keypoint logits of a 640x480 frame; 826 with the exact product
/// everywhere), for a reason in tract's 1x1 lowering that was not traced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Rounding {
    /// The product in f32, then rounded: per-channel scales.
    F32Product,
    /// The exact product (in f64, where an i32 times an f32 is exact), rounded: a per-tensor
    /// scale.
    ExactProduct,
}

/// Requantises one sum, exactly as the vector kernels do.
fn requant(sum: i32, r: Requant, output_zero: i32, rounding: Rounding) -> i8 {
    let sum = sum.wrapping_add(r.offset);
    let scaled = match rounding {
        Rounding::F32Product => (sum as f32 * r.multiplier).round_ties_even() as f64,
        Rounding::ExactProduct => (sum as f64 * r.multiplier as f64).round_ties_even(),
    };
    // Clamped to where either side of the zero point still saturates as it should (the vector
    // kernel clamps the same way before its conversion to i32).
    let value = scaled.clamp(-REQUANT_BOUND, REQUANT_BOUND) as i32 + output_zero;
    value.clamp(i8::MIN as i32, i8::MAX as i32) as i8
}

/// Scaled sums are clamped to this before conversion: beyond it, and with an output zero point
/// in the int8 range, every value saturates.
const REQUANT_BOUND: f64 = 512.0;

/// Where the K rows of the product's activations are.
#[derive(Debug, Clone, Copy)]
pub enum Rows<'a> {
    /// Row `k` is `data[k * stride..][..P]`, signed (the channel-first input of a 1x1
    /// convolution, read in place).
    Signed { data: &'a [i8], stride: usize },
    /// Row `k` starts at `starts[k]` in `data`, already offset to unsigned (the phase planes of
    /// a padded input, [`super::qconv`]).
    Unsigned { data: &'a [u8], starts: &'a [usize] },
    /// Pixel `p` holds its `channels` values at `data[p * channels..]`, signed (the
    /// channel-last input of a 1x1 convolution, read in place; K is `channels`).
    PixelMajor { data: &'a [i8], channels: usize },
}

impl<'a> Rows<'a> {
    /// Row `k`'s first `columns` values and whether they are signed (not [`Rows::PixelMajor`]).
    fn row(&self, k: usize, columns: usize) -> (&'a [u8], bool) {
        match *self {
            Rows::Signed { data, stride } => (as_bytes(&data[k * stride..][..columns]), true),
            Rows::Unsigned { data, starts } => (&data[starts[k]..][..columns], false),
            Rows::PixelMajor { .. } => unreachable!("pixel-major rows are packed by pixel"),
        }
    }

    /// The same rows from pixel `p` on: a share of the product's columns.
    pub fn from_pixel(self, p: usize) -> Self {
        match self {
            Rows::Signed { data, stride } => Rows::Signed {
                data: &data[p..],
                stride,
            },
            Rows::Unsigned { data, starts } => Rows::Unsigned {
                data: &data[p..],
                starts,
            },
            Rows::PixelMajor { data, channels } => Rows::PixelMajor {
                data: &data[p * channels..],
                channels,
            },
        }
    }
}

/// Signed bytes read as unsigned ones, in place.
fn as_bytes(values: &[i8]) -> &[u8] {
    // SAFETY: i8 and u8 have the same size and alignment and every bit pattern is valid for
    // both.
    unsafe { std::slice::from_raw_parts(values.as_ptr().cast(), values.len()) }
}

/// Where the product's int8 values go: channel `o`'s value at pixel `p` is element
/// `o * channel_stride + p * pixel_stride`, so one kernel writes either layout. Held as a
/// pointer, so that the threads of one product can each write their own pixels of it
/// ([`Output::share`]).
#[derive(Debug)]
pub struct Output<'a> {
    data: *mut i8,
    len: usize,
    channel_stride: usize,
    pixel_stride: usize,
    values: std::marker::PhantomData<&'a mut [i8]>,
}

// SAFETY: an `Output` is a mutable borrow of i8 values (or, from `share`, of the pixels one
// thread alone writes), which may move to and be used from another thread.
unsafe impl Send for Output<'_> {}
// SAFETY: as above; every write goes through `&mut self`.
unsafe impl Sync for Output<'_> {}

impl<'a> Output<'a> {
    fn new(data: &'a mut [i8], channel_stride: usize, pixel_stride: usize) -> Self {
        Self {
            data: data.as_mut_ptr(),
            len: data.len(),
            channel_stride,
            pixel_stride,
            values: std::marker::PhantomData,
        }
    }

    /// `[O][columns]`.
    pub fn channel_first(data: &'a mut [i8], columns: usize) -> Self {
        Self::new(data, columns, 1)
    }

    /// `[columns][channels]`.
    pub fn channel_last(data: &'a mut [i8], channels: usize) -> Self {
        Self::new(data, 1, channels)
    }

    /// The same output from pixel `p` on.
    ///
    /// # Safety
    /// While shares live, each is written only at pixels no other share writes, and `self` is
    /// not written.
    pub unsafe fn share(&self, p: usize) -> Output<'a> {
        let offset = (p * self.pixel_stride).min(self.len);
        Output {
            // SAFETY: `offset` is within the values (or one past them).
            data: unsafe { self.data.add(offset) },
            len: self.len - offset,
            ..*self
        }
    }

    /// Whether every `(o, p)` with `o < channels`, `p < columns` lies in the values.
    fn holds(&self, channels: usize, columns: usize) -> bool {
        channels == 0
            || columns == 0
            || (channels - 1) * self.channel_stride + (columns - 1) * self.pixel_stride < self.len
    }

    /// `values` as channel `o`'s pixels from `p` on.
    ///
    /// # Panics
    /// Where they are not all within the values.
    fn store(&mut self, o: usize, p: usize, values: &[i8]) {
        if self.pixel_stride == 1 {
            let start = o * self.channel_stride + p;
            assert!(
                start + values.len() <= self.len,
                "hfloc QConv output: {start} + {} past {}",
                values.len(),
                self.len
            );
            // SAFETY: within the values (asserted), and no other share writes these pixels.
            let dst = unsafe { std::slice::from_raw_parts_mut(self.data.add(start), values.len()) };
            dst.copy_from_slice(values);
            return;
        }
        let base = o * self.channel_stride + p * self.pixel_stride;
        for (i, &v) in values.iter().enumerate() {
            let index = base + i * self.pixel_stride;
            assert!(
                index < self.len,
                "hfloc QConv output: {index} past {}",
                self.len
            );
            // SAFETY: within the values (asserted), and no other share writes this pixel.
            unsafe { self.data.add(index).write(v) };
        }
    }
}

/// The weights as the kernels read them: `[O][K rounded up to 4]` (zero past K), so each
/// channel's four K values at a time are one 32-bit word.
#[derive(Debug, Clone, Copy)]
pub struct PackedWeights<'a> {
    pub out_channels: usize,
    pub k: usize,
    pub bytes: &'a [i8],
}

impl PackedWeights<'_> {
    /// Packs row-major `[O][K]` weights into the bytes of a [`PackedWeights`].
    pub fn pack(weights: &[i8], out_channels: usize, k: usize) -> Vec<i8> {
        let stride = k.div_ceil(4) * 4;
        let mut bytes = vec![0i8; out_channels * stride];
        for o in 0..out_channels {
            bytes[o * stride..][..k].copy_from_slice(&weights[o * k..][..k]);
        }
        bytes
    }

    pub fn quads(&self) -> usize {
        self.k.div_ceil(4)
    }

    /// Each channel's sum of weights, for the zero-point correction.
    pub fn sums(&self) -> Vec<i32> {
        let stride = self.quads() * 4;
        (0..self.out_channels)
            .map(|o| {
                self.bytes[o * stride..][..stride]
                    .iter()
                    .map(|&w| w as i32)
                    .sum()
            })
            .collect()
    }
}

/// Each output channel's [`Requant`], as two slices (the operator's constant inputs), the
/// output zero point and the layer's [`Rounding`].
#[derive(Debug, Clone, Copy)]
pub struct Scales<'a> {
    pub multipliers: &'a [f32],
    pub offsets: &'a [i32],
    pub output_zero: i32,
    pub rounding: Rounding,
}

impl Scales<'_> {
    fn channel(&self, o: usize) -> Requant {
        Requant {
            multiplier: self.multipliers[o],
            offset: self.offsets[o],
        }
    }
}

/// Which implementation runs the product.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QKernel {
    /// Scalar code over the same packed layout, every architecture: the reference, and the
    /// fallback on CPUs without an 8-bit dot product.
    Portable,
    /// AVX-512 VNNI (`vpdpbusd`), 8 channels x 32 pixels per step (x86_64, detected at run
    /// time).
    #[cfg(target_arch = "x86_64")]
    Avx512Vnni,
    /// AVX2 without an 8-bit dot product: bytes widened to 16 bits and multiplied in pairs
    /// (`vpmaddwd`, exact where `vpmaddubsw` would saturate), 3 channels x 16 pixels per step
    /// (x86_64, detected at run time).
    #[cfg(target_arch = "x86_64")]
    Avx2,
    /// `sdot` (FEAT_DotProd: Cortex-A55, A76 and later) on signed bytes, 4 channels x 16
    /// pixels per step (aarch64, detected at run time).
    #[cfg(target_arch = "aarch64")]
    Sdot,
}

impl QKernel {
    /// The fastest kernel this CPU runs.
    pub fn best() -> Self {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vl")
            && std::arch::is_x86_feature_detected!("avx512vnni")
        {
            return Self::Avx512Vnni;
        }
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            return Self::Avx2;
        }
        #[cfg(target_arch = "aarch64")]
        if std::arch::is_aarch64_feature_detected!("dotprod") {
            return Self::Sdot;
        }
        Self::Portable
    }

    /// Every kernel this CPU runs, portable first (the tests and the bench run each).
    pub fn available() -> Vec<Self> {
        #[allow(unused_mut)] // no vector kernel outside x86_64 and aarch64
        let mut kernels = vec![Self::Portable];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                kernels.push(Self::Avx2);
            }
            if Self::best() == Self::Avx512Vnni {
                kernels.push(Self::Avx512Vnni);
            }
        }
        #[cfg(target_arch = "aarch64")]
        if Self::best() == Self::Sdot {
            kernels.push(Self::Sdot);
        }
        kernels
    }

    /// Whether this CPU has a vector integer product this module uses: the quantised
    /// convolutions are only rewritten where it does (the portable product is the tests'
    /// reference, not a fast path).
    pub fn has_vector_product() -> bool {
        Self::best() != Self::Portable
    }

    /// `self` where this CPU has its instructions, else the portable kernel.
    fn checked(self) -> Self {
        match self {
            #[cfg(target_arch = "x86_64")]
            Self::Avx512Vnni if Self::best() != Self::Avx512Vnni => Self::Portable,
            #[cfg(target_arch = "x86_64")]
            Self::Avx2 if !std::arch::is_x86_feature_detected!("avx2") => Self::Portable,
            #[cfg(target_arch = "aarch64")]
            Self::Sdot if Self::best() != Self::Sdot => Self::Portable,
            kernel => kernel,
        }
    }

    /// Each output channel's [`Requant::offset`] for this kernel: `bias - zero * sum(w)`, with
    /// the input zero point `a_zero` as the kernel reads the activations (`a_zero + 128` where
    /// it reads them offset to unsigned).
    pub fn offsets(self, bias: &[i32], weights: PackedWeights<'_>, a_zero: i32) -> Vec<i32> {
        let zero = if self.checked().packs_signed() {
            a_zero
        } else {
            a_zero + 128
        };
        weights
            .sums()
            .iter()
            .zip(bias)
            .map(|(sum, b)| b.wrapping_sub(zero.wrapping_mul(*sum)))
            .collect()
    }

    /// Whether the kernel multiplies signed activations (`sdot`) rather than the unsigned
    /// `a + 128` (`vpdpbusd`, and the others on the same packed bytes).
    fn packs_signed(self) -> bool {
        #[cfg(target_arch = "aarch64")]
        if self == Self::Sdot {
            return true;
        }
        false
    }

    /// Channel `o`'s value at pixel `p < columns` into `out`; `packed` is scratch of at least
    /// [`packed_len`] bytes.
    ///
    /// # Panics
    /// If a slice is shorter than the shapes need (a caller's bug).
    pub fn run(
        self,
        weights: PackedWeights<'_>,
        scales: Scales<'_>,
        rows: Rows<'_>,
        columns: usize,
        packed: &mut [u8],
        out: &mut Output<'_>,
    ) {
        let (o_count, quads) = (weights.out_channels, weights.quads());
        assert!(
            scales.multipliers.len() == o_count
                && scales.offsets.len() == o_count
                && weights.bytes.len() >= o_count * quads * 4
                && out.holds(o_count, columns)
                && packed.len() >= packed_len(weights.k),
            "hfloc QConv kernel: {o_count} channels, {columns} columns, {} scales, {} out, {} packed",
            scales.multipliers.len(),
            out.len,
            packed.len()
        );
        let kernel = self.checked();
        for p0 in (0..columns).step_by(BLOCK_PIXELS) {
            let n = BLOCK_PIXELS.min(columns - p0);
            let groups = n.div_ceil(GROUP).next_multiple_of(2);
            let block = &mut packed[..groups * quads * QUAD_BYTES];
            pack(
                &rows,
                weights.k,
                p0,
                n,
                groups,
                block,
                kernel.packs_signed(),
            );
            match kernel {
                QKernel::Portable => portable_block(weights, scales, block, groups, p0, n, out),
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `checked` returned this kernel only where the CPU has AVX-512 F, BW,
                // VL and VNNI; the slices are long enough (asserted above and by `pack`).
                QKernel::Avx512Vnni => unsafe {
                    vnni::block(weights, scales, block, groups, p0, n, out)
                },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: `checked` returned this kernel only where the CPU has AVX2; the slices
                // are long enough (asserted above and by `pack`).
                QKernel::Avx2 => unsafe { avx2::block(weights, scales, block, groups, p0, n, out) },
                #[cfg(target_arch = "aarch64")]
                // SAFETY: `checked` returned this kernel only where the CPU has FEAT_DotProd;
                // the slices are long enough (asserted above and by `pack`).
                QKernel::Sdot => unsafe { sdot::block(weights, scales, block, groups, p0, n, out) },
            }
        }
    }
}

/// The output channels in tiles of at most `rows`, as `(first channel, count)`: the vector
/// kernels' steps.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
fn channel_tiles(o_count: usize, rows: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..o_count)
        .step_by(rows)
        .map(move |o0| (o0, rows.min(o_count - o0)))
}

/// Scratch bytes [`QKernel::run`] packs a block into, for `k` rows.
pub fn packed_len(k: usize) -> usize {
    k.div_ceil(4) * BLOCK_PIXELS.div_ceil(GROUP).next_multiple_of(2) * QUAD_BYTES
}

/// Packs columns `p0..p0 + n` of the rows into `groups` 16-pixel groups, each `quads` quads
/// of 64 bytes (`[pixel][4 K values]`), signed where `signed` is set, else offset to unsigned.
fn pack(
    rows: &Rows<'_>,
    k: usize,
    p0: usize,
    n: usize,
    groups: usize,
    block: &mut [u8],
    signed: bool,
) {
    if let Rows::PixelMajor { data, channels } = *rows {
        return pack_pixel_major(&data[p0 * channels..], channels, k, n, block, signed);
    }
    // Rows past K meet zero weights and pixels past `n` are never stored, so what the block
    // holds there from an earlier block does not matter.
    static ZEROS: [u8; BLOCK_PIXELS] = [0; BLOCK_PIXELS];
    let flip = |row_signed: bool| if row_signed == signed { 0 } else { 0x80 };
    let quads = k.div_ceil(4);
    for q in 0..quads {
        let mut quad: [(&[u8], u8); 4] = [(&ZEROS[..n], 0); 4];
        for (j, row) in quad.iter_mut().enumerate() {
            if 4 * q + j < k {
                let (data, row_signed) = rows.row(4 * q + j, p0 + n);
                *row = (&data[p0..], flip(row_signed));
            }
        }
        for g in 0..groups {
            let dst = &mut block[(g * quads + q) * QUAD_BYTES..][..QUAD_BYTES];
            let first = g * GROUP;
            if first >= n {
                continue;
            }
            let count = GROUP.min(n - first);
            if count == GROUP && quad.iter().all(|(r, _)| r.len() >= first + GROUP) {
                let src = quad.map(|(r, flip)| (&r[first..first + GROUP], flip));
                #[cfg(target_arch = "x86_64")]
                transpose_quad_sse2(src, dst);
                #[cfg(target_arch = "aarch64")]
                transpose_quad_neon(src, dst);
                #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
                continue;
            }
            for (j, (row, flip)) in quad.iter().enumerate() {
                for (i, &v) in row.iter().skip(first).take(count).enumerate() {
                    dst[i * 4 + j] = v ^ flip;
                }
            }
        }
    }
}

/// [`pack`] for channel-last activations: each pixel's K values are already consecutive, so
/// each quad is one 32-bit word copied into its group (`data` starts at the block's first
/// pixel).
fn pack_pixel_major(
    data: &[i8],
    channels: usize,
    k: usize,
    n: usize,
    block: &mut [u8],
    signed: bool,
) {
    let flip = if signed { 0 } else { 0x8080_8080u32 };
    let quads = k.div_ceil(4);
    let whole = k / 4;
    for (i, pixel) in data.chunks(channels).take(n).enumerate() {
        let pixel = as_bytes(&pixel[..k]);
        let group = &mut block[(i / GROUP) * quads * QUAD_BYTES + (i % GROUP) * 4..];
        for (q, word) in pixel.chunks_exact(4).enumerate() {
            let word = u32::from_ne_bytes([word[0], word[1], word[2], word[3]]) ^ flip;
            group[q * QUAD_BYTES..][..4].copy_from_slice(&word.to_ne_bytes());
        }
        if whole < quads {
            // The last quad's values past K meet zero weights.
            let mut word = [0u8; 4];
            word[..k - 4 * whole].copy_from_slice(&pixel[4 * whole..]);
            let word = u32::from_ne_bytes(word) ^ flip;
            group[whole * QUAD_BYTES..][..4].copy_from_slice(&word.to_ne_bytes());
        }
    }
}

/// Interleaves four 16-byte rows into `[pixel][row]` order, each row XORed with its byte (the
/// offset between signed and unsigned, or 0): two rounds of byte and word unpacking, SSE2,
/// which every x86_64 has.
#[cfg(target_arch = "x86_64")]
fn transpose_quad_sse2(src: [(&[u8], u8); 4], dst: &mut [u8]) {
    use std::arch::x86_64::*;
    debug_assert!(src.iter().all(|(r, _)| r.len() == GROUP) && dst.len() == QUAD_BYTES);
    // SAFETY: SSE2 is part of x86_64; each load reads 16 bytes of a 16-byte slice and each store
    // writes 16 of `dst`'s 64 bytes.
    unsafe {
        let load = |(r, flip): (&[u8], u8)| {
            _mm_xor_si128(
                _mm_loadu_si128(r.as_ptr().cast()),
                _mm_set1_epi8(flip as i8),
            )
        };
        let (r0, r1, r2, r3) = (load(src[0]), load(src[1]), load(src[2]), load(src[3]));
        let (lo01, hi01) = (_mm_unpacklo_epi8(r0, r1), _mm_unpackhi_epi8(r0, r1));
        let (lo23, hi23) = (_mm_unpacklo_epi8(r2, r3), _mm_unpackhi_epi8(r2, r3));
        let out = [
            _mm_unpacklo_epi16(lo01, lo23),
            _mm_unpackhi_epi16(lo01, lo23),
            _mm_unpacklo_epi16(hi01, hi23),
            _mm_unpackhi_epi16(hi01, hi23),
        ];
        for (i, v) in out.iter().enumerate() {
            _mm_storeu_si128(dst[i * 16..].as_mut_ptr().cast(), *v);
        }
    }
}

/// [`transpose_quad_sse2`] on NEON, which every aarch64 has: one interleaving store (`st4`).
#[cfg(target_arch = "aarch64")]
fn transpose_quad_neon(src: [(&[u8], u8); 4], dst: &mut [u8]) {
    use std::arch::aarch64::*;
    debug_assert!(src.iter().all(|(r, _)| r.len() == GROUP) && dst.len() == QUAD_BYTES);
    // SAFETY: NEON is part of aarch64; each load reads 16 bytes of a 16-byte slice and the
    // store writes `dst`'s 64 bytes.
    unsafe {
        let load = |(r, flip): (&[u8], u8)| veorq_u8(vld1q_u8(r.as_ptr()), vdupq_n_u8(flip));
        let rows = uint8x16x4_t(load(src[0]), load(src[1]), load(src[2]), load(src[3]));
        vst4q_u8(dst.as_mut_ptr(), rows);
    }
}

/// The portable product of one packed block.
fn portable_block(
    weights: PackedWeights<'_>,
    scales: Scales<'_>,
    block: &[u8],
    groups: usize,
    p0: usize,
    n: usize,
    out: &mut Output<'_>,
) {
    let quads = weights.quads();
    for o in 0..weights.out_channels {
        let w = &weights.bytes[o * quads * 4..][..quads * 4];
        for g in 0..groups {
            let mut sums = [0i32; GROUP];
            for q in 0..quads {
                let packed = &block[(g * quads + q) * QUAD_BYTES..][..QUAD_BYTES];
                for (i, sum) in sums.iter_mut().enumerate() {
                    for j in 0..4 {
                        *sum = sum.wrapping_add(packed[i * 4 + j] as i32 * w[q * 4 + j] as i32);
                    }
                }
            }
            let first = g * GROUP;
            if first >= n {
                continue;
            }
            let values = sums
                .map(|sum| requant(sum, scales.channel(o), scales.output_zero, scales.rounding));
            out.store(o, p0 + first, &values[..GROUP.min(n - first)]);
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod vnni {
    use std::arch::x86_64::*;

    use super::{GROUP, Output, PackedWeights, QUAD_BYTES, REQUANT_BOUND, Scales};

    /// Output channels per step.
    const ROWS: usize = 8;

    /// The VNNI product of one packed block: for each 8 output channels, each pair of 16-pixel
    /// groups accumulates in 16 registers over all of K, then is requantised and stored.
    ///
    /// # Safety
    /// The CPU has AVX-512 F, BW, VL and VNNI; `block` holds `groups` (even) packed groups of
    /// `weights.quads()` quads; `out` holds every channel's pixels `p0..p0 + n`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    pub(super) unsafe fn block(
        weights: PackedWeights<'_>,
        scales: Scales<'_>,
        block: &[u8],
        groups: usize,
        p0: usize,
        n: usize,
        out: &mut Output<'_>,
    ) {
        let quads = weights.quads();
        let o_count = weights.out_channels;
        assert!(
            block.len() >= groups * quads * QUAD_BYTES
                && weights.bytes.len() >= o_count * quads * 4
                && groups.is_multiple_of(2)
        );
        for (o0, rows) in super::channel_tiles(o_count, ROWS) {
            // SAFETY (all calls): the bounds asserted above; the CPU features of this function.
            unsafe {
                match rows {
                    8 => tile::<8>(weights, scales, block, groups, o0, p0, n, out),
                    7 => tile::<7>(weights, scales, block, groups, o0, p0, n, out),
                    6 => tile::<6>(weights, scales, block, groups, o0, p0, n, out),
                    5 => tile::<5>(weights, scales, block, groups, o0, p0, n, out),
                    4 => tile::<4>(weights, scales, block, groups, o0, p0, n, out),
                    3 => tile::<3>(weights, scales, block, groups, o0, p0, n, out),
                    2 => tile::<2>(weights, scales, block, groups, o0, p0, n, out),
                    _ => tile::<1>(weights, scales, block, groups, o0, p0, n, out),
                }
            }
        }
    }

    /// Channels `o0..o0 + R` of one block.
    ///
    /// # Safety
    /// As [`block`], and `o0 + R <= O`.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,avx512vnni")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize>(
        weights: PackedWeights<'_>,
        scales: Scales<'_>,
        block: &[u8],
        groups: usize,
        o0: usize,
        p0: usize,
        n: usize,
        out: &mut Output<'_>,
    ) {
        let quads = weights.quads();
        let w = weights.bytes[o0 * quads * 4..].as_ptr().cast::<u8>();
        let zero = _mm512_set1_epi32(scales.output_zero);
        let (lo, hi) = (
            _mm512_set1_pd(-REQUANT_BOUND),
            _mm512_set1_pd(REQUANT_BOUND),
        );
        let (lo_ps, hi_ps) = (
            _mm512_set1_ps(-REQUANT_BOUND as f32),
            _mm512_set1_ps(REQUANT_BOUND as f32),
        );
        let mut g = 0;
        while g < groups {
            let mut acc = [[_mm512_setzero_si512(); 2]; R];
            // Raw pointers stepped with `wrapping_add`: the bounds were asserted by `block`, and
            // checked arithmetic in this loop (the dev profile keeps debug checks on) would cost
            // more than the products.
            let mut a = block[g * quads * QUAD_BYTES..].as_ptr();
            let mut b = block[(g + 1) * quads * QUAD_BYTES..].as_ptr();
            let mut wq = w;
            for _ in 0..quads {
                // SAFETY: quad `q` of groups `g` and `g + 1` lies in `block`; word `q` of
                // channels `o0..o0 + R` lies in the weights (bounds asserted by `block`).
                unsafe {
                    let va = _mm512_loadu_si512(a.cast());
                    let vb = _mm512_loadu_si512(b.cast());
                    for (r, acc) in acc.iter_mut().enumerate() {
                        let wv =
                            _mm512_broadcastd_epi32(_mm_loadu_si32(wq.wrapping_add(r * quads * 4)));
                        acc[0] = _mm512_dpbusd_epi32(acc[0], va, wv);
                        acc[1] = _mm512_dpbusd_epi32(acc[1], vb, wv);
                    }
                }
                a = a.wrapping_add(QUAD_BYTES);
                b = b.wrapping_add(QUAD_BYTES);
                wq = wq.wrapping_add(4);
            }
            for (r, acc) in acc.iter().enumerate() {
                let o = o0 + r;
                let mult_ps = _mm512_set1_ps(scales.multipliers[o]);
                let mult = _mm512_set1_pd(scales.multipliers[o] as f64);
                let offset = _mm512_set1_epi32(scales.offsets[o]);
                for (half, sum) in acc.iter().enumerate() {
                    let first = (g + half) * GROUP;
                    if first >= n {
                        continue;
                    }
                    let count = GROUP.min(n - first);
                    // The product, clamped and rounded to nearest even (the default MXCSR
                    // mode) by the conversion, then saturated to i8.
                    let sum = _mm512_add_epi32(*sum, offset);
                    let scaled = match scales.rounding {
                        super::Rounding::F32Product => {
                            let product = _mm512_mul_ps(_mm512_cvtepi32_ps(sum), mult_ps);
                            let product = _mm512_roundscale_ps::<
                                { _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC },
                            >(product);
                            _mm512_cvtps_epi32(_mm512_min_ps(_mm512_max_ps(product, lo_ps), hi_ps))
                        }
                        super::Rounding::ExactProduct => {
                            // In two halves of f64.
                            let half = |half: __m256i| {
                                let product = _mm512_mul_pd(_mm512_cvtepi32_pd(half), mult);
                                _mm512_cvtpd_epi32(_mm512_min_pd(_mm512_max_pd(product, lo), hi))
                            };
                            let low = half(_mm512_castsi512_si256(sum));
                            let high = half(_mm512_extracti64x4_epi64::<1>(sum));
                            _mm512_inserti64x4::<1>(_mm512_castsi256_si512(low), high)
                        }
                    };
                    let rounded = _mm512_add_epi32(scaled, zero);
                    let bytes = _mm512_cvtsepi32_epi8(rounded);
                    // SAFETY: [i8; 16] and __m128i have the same size, every bit pattern valid.
                    let values = unsafe { std::mem::transmute::<__m128i, [i8; GROUP]>(bytes) };
                    out.store(o, p0 + first, &values[..count]);
                }
            }
            g += 2;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::{GROUP, Output, PackedWeights, QUAD_BYTES, REQUANT_BOUND, Scales};

    /// Output channels per step: 3 x 4 accumulators, one activation and 3 weight registers
    /// fill the 16 AVX2 registers.
    const ROWS: usize = 3;

    /// The AVX2 product of one packed block, a 16-pixel group and 3 channels at a time.
    ///
    /// # Safety
    /// The CPU has AVX2; `block` holds `groups` packed groups of `weights.quads()` quads; `out`
    /// holds every channel's pixels `p0..p0 + n`.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn block(
        weights: PackedWeights<'_>,
        scales: Scales<'_>,
        block: &[u8],
        groups: usize,
        p0: usize,
        n: usize,
        out: &mut Output<'_>,
    ) {
        let quads = weights.quads();
        let o_count = weights.out_channels;
        assert!(
            block.len() >= groups * quads * QUAD_BYTES
                && weights.bytes.len() >= o_count * quads * 4
        );
        for (o0, rows) in super::channel_tiles(o_count, ROWS) {
            // SAFETY (all calls): the bounds asserted above; the CPU feature of this function.
            unsafe {
                match rows {
                    3 => tile::<3>(weights, scales, block, groups, o0, p0, n, out),
                    2 => tile::<2>(weights, scales, block, groups, o0, p0, n, out),
                    _ => tile::<1>(weights, scales, block, groups, o0, p0, n, out),
                }
            }
        }
    }

    /// Channels `o0..o0 + R` of one block. A packed quad's 16 bytes for 4 pixels widen to
    /// `[pixel][4 x i16]`; `vpmaddwd` against the channel's 4 weights (widened the same way)
    /// leaves two partial sums per pixel, added pairwise once K is done.
    ///
    /// # Safety
    /// As [`block`], and `o0 + R <= O`.
    #[target_feature(enable = "avx2")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize>(
        weights: PackedWeights<'_>,
        scales: Scales<'_>,
        block: &[u8],
        groups: usize,
        o0: usize,
        p0: usize,
        n: usize,
        out: &mut Output<'_>,
    ) {
        let quads = weights.quads();
        let w = weights.bytes[o0 * quads * 4..].as_ptr();
        for g in 0..groups {
            let first = g * GROUP;
            if first >= n {
                break;
            }
            let mut acc = [[_mm256_setzero_si256(); 4]; R];
            // Raw pointers stepped with `wrapping_add`, as in the VNNI kernel.
            let mut a = block[g * quads * QUAD_BYTES..].as_ptr();
            let mut wq = w;
            for _ in 0..quads {
                // SAFETY: quad `q` of group `g` lies in `block`; word `q` of channels
                // `o0..o0 + R` lies in the weights (bounds asserted by `block`).
                unsafe {
                    let wv: [__m256i; R] = std::array::from_fn(|r| {
                        let word = wq
                            .wrapping_add(r * quads * 4)
                            .cast::<i32>()
                            .read_unaligned();
                        _mm256_cvtepi8_epi16(_mm_set1_epi32(word))
                    });
                    for c in 0..4 {
                        let va =
                            _mm256_cvtepu8_epi16(_mm_loadu_si128(a.wrapping_add(c * 16).cast()));
                        for (acc, wv) in acc.iter_mut().zip(&wv) {
                            acc[c] = _mm256_add_epi32(acc[c], _mm256_madd_epi16(va, *wv));
                        }
                    }
                }
                a = a.wrapping_add(QUAD_BYTES);
                wq = wq.wrapping_add(4);
            }
            let count = GROUP.min(n - first);
            for (r, acc) in acc.iter().enumerate() {
                let o = o0 + r;
                // Pixel sums in order: `hadd` leaves pixels [0 1 4 5 | 2 3 6 7] of two
                // registers, the 64-bit permute puts them back.
                let ordered = |x: __m256i, y: __m256i| {
                    _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_hadd_epi32(x, y))
                };
                let sums = [ordered(acc[0], acc[1]), ordered(acc[2], acc[3])];
                let [low, high] = sums.map(|sum| requantise(sum, scales, o));
                // Saturating packs to i16 then i8 (the values are within ±640, so the first
                // pack is exact); the 64-bit permute undoes the pack's lane interleaving.
                let words =
                    _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_packs_epi32(low, high));
                let bytes = _mm_packs_epi16(
                    _mm256_castsi256_si128(words),
                    _mm256_extracti128_si256::<1>(words),
                );
                // SAFETY: [i8; 16] and __m128i have the same size, every bit pattern valid.
                let values = unsafe { std::mem::transmute::<__m128i, [i8; GROUP]>(bytes) };
                out.store(o, p0 + first, &values[..count]);
            }
        }
    }

    /// Eight sums of channel `o` requantised as `super::requant` does, before saturation to
    /// int8.
    #[target_feature(enable = "avx2")]
    fn requantise(sum: __m256i, scales: Scales<'_>, o: usize) -> __m256i {
        let sum = _mm256_add_epi32(sum, _mm256_set1_epi32(scales.offsets[o]));
        let scaled = match scales.rounding {
            super::Rounding::F32Product => {
                let product = _mm256_mul_ps(
                    _mm256_cvtepi32_ps(sum),
                    _mm256_set1_ps(scales.multipliers[o]),
                );
                let product =
                    _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(product);
                let bound = REQUANT_BOUND as f32;
                _mm256_cvtps_epi32(_mm256_min_ps(
                    _mm256_max_ps(product, _mm256_set1_ps(-bound)),
                    _mm256_set1_ps(bound),
                ))
            }
            super::Rounding::ExactProduct => {
                // In two halves of f64, rounded to nearest even (the default MXCSR mode) by
                // the conversion.
                let mult = _mm256_set1_pd(scales.multipliers[o] as f64);
                let half = |half: __m128i| {
                    let product = _mm256_mul_pd(_mm256_cvtepi32_pd(half), mult);
                    _mm256_cvtpd_epi32(_mm256_min_pd(
                        _mm256_max_pd(product, _mm256_set1_pd(-REQUANT_BOUND)),
                        _mm256_set1_pd(REQUANT_BOUND),
                    ))
                };
                let low = half(_mm256_castsi256_si128(sum));
                let high = half(_mm256_extracti128_si256::<1>(sum));
                _mm256_inserti128_si256::<1>(_mm256_castsi128_si256(low), high)
            }
        };
        _mm256_add_epi32(scaled, _mm256_set1_epi32(scales.output_zero))
    }
}

#[cfg(target_arch = "aarch64")]
mod sdot {
    use std::arch::aarch64::*;

    use hfloc_core::sdot::sdot_lane;

    use super::{GROUP, Output, PackedWeights, QUAD_BYTES, REQUANT_BOUND, Rounding, Scales};

    /// Output channels per step: 4 x 4 accumulators of 4 pixels, 4 activation and 4 weight
    /// registers, 24 of the 32.
    const ROWS: usize = 4;

    /// The `sdot` product of one packed block, a 16-pixel group and 4 channels at a time.
    ///
    /// # Safety
    /// The CPU has FEAT_DotProd; `block` holds `groups` groups of `weights.quads()` quads,
    /// packed signed; `out` holds every channel's pixels `p0..p0 + n`.
    #[target_feature(enable = "neon,dotprod")]
    pub(super) unsafe fn block(
        weights: PackedWeights<'_>,
        scales: Scales<'_>,
        block: &[u8],
        groups: usize,
        p0: usize,
        n: usize,
        out: &mut Output<'_>,
    ) {
        let quads = weights.quads();
        let o_count = weights.out_channels;
        assert!(
            block.len() >= groups * quads * QUAD_BYTES
                && weights.bytes.len() >= o_count * quads * 4
        );
        for (o0, rows) in super::channel_tiles(o_count, ROWS) {
            // SAFETY (all calls): the bounds asserted above; the CPU feature of this function.
            unsafe {
                match rows {
                    4 => tile::<4>(weights, scales, block, groups, o0, p0, n, out),
                    3 => tile::<3>(weights, scales, block, groups, o0, p0, n, out),
                    2 => tile::<2>(weights, scales, block, groups, o0, p0, n, out),
                    _ => tile::<1>(weights, scales, block, groups, o0, p0, n, out),
                }
            }
        }
    }

    /// Channels `o0..o0 + R` of one block. One weight register holds four quads of one
    /// channel, so `sdot` by element (`w.4b[j]`) multiplies four pixels' quad `j` by it; a
    /// packed quad's 64 bytes are four such pixel registers, packed signed (the offsets fold
    /// the signed zero point, `super::QKernel::offsets`).
    ///
    /// # Safety
    /// As [`block`], and `o0 + R <= O`.
    #[target_feature(enable = "neon,dotprod")]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const R: usize>(
        weights: PackedWeights<'_>,
        scales: Scales<'_>,
        block: &[u8],
        groups: usize,
        o0: usize,
        p0: usize,
        n: usize,
        out: &mut Output<'_>,
    ) {
        let quads = weights.quads();
        let stride = quads * 4;
        let w: [*const i8; R] =
            std::array::from_fn(|r| weights.bytes[(o0 + r) * stride..][..stride].as_ptr());
        for g in 0..groups {
            let first = g * GROUP;
            if first >= n {
                break;
            }
            let mut acc = [[vdupq_n_s32(0); 4]; R];
            // Raw pointers stepped with `wrapping_add`, as in the x86 kernels.
            let mut a = block[g * quads * QUAD_BYTES..].as_ptr().cast::<i8>();
            let mut q = 0;
            while q + 4 <= quads {
                // SAFETY: quads `q..q + 4` of group `g` lie in `block`; bytes `4q..4q + 16` of
                // each channel's row lie in the weights (bounds asserted by `block`).
                unsafe {
                    let wv: [int8x16_t; R] =
                        std::array::from_fn(|r| vld1q_s8(w[r].wrapping_add(4 * q)));
                    quad::<0, R>(&mut acc, a, &wv);
                    quad::<1, R>(&mut acc, a.wrapping_add(QUAD_BYTES), &wv);
                    quad::<2, R>(&mut acc, a.wrapping_add(2 * QUAD_BYTES), &wv);
                    quad::<3, R>(&mut acc, a.wrapping_add(3 * QUAD_BYTES), &wv);
                }
                a = a.wrapping_add(4 * QUAD_BYTES);
                q += 4;
            }
            while q < quads {
                // SAFETY: quad `q` of group `g` lies in `block`, word `q` of each channel's
                // row in the weights.
                unsafe {
                    let wv: [int8x16_t; R] = std::array::from_fn(|r| {
                        let word = w[r].wrapping_add(4 * q).cast::<i32>().read_unaligned();
                        vreinterpretq_s8_s32(vdupq_n_s32(word))
                    });
                    quad::<0, R>(&mut acc, a, &wv);
                }
                a = a.wrapping_add(QUAD_BYTES);
                q += 1;
            }
            let count = GROUP.min(n - first);
            for (r, acc) in acc.iter().enumerate() {
                let o = o0 + r;
                let [a, b, c, d] = acc.map(|sum| requantise(sum, scales, o));
                let words = [
                    vcombine_s16(vqmovn_s32(a), vqmovn_s32(b)),
                    vcombine_s16(vqmovn_s32(c), vqmovn_s32(d)),
                ];
                let bytes = vcombine_s8(vqmovn_s16(words[0]), vqmovn_s16(words[1]));
                // SAFETY: [i8; 16] and int8x16_t have the same size, every bit pattern valid.
                let values = unsafe { std::mem::transmute::<int8x16_t, [i8; GROUP]>(bytes) };
                out.store(o, p0 + first, &values[..count]);
            }
        }
    }

    /// Each channel's four pixel registers gain quad `J` of the channel's weight register
    /// times the four pixels' quads at `a` (64 bytes).
    ///
    /// # Safety
    /// `a` points at 64 readable bytes.
    #[target_feature(enable = "neon,dotprod")]
    #[inline]
    unsafe fn quad<const J: i32, const R: usize>(
        acc: &mut [[int32x4_t; 4]; R],
        a: *const i8,
        wv: &[int8x16_t; R],
    ) {
        // SAFETY: the 64 bytes the caller vouches for.
        let pixels = unsafe { vld1q_s8_x4(a) };
        let pixels = [pixels.0, pixels.1, pixels.2, pixels.3];
        for (acc, wv) in acc.iter_mut().zip(wv) {
            for (acc, pixels) in acc.iter_mut().zip(&pixels) {
                *acc = sdot_lane::<J>(*acc, *pixels, *wv);
            }
        }
    }

    /// Four sums of channel `o` requantised as `super::requant` does, before saturation to
    /// int8; `fcvtns` rounds to nearest even.
    #[target_feature(enable = "neon")]
    #[inline]
    fn requantise(sum: int32x4_t, scales: Scales<'_>, o: usize) -> int32x4_t {
        let sum = vaddq_s32(sum, vdupq_n_s32(scales.offsets[o]));
        let scaled = match scales.rounding {
            Rounding::F32Product => {
                let bound = REQUANT_BOUND as f32;
                let product = vmulq_f32(vcvtq_f32_s32(sum), vdupq_n_f32(scales.multipliers[o]));
                let product =
                    vminq_f32(vmaxq_f32(product, vdupq_n_f32(-bound)), vdupq_n_f32(bound));
                vcvtnq_s32_f32(product)
            }
            Rounding::ExactProduct => {
                // In two halves of f64.
                let mult = vdupq_n_f64(scales.multipliers[o] as f64);
                let half = |half: int32x2_t| {
                    let product = vmulq_f64(vcvtq_f64_s64(vmovl_s32(half)), mult);
                    let product = vminq_f64(
                        vmaxq_f64(product, vdupq_n_f64(-REQUANT_BOUND)),
                        vdupq_n_f64(REQUANT_BOUND),
                    );
                    vmovn_s64(vcvtnq_s64_f64(product))
                };
                vcombine_s32(half(vget_low_s32(sum)), half(vget_high_s32(sum)))
            }
        };
        vaddq_s32(scaled, vdupq_n_s32(scales.output_zero))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_linalg::Scaler;
    use tract_linalg::mmm::RoundingPolicy;

    fn bytes(seed: u64, n: usize) -> Vec<i8> {
        let mut state = seed;
        (0..n)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                (state >> 56) as i8
            })
            .collect()
    }

    /// The definition, from the signed activations and the unpacked weights, requantised by
    /// tract's own integer scaler.
    #[allow(clippy::too_many_arguments)]
    fn direct(
        a: &[i8],
        a_zero: i32,
        w: &[i8],
        bias: &[i32],
        mult: &[f32],
        output_zero: i32,
        rounding: Rounding,
        k: usize,
        columns: usize,
    ) -> Vec<i8> {
        let o_count = bias.len();
        let mut out = vec![0i8; o_count * columns];
        for o in 0..o_count {
            for p in 0..columns {
                let sum: i32 = (0..k)
                    .map(|kk| w[o * k + kk] as i32 * (a[kk * columns + p] as i32 - a_zero))
                    .sum::<i32>()
                    + bias[o];
                let value = match rounding {
                    // tract's `Scale` operator, per channel.
                    Rounding::F32Product => {
                        (sum as f32 * mult[o]).round_ties_even() as i32 + output_zero
                    }
                    // tract's fixed-point `QScale`.
                    Rounding::ExactProduct => {
                        Scaler::new(mult[o], RoundingPolicy::Even) * sum + output_zero
                    }
                };
                out[o * columns + p] = value.clamp(-128, 127) as i8;
            }
        }
        out
    }

    #[test]
    fn every_kernel_computes_the_quantised_product_at_every_shape() {
        let kernels = QKernel::available();
        for &(o_count, k, columns) in &[
            (1, 1, 1),
            (3, 5, 17),
            (8, 16, 256),
            (9, 4, 31),
            (24, 144, 300),
            (65, 128, 1200),
            (17, 1152, 40),
            (96, 16, 513),
            (5, 24, 40),
            (7, 60, 33),
        ] {
            let a = bytes(1 + k as u64, k * columns);
            let w = bytes(2 + o_count as u64, o_count * k);
            let a_zero = -7;
            let output_zero = 5;
            let bias: Vec<i32> = (0..o_count).map(|o| o as i32 * 37 - 300).collect();
            let mult: Vec<f32> = (0..o_count).map(|o| 0.001 + o as f32 * 1.7e-4).collect();
            let bytes = PackedWeights::pack(&w, o_count, k);
            let packed_weights = PackedWeights {
                out_channels: o_count,
                k,
                bytes: &bytes,
            };
            let unsigned: Vec<u8> = a.iter().map(|&v| (v as u8) ^ 0x80).collect();
            let starts: Vec<usize> = (0..k).map(|kk| kk * columns).collect();
            let pixel_major = transposed(&a, k, columns);
            for (kernel, rounding) in kernels
                .iter()
                .copied()
                .flat_map(|k| [Rounding::F32Product, Rounding::ExactProduct].map(|r| (k, r)))
            {
                let expected = direct(
                    &a,
                    a_zero,
                    &w,
                    &bias,
                    &mult,
                    output_zero,
                    rounding,
                    k,
                    columns,
                );
                let offsets = kernel.offsets(&bias, packed_weights, a_zero);
                let scales = Scales {
                    multipliers: &mult,
                    offsets: &offsets,
                    output_zero,
                    rounding,
                };
                for rows in [
                    Rows::Signed {
                        data: &a,
                        stride: columns,
                    },
                    Rows::Unsigned {
                        data: &unsigned,
                        starts: &starts,
                    },
                    Rows::PixelMajor {
                        data: &pixel_major,
                        channels: k,
                    },
                ] {
                    for channel_last in [false, true] {
                        let mut packed = vec![0u8; packed_len(k)];
                        let mut data = vec![0i8; o_count * columns];
                        let mut out = if channel_last {
                            Output::channel_last(&mut data, o_count)
                        } else {
                            Output::channel_first(&mut data, columns)
                        };
                        kernel.run(packed_weights, scales, rows, columns, &mut packed, &mut out);
                        let out = if channel_last {
                            transposed(&data, columns, o_count)
                        } else {
                            data
                        };
                        assert_eq!(
                            out, expected,
                            "{kernel:?} {rounding:?} O {o_count} K {k} P {columns} {rows:?} \
                             channel-last output {channel_last}"
                        );
                    }
                }
            }
        }
    }

    /// `[rows][columns]` as `[columns][rows]`.
    fn transposed(values: &[i8], rows: usize, columns: usize) -> Vec<i8> {
        (0..columns * rows)
            .map(|i| values[(i % rows) * columns + i / rows])
            .collect()
    }

    /// A product's columns in two shares, each from its own first pixel ([`Rows::from_pixel`],
    /// [`Output::share`]), give the whole product's values in either layout: how a convolution
    /// splits over threads.
    #[test]
    fn a_product_split_by_pixels_gives_the_whole_products_values() {
        let (o_count, k, columns, split) = (24, 40, 700, 256);
        let a = bytes(3, k * columns);
        let w = bytes(4, o_count * k);
        let bytes = PackedWeights::pack(&w, o_count, k);
        let weights = PackedWeights {
            out_channels: o_count,
            k,
            bytes: &bytes,
        };
        let offsets: Vec<i32> = (0..o_count).map(|o| o as i32 * 11 - 5_000).collect();
        let mult: Vec<f32> = (0..o_count).map(|o| 0.002 + o as f32 * 1e-4).collect();
        let scales = Scales {
            multipliers: &mult,
            offsets: &offsets,
            output_zero: -3,
            rounding: Rounding::F32Product,
        };
        let pixel_major = transposed(&a, k, columns);
        fn output(data: &mut [i8], channel_last: bool, o_count: usize) -> Output<'_> {
            if channel_last {
                Output::channel_last(data, o_count)
            } else {
                Output::channel_first(data, data.len() / o_count)
            }
        }
        for kernel in QKernel::available() {
            for rows in [
                Rows::Signed {
                    data: &a,
                    stride: columns,
                },
                Rows::PixelMajor {
                    data: &pixel_major,
                    channels: k,
                },
            ] {
                for channel_last in [false, true] {
                    let mut packed = vec![0u8; packed_len(k)];
                    let mut whole = vec![0i8; o_count * columns];
                    let mut out = output(&mut whole, channel_last, o_count);
                    kernel.run(weights, scales, rows, columns, &mut packed, &mut out);
                    let mut shared = vec![0i8; o_count * columns];
                    let out = output(&mut shared, channel_last, o_count);
                    for (p, count) in [(0, split), (split, columns - split)] {
                        // SAFETY: the two shares' pixels are disjoint.
                        let mut share = unsafe { out.share(p) };
                        let rows = rows.from_pixel(p);
                        kernel.run(weights, scales, rows, count, &mut packed, &mut share);
                    }
                    assert_eq!(
                        shared, whole,
                        "{kernel:?} {rows:?} channel-last {channel_last}"
                    );
                }
            }
        }
    }

    #[test]
    fn requantisation_rounds_ties_to_even_and_saturates() {
        let r = Requant {
            multiplier: 0.5,
            offset: 0,
        };
        for rounding in [Rounding::F32Product, Rounding::ExactProduct] {
            assert_eq!(requant(3, r, 0, rounding), 2);
            assert_eq!(requant(5, r, 0, rounding), 2);
            assert_eq!(requant(-3, r, 0, rounding), -2);
            assert_eq!(requant(1000, r, 0, rounding), 127);
            assert_eq!(requant(-1000, r, -128, rounding), -128);
            assert_eq!(requant(i32::MAX, r, 100, rounding), 127);
        }
        // 5 x 0.1f32 is 0.500000007: the f32 product is the tie 0.5, rounded to 0; tract's
        // fixed point rounds the exact product, to 1.
        let near_tie = Requant {
            multiplier: 0.1,
            offset: 0,
        };
        assert_eq!(requant(5, near_tie, 0, Rounding::F32Product), 0);
        assert_eq!(requant(5, near_tie, 0, Rounding::ExactProduct), 1);
        assert_eq!(Scaler::new(0.1, RoundingPolicy::Even) * 5, 1);
    }
}
