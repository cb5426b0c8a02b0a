//! Full 3x3 convolutions as Winograd F(4x4, 3x3): 36 multiplies per 4x4 output tile and
//! channel pair instead of 144, so a quarter of the multiply-adds.
//!
//! The student's two 128-channel 3x3 head convolutions at stride 8 are 35 % of its
//! multiply-adds, and tract runs them as im2col products. [`winograd_convolutions`] rewrites
//! each such `Conv` as three nodes:
//!
//! 1. [`WinogradInput`]: each channel's overlapping 6x6 input tiles `d` to `Bᵀ d B`,
//!    `[C, 36, T]` for `T` tiles;
//! 2. an `EinSum` `akc,cat->kat` against the weights transformed once at load (`G g Gᵀ`,
//!    `[36, K, C]`): 36 matrix products of `K x C` by `C x T`, which tract runs on its own
//!    kernels, its threads included;
//! 3. [`WinogradOutput`]: each output tile `Aᵀ m A`, plus the bias, through the clamp that
//!    followed the convolution, into the convolution's channel-first output.
//!
//! With one inference thread the three run per band of tile rows, each band's output node
//! writing its rows into the output the previous band's node passed on, so the transformed
//! tensors (4.5 times the input's size each) exist a band at a time: whole, they raised the
//! frame arena's peak from 10.1 to 16.2 MiB at 640x480. With more threads the products stay
//! whole, as [`super::band_blocks`] leaves its blocks, so tract can share them between its
//! threads.
//!
//! The transforms use the interpolation points 0, ±1, ±2 (Lavin and Gray, "Fast Algorithms
//! for Convolutional Neural Networks", 2016). Their f32 rounding stays within the 1e-4
//! relative that `parity.rs` holds the network's outputs to against tract's own convolution.

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat};
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::nn::DataFormat;
use tract_onnx::tract_core::{as_op, op_as_typed_op, op_out_of_plan};

use super::kernel::Clamp;
use super::{padded_3x3_stride, single_clamp_successor};

/// Output tile side.
pub const TILE: usize = 4;
/// Input tile side: the output tile plus the kernel's two extra rows.
pub const ALPHA: usize = TILE + 2;
/// Points of the transformed domain, one matrix product each.
pub const POINTS: usize = ALPHA * ALPHA;

/// Fewest input and output channels worth the transforms: their cost per tile grows with the
/// channels on one side, the saving with the product of both (the stem's one input channel is
/// left to tract).
const MIN_CHANNELS: usize = 16;

/// `G`: the 3-tap kernel onto the 6 points.
const G: [[f64; 3]; ALPHA] = [
    [1.0 / 4.0, 0.0, 0.0],
    [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
    [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
    [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
    [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
    [0.0, 0.0, 1.0],
];

/// Output tiles transformed together: one 8-float vector per value with AVX2, two with SSE2 or
/// NEON, written as plain loops the compiler vectorises.
const LANES: usize = 8;

type Lanes = [f32; LANES];

/// `Aᵀ m` for one column (or row) of `LANES` transformed output tiles.
#[inline(always)]
fn output_1d(m: &[Lanes; ALPHA]) -> [Lanes; TILE] {
    let mut out = [[0.0; LANES]; TILE];
    for l in 0..LANES {
        let (s12, d12) = (m[1][l] + m[2][l], m[1][l] - m[2][l]);
        let (s34, d34) = (m[3][l] + m[4][l], m[3][l] - m[4][l]);
        out[0][l] = m[0][l] + s12 + s34;
        out[1][l] = d12 + 2.0 * d34;
        out[2][l] = s12 + 4.0 * s34;
        out[3][l] = d12 + 8.0 * d34 + m[5][l];
    }
    out
}

/// A band's transformed input and products together are at most about this many bytes (at
/// least one row of tiles), so they stay in L2 between the transforms and the products.
const BAND_BYTES: usize = 2 << 20;

/// Sizes of one convolution: channels in and out, the (unchanged) plane size, and the rows of
/// tiles `first_tile_row .. end_tile_row` this node computes (all of them unless banded).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct WinogradGeometry {
    pub inputs: usize,
    pub outputs: usize,
    pub height: usize,
    pub width: usize,
    pub first_tile_row: usize,
    pub end_tile_row: usize,
}

impl WinogradGeometry {
    /// Every row of tiles of a `height x width` plane.
    pub fn whole(inputs: usize, outputs: usize, height: usize, width: usize) -> Self {
        Self {
            inputs,
            outputs,
            height,
            width,
            first_tile_row: 0,
            end_tile_row: height.div_ceil(TILE),
        }
    }

    /// The same convolution restricted to tile rows `first .. end`.
    pub fn band(&self, first: usize, end: usize) -> Self {
        Self {
            first_tile_row: first,
            end_tile_row: end,
            ..*self
        }
    }

    /// Output rows of the band: `4 first .. min(4 end, height)`.
    pub fn band_rows(&self) -> std::ops::Range<usize> {
        self.first_tile_row * TILE..(self.end_tile_row * TILE).min(self.height)
    }

    /// Rows of tiles in the band.
    pub fn tiles_y(&self) -> usize {
        self.end_tile_row - self.first_tile_row
    }

    pub fn tiles_x(&self) -> usize {
        self.width.div_ceil(TILE)
    }

    /// Tiles in the band, `T`.
    pub fn tiles(&self) -> usize {
        self.tiles_y() * self.tiles_x()
    }

    /// Values of one channel of the input.
    fn plane(&self) -> usize {
        self.height * self.width
    }

    /// Values of one channel of the band's output.
    fn band_plane(&self) -> usize {
        self.band_rows().len() * self.width
    }

    /// Width of one padded input row: one zero column before, the tiles' reach after, rounded
    /// up to whole tiles (so each tile's six columns are its own four and the next four's
    /// first two).
    fn padded_width(&self) -> usize {
        (self.tiles_x() + 1) * TILE
    }
}

/// The 3x3 weights `[K, C, 3, 3]` (OIHW) transformed to `G g Gᵀ`, `[36, K, C]`, in f64
/// before rounding once to f32.
pub fn transform_weights(geometry: &WinogradGeometry, weights: &[f32]) -> Vec<f32> {
    let (k_count, c_count) = (geometry.outputs, geometry.inputs);
    let mut out = vec![0.0f32; POINTS * k_count * c_count];
    for k in 0..k_count {
        for c in 0..c_count {
            let g = &weights[(k * c_count + c) * 9..][..9];
            // G g: 6x3.
            let mut left = [[0.0f64; 3]; ALPHA];
            for (i, row) in left.iter_mut().enumerate() {
                for (b, value) in row.iter_mut().enumerate() {
                    *value = (0..3).map(|a| G[i][a] * f64::from(g[a * 3 + b])).sum();
                }
            }
            for i in 0..ALPHA {
                for j in 0..ALPHA {
                    let u: f64 = (0..3).map(|b| left[i][b] * G[j][b]).sum();
                    out[((i * ALPHA + j) * k_count + k) * c_count + c] = u as f32;
                }
            }
        }
    }
    out
}

/// One channel's whole plane (`height x width`) to its band's transformed tiles, `[36, T]` in
/// `out`.
/// `rows` and `strip` are scratch of `6 x padded_width` values each.
pub fn transform_input_plane(
    geometry: &WinogradGeometry,
    plane: &[f32],
    out: &mut [f32],
    rows: &mut [f32],
    strip: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked above.
        return unsafe { avx2::input_plane(geometry, plane, out, rows, strip) };
    }
    input_plane(geometry, plane, out, rows, strip);
}

/// One output channel's transformed tiles (`[36, T]`) to its band's rows of the plane (`rows x
/// width`, `rows` the band's [`WinogradGeometry::band_rows`]), plus `bias`, clamped.
pub fn transform_output_plane(
    geometry: &WinogradGeometry,
    tiles_in: &[f32],
    bias: f32,
    clamp: Clamp,
    plane: &mut [f32],
) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2, checked above.
        return unsafe { avx2::output_plane(geometry, tiles_in, bias, clamp, plane) };
    }
    output_plane(geometry, tiles_in, bias, clamp, plane);
}

/// The transforms compiled for AVX2: the same code, 8-float vectors.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{Clamp, WinogradGeometry};

    #[target_feature(enable = "avx2")]
    pub(super) fn input_plane(
        geometry: &WinogradGeometry,
        plane: &[f32],
        out: &mut [f32],
        rows: &mut [f32],
        strip: &mut [f32],
    ) {
        super::input_plane(geometry, plane, out, rows, strip);
    }

    #[target_feature(enable = "avx2")]
    pub(super) fn output_plane(
        geometry: &WinogradGeometry,
        tiles_in: &[f32],
        bias: f32,
        clamp: Clamp,
        plane: &mut [f32],
    ) {
        super::output_plane(geometry, tiles_in, bias, clamp, plane);
    }
}

#[inline(always)]
fn input_plane(
    geometry: &WinogradGeometry,
    plane: &[f32],
    out: &mut [f32],
    rows: &mut [f32],
    strip: &mut [f32],
) {
    let (h, w) = (geometry.height, geometry.width);
    let (tiles_x, tiles) = (geometry.tiles_x(), geometry.tiles());
    let pw = geometry.padded_width();
    for band_row in 0..geometry.tiles_y() {
        let ty = geometry.first_tile_row + band_row;
        // Input rows 4ty - 1 .. 4ty + 5, zero outside the plane; column p is input column p - 1.
        for (j, row) in rows.chunks_exact_mut(pw).enumerate() {
            row.fill(0.0);
            let y = (ty * TILE + j).wrapping_sub(1);
            if y < h {
                row[1..1 + w].copy_from_slice(&plane[y * w..][..w]);
            }
        }
        // Bᵀ down the columns of the six rows at once, into the strip's six transformed rows.
        // Equal-length slices, so the loop runs without bounds checks, in vectors.
        let r: [&[f32]; ALPHA] = std::array::from_fn(|j| &rows[j * pw..][..pw]);
        let mut strip_rows = strip.chunks_exact_mut(pw);
        let z: [&mut [f32]; ALPHA] = std::array::from_fn(|_| strip_rows.next().unwrap_or_default());
        let [z0, z1, z2, z3, z4, z5] = z;
        for x in 0..pw.min(z5.len()) {
            let (d0, d1, d2, d3, d4, d5) = (r[0][x], r[1][x], r[2][x], r[3][x], r[4][x], r[5][x]);
            z0[x] = 4.0 * d0 - 5.0 * d2 + d4;
            z1[x] = -4.0 * (d1 + d2) + d3 + d4;
            z2[x] = 4.0 * (d1 - d2) - d3 + d4;
            z3[x] = 2.0 * (d3 - d1) - d2 + d4;
            z4[x] = 2.0 * (d1 - d3) - d2 + d4;
            z5[x] = 4.0 * d1 - 5.0 * d3 + d5;
        }
        // Then across each tile's six columns, the band row's tiles at once: each of the 36
        // values of consecutive tiles goes to one contiguous run of `out`, so the loop over
        // the tiles runs in vectors (scattered one value at a time, it took half the
        // transform's time).
        let first = band_row * tiles_x;
        for (row, values) in strip
            .chunks_exact(pw)
            .zip(out.chunks_exact_mut(ALPHA * tiles))
            .take(ALPHA)
        {
            let mut runs = values.chunks_exact_mut(tiles);
            let mut run = || -> &mut [f32] {
                runs.next()
                    .and_then(|r| r.get_mut(first..first + tiles_x))
                    .unwrap_or_default()
            };
            let (o0, o1, o2, o3, o4, o5) = (run(), run(), run(), run(), run(), run());
            let n = tiles_x.min(o5.len());
            let (own, next) = (
                row[..TILE * n].chunks_exact(TILE),
                row[TILE..].chunks_exact(TILE),
            );
            for (tx, (a, b)) in own.zip(next).enumerate().take(n) {
                let v = input_1d(&[a[0], a[1], a[2], a[3], b[0], b[1]]);
                (o0[tx], o1[tx], o2[tx], o3[tx], o4[tx], o5[tx]) =
                    (v[0], v[1], v[2], v[3], v[4], v[5]);
            }
        }
    }
}

/// `Bᵀ d` for one row of one input tile.
#[inline(always)]
fn input_1d(d: &[f32]) -> [f32; ALPHA] {
    let (d0, d1, d2, d3, d4, d5) = (d[0], d[1], d[2], d[3], d[4], d[5]);
    [
        4.0 * d0 - 5.0 * d2 + d4,
        -4.0 * (d1 + d2) + d3 + d4,
        4.0 * (d1 - d2) - d3 + d4,
        2.0 * (d3 - d1) - d2 + d4,
        2.0 * (d1 - d3) - d2 + d4,
        4.0 * d1 - 5.0 * d3 + d5,
    ]
}

#[inline(always)]
fn output_plane(
    geometry: &WinogradGeometry,
    tiles_in: &[f32],
    bias: f32,
    clamp: Clamp,
    plane: &mut [f32],
) {
    let (h, w) = (geometry.band_rows().len(), geometry.width);
    let (tiles_x, tiles) = (geometry.tiles_x(), geometry.tiles());
    // Up to LANES consecutive tiles of one row of tiles at a time: each of the 36 values is one
    // contiguous load, and each output row of the block one contiguous run of the plane.
    for band_row in 0..geometry.tiles_y() {
        let y0 = band_row * TILE;
        for tx0 in (0..tiles_x).step_by(LANES) {
            let (n, t) = (LANES.min(tiles_x - tx0), band_row * tiles_x + tx0);
            let mut m = [[0.0f32; LANES]; POINTS];
            for (a, values) in m.iter_mut().enumerate() {
                let source = &tiles_in[a * tiles + t..][..n];
                // A whole block as one fixed-size copy: a copy of `n` values is a call to
                // `memcpy`, 36 of them a block.
                match <&Lanes>::try_from(source) {
                    Ok(block) => *values = *block,
                    Err(_) => values[..n].copy_from_slice(source),
                }
            }
            // Aᵀ down each of the six columns, then across each of the four rows.
            let mut down = [[[0.0f32; LANES]; ALPHA]; TILE];
            for j in 0..ALPHA {
                let column: [Lanes; ALPHA] = std::array::from_fn(|i| m[i * ALPHA + j]);
                for (r, values) in output_1d(&column).iter().enumerate() {
                    down[r][j] = *values;
                }
            }
            let across = down.map(|row| output_1d(&row));
            // Each output row's run: tile l's four columns side by side, biased and clamped.
            let x0 = tx0 * TILE;
            let len = (TILE * n).min(w - x0);
            for (r, row) in across.iter().enumerate().take(h.saturating_sub(y0)) {
                let mut run = [0.0f32; TILE * LANES];
                for (l, pixels) in run.chunks_exact_mut(TILE).enumerate() {
                    for (q, pixel) in pixels.iter_mut().enumerate() {
                        *pixel = row[q][l];
                    }
                }
                let line = &mut plane[(y0 + r) * w + x0..][..len];
                for (out, value) in line.iter_mut().zip(&run) {
                    *out = clamp.apply(value + bias);
                }
            }
        }
    }
}

thread_local! {
    /// Each thread's padded rows and column transforms for [`transform_input_plane`], grown
    /// once, so steady-state frames allocate nothing on any thread.
    static INPUT_SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// The input transform as a tract operator: `[1?, C, H, W]` to its band's `[C, 36, T]`.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct WinogradInput {
    geometry: WinogradGeometry,
    /// Which rewritten convolution the band belongs to, when banded, so tract does not merge
    /// two convolutions' equal transforms of one input (the student's two heads): merged, every
    /// band of the first head would stay alive until the second head had read it (13.0 against
    /// 10.1 MiB of arena at 640x480). 0 when whole, where merging saves a transform.
    convolution: usize,
}

impl Op for WinogradInput {
    fn name(&self) -> StaticName {
        "hfloc.WinogradInput".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("F(4x4, 3x3), {:?}", self.geometry)])
    }

    fn validation(&self) -> Validation {
        Validation::Rounding
    }

    op_as_typed_op!();
}

impl EvalOp for WinogradInput {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        let g = self.geometry;
        let input = input.try_as_plain_ram()?;
        let input = input.as_slice::<f32>()?;
        ensure!(
            input.len() == g.inputs * g.plane(),
            "hfloc.WinogradInput {g:?}: {} input values",
            input.len()
        );
        let per_channel = POINTS * g.tiles();
        // SAFETY: each channel's transformed tiles are wholly written below.
        let mut output = unsafe { Tensor::uninitialized::<f32>(&[g.inputs, POINTS, g.tiles()])? };
        let mut view = output.try_as_plain_ram_mut()?;
        let out = view.as_slice_mut::<f32>()?;
        let scratch = 2 * ALPHA * g.padded_width();
        tract_linalg::multithread::par_chunks_mut(
            out,
            per_channel,
            out.len() * 4,
            |first, chunk| {
                INPUT_SCRATCH.with_borrow_mut(|buffer| {
                    if buffer.len() < scratch {
                        buffer.resize(scratch, 0.0);
                    }
                    let (rows, strip) = buffer[..scratch].split_at_mut(scratch / 2);
                    for (c, tiles) in chunk.chunks_exact_mut(per_channel).enumerate() {
                        let plane = &input[(first + c) * g.plane()..][..g.plane()];
                        transform_input_plane(&g, plane, tiles, rows, strip);
                    }
                });
                Ok(())
            },
        )?;
        Ok(tvec!(output.into_tvalue()))
    }
}

impl TypedOp for WinogradInput {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1 && inputs[0].datum_type == f32::datum_type());
        let g = &self.geometry;
        Ok(tvec!(f32::fact([g.inputs, POINTS, g.tiles()])))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let g = &self.geometry;
        // A few adds and small-constant multiplies per transformed value, for tract's profile.
        Ok(tvec!((
            Cost::FMA(f32::datum_type()),
            (g.inputs * g.tiles() * POINTS * 4).to_dim()
        )))
    }

    as_op!();
}

/// The output transform as a tract operator: a band's `[K, 36, T]` and the bias `[K]`, through
/// the absorbed clamp, into the band's rows of the output `[1?, K, H, W]`. A band after the
/// first takes the output of the band before as its first input and fills its own rows in it:
/// first, so that tract's plain order, a depth-first walk through each node's inputs in turn,
/// finishes the bands before before it transforms this band's tiles.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct WinogradOutput {
    geometry: WinogradGeometry,
    batch_axis: bool,
    /// `Clamp` bounds as bits, so the op is `Eq + Hash` as tract requires.
    clamp_bits: (u32, u32),
}

impl WinogradOutput {
    fn clamp(&self) -> Clamp {
        Clamp {
            lo: f32::from_bits(self.clamp_bits.0),
            hi: f32::from_bits(self.clamp_bits.1),
        }
    }

    fn output_shape(&self) -> TVec<usize> {
        let g = &self.geometry;
        let mut shape = tvec![g.outputs, g.height, g.width];
        if self.batch_axis {
            shape.insert(0, 1);
        }
        shape
    }
}

impl Op for WinogradOutput {
    fn name(&self) -> StaticName {
        "hfloc.WinogradOutput".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let c = self.clamp();
        Ok(vec![format!(
            "F(4x4, 3x3), {:?}, clamp [{}, {}]",
            self.geometry, c.lo, c.hi
        )])
    }

    fn validation(&self) -> Validation {
        Validation::Rounding
    }

    op_as_typed_op!();
}

impl EvalOp for WinogradOutput {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, mut inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let previous = if inputs.len() == 3 {
            Some(inputs.remove(0))
        } else {
            None
        };
        let (products, bias) = args_2!(inputs);
        let g = self.geometry;
        let products = products.try_as_plain_ram()?;
        let bias = bias.try_as_plain_ram()?;
        let (products, bias) = (products.as_slice::<f32>()?, bias.as_slice::<f32>()?);
        let per_channel = POINTS * g.tiles();
        ensure!(
            products.len() == g.outputs * per_channel && bias.len() == g.outputs,
            "hfloc.WinogradOutput {g:?}: {} products, {} biases",
            products.len(),
            bias.len()
        );
        let mut output = match previous {
            // The last reader of the band before's output, so tract hands it over uncopied.
            Some(previous) => previous.into_tensor(),
            // SAFETY: the bands' nodes write every row of every plane once, the first band's
            // node allocating and each next one filling its rows; the values in between are
            // never read, and only the last band's output leaves the chain.
            None => unsafe { Tensor::uninitialized::<f32>(&self.output_shape())? },
        };
        ensure!(
            output.shape() == &*self.output_shape(),
            "hfloc.WinogradOutput {g:?}: the band before passed {:?}",
            output.shape()
        );
        let (plane, band_rows) = (g.plane(), g.band_rows());
        if g.band_plane() > 0 {
            let clamp = self.clamp();
            let mut view = output.try_as_plain_ram_mut()?;
            let out = view.as_slice_mut::<f32>()?;
            tract_linalg::multithread::par_chunks_mut(
                out,
                plane,
                products.len() * 2,
                |first, planes| {
                    for (k, plane_out) in planes.chunks_exact_mut(plane).enumerate() {
                        let k = first + k;
                        let tiles = &products[k * per_channel..][..per_channel];
                        let rows =
                            &mut plane_out[band_rows.start * g.width..band_rows.end * g.width];
                        transform_output_plane(&g, tiles, bias[k], clamp, rows);
                    }
                    Ok(())
                },
            )?;
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl TypedOp for WinogradOutput {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        let shape = self.output_shape();
        let products = match inputs {
            [products, _] => products,
            [previous, products, _] if previous.shape.as_concrete() == Some(&*shape) => products,
            _ => bail!(
                "hfloc.WinogradOutput: expected the products and the bias, after the band before's output"
            ),
        };
        ensure!(products.datum_type == f32::datum_type());
        Ok(tvec!(f32::fact(shape)))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let g = &self.geometry;
        // As the input transform's, per transformed value.
        Ok(tvec!((
            Cost::FMA(f32::datum_type()),
            (g.outputs * g.tiles() * POINTS * 3).to_dim()
        )))
    }

    as_op!();
}

/// A full 3x3 convolution the rewrite covers, read off a `Conv` node.
struct Candidate {
    geometry: WinogradGeometry,
    batch_axis: bool,
    /// tract's layout on aarch64: the channels move first for the transforms and back after.
    channel_last: bool,
    weights: Arc<Tensor>,
}

fn candidate(model: &TypedModel, node: &TypedNode) -> Option<Candidate> {
    let conv = node.op_as::<Conv>()?;
    let (inputs, outputs) = (
        conv.pool_spec.input_channels,
        conv.pool_spec.output_channels,
    );
    if padded_3x3_stride(&conv.pool_spec)? != 1
        || conv.q_params.is_some()
        || conv.kernel_fmt != KernelFormat::OIHW
        || conv.group != 1
        || inputs < MIN_CHANNELS
        || outputs < MIN_CHANNELS
        || node.inputs.len() != 3
    {
        return None;
    }
    let (batch_axis, channel_last) = match conv.pool_spec.data_format {
        DataFormat::NCHW => (true, false),
        DataFormat::CHW => (false, false),
        DataFormat::NHWC => (true, true),
        DataFormat::HWC => (false, true),
    };
    let input = model.outlet_fact(node.inputs[0]).ok()?;
    if input.datum_type != f32::datum_type() {
        return None;
    }
    let (c, h, w) = match (batch_axis, channel_last, input.shape.as_concrete()?) {
        (true, false, [1, c, h, w]) | (false, false, [c, h, w]) => (*c, *h, *w),
        (true, true, [1, h, w, c]) | (false, true, [h, w, c]) => (*c, *h, *w),
        _ => return None,
    };
    let weights = model.outlet_fact(node.inputs[1]).ok()?.konst.clone()?;
    let bias = model.outlet_fact(node.inputs[2]).ok()?.konst.clone()?;
    let f32_const = |t: &Tensor, len: usize| t.datum_type() == f32::datum_type() && t.len() == len;
    if c != inputs
        || h == 0
        || w == 0
        || !f32_const(&weights, outputs * c * 9)
        || !f32_const(&bias, outputs)
    {
        return None;
    }
    Some(Candidate {
        geometry: WinogradGeometry::whole(inputs, outputs, h, w),
        batch_axis,
        channel_last,
        weights,
    })
}

/// Replaces every f32 3x3 convolution of stride 1 and one pixel of padding with at least
/// [`MIN_CHANNELS`] channels on each side (decluttered, not yet optimised), and the clamp after
/// it, by its Winograd form; returns how many it replaced. A channel-last convolution's input
/// is moved channel-first for the transforms and its output moved back (two copies of a
/// stride-8 tensor, against a quarter of the multiply-adds). `banded` (for one inference thread)
/// computes each in bands of tile rows of at most about [`BAND_BYTES`] of transformed values.
pub fn winograd_convolutions(model: &mut TypedModel, banded: bool) -> TractResult<usize> {
    let mut rewritten = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(candidate) = candidate(model, node) else {
            continue;
        };
        let (name, inputs) = (node.name.clone(), node.inputs.clone());
        let mut clamp = Clamp::NONE;
        let mut last = OutletId::new(id, 0);
        if let Some((max, lo)) = single_clamp_successor(model, last, "Max") {
            clamp.lo = lo;
            last = OutletId::new(max.id, 0);
            if let Some((min, hi)) = single_clamp_successor(model, last, "Min") {
                clamp.hi = hi;
                last = OutletId::new(min.id, 0);
            }
        }
        if clamp.lo > clamp.hi || clamp.lo.is_nan() || clamp.hi.is_nan() {
            continue;
        }
        let g = candidate.geometry;
        let weights = candidate.weights.try_as_plain_ram()?;
        let transformed = transform_weights(&g, weights.as_slice::<f32>()?);
        let mut patch = TypedModelPatch::new(format!("winograd {name}"));
        let taps = patch.taps(model, &inputs)?;
        // Where the channel axis is, and where the transforms want it.
        let channel_axis = usize::from(candidate.batch_axis);
        let spatial_last = channel_axis + 2;
        let mut data = taps[0];
        if candidate.channel_last {
            data = patch.wire_node(
                format!("{name}.winograd_channels_first"),
                AxisOp::Move(spatial_last, channel_axis),
                &[data],
            )?[0];
        }
        let u = patch.add_const(
            format!("{name}.winograd_weights"),
            Tensor::from_shape(&[POINTS, g.outputs, g.inputs], &transformed)?,
        )?;
        let band_rows = if banded {
            let per_tile_row = POINTS * (g.inputs + g.outputs) * g.tiles_x() * 4;
            (BAND_BYTES / per_tile_row).max(1)
        } else {
            g.tiles_y()
        };
        let mut out = None;
        for first in (0..g.tiles_y()).step_by(band_rows) {
            let band = g.band(first, (first + band_rows).min(g.tiles_y()));
            let tag = format!("{name}.winograd_rows{first}");
            let input = WinogradInput {
                geometry: band,
                convolution: if banded { rewritten + 1 } else { 0 },
            };
            let v = patch.wire_node(format!("{tag}.input"), input, &[data])?;
            let products = patch.wire_node(
                format!("{tag}.products"),
                EinSum::new("akc,cat->kat".parse()?, f32::datum_type()),
                &[u, v[0]],
            )?;
            let output = WinogradOutput {
                geometry: band,
                batch_axis: candidate.batch_axis,
                clamp_bits: (clamp.lo.to_bits(), clamp.hi.to_bits()),
            };
            let mut inputs: TVec<OutletId> = out.into_iter().collect();
            inputs.extend([products[0], taps[2]]);
            out = Some(patch.wire_node(format!("{tag}.output"), output, &inputs)?[0]);
        }
        let Some(mut out) = out else {
            continue;
        };
        if candidate.channel_last {
            out = patch.wire_node(
                format!("{name}.winograd_channels_last"),
                AxisOp::Move(channel_axis, spatial_last),
                &[out],
            )?[0];
        }
        patch.shunt_outside(model, last, out)?;
        patch.apply(model)?;
        rewritten += 1;
    }
    Ok(rewritten)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    /// Direct 3x3 correlation with one pixel of zero padding, in f64.
    fn direct(g: &WinogradGeometry, input: &[f32], weights: &[f32], bias: &[f32]) -> Vec<f32> {
        let (h, w) = (g.height as isize, g.width as isize);
        let mut out = vec![0.0f32; g.outputs * g.plane()];
        for k in 0..g.outputs {
            for y in 0..h {
                for x in 0..w {
                    let mut acc = f64::from(bias[k]);
                    for c in 0..g.inputs {
                        for a in 0..3isize {
                            for b in 0..3isize {
                                let (iy, ix) = (y + a - 1, x + b - 1);
                                if (0..h).contains(&iy) && (0..w).contains(&ix) {
                                    let v = input[c * g.plane() + (iy * w + ix) as usize];
                                    let wt = weights[(k * g.inputs + c) * 9 + (a * 3 + b) as usize];
                                    acc += f64::from(v) * f64::from(wt);
                                }
                            }
                        }
                    }
                    out[k * g.plane() + (y * w + x) as usize] = acc as f32;
                }
            }
        }
        out
    }

    /// The three stages by hand, in bands of `band_rows` tile rows: transforms around a plain
    /// f64 product per point, each band's rows copied into the whole output.
    fn winograd(
        g: &WinogradGeometry,
        input: &[f32],
        weights: &[f32],
        bias: &[f32],
        clamp: Clamp,
        band_rows: usize,
    ) -> Vec<f32> {
        let pw = g.padded_width();
        let (mut rows, mut strip) = (vec![0.0; ALPHA * pw], vec![0.0; ALPHA * pw]);
        let u = transform_weights(g, weights);
        let mut out = vec![0.0f32; g.outputs * g.plane()];
        for first in (0..g.tiles_y()).step_by(band_rows) {
            let band = g.band(first, (first + band_rows).min(g.tiles_y()));
            let t = band.tiles();
            let mut v = vec![0.0f32; g.inputs * POINTS * t];
            for c in 0..g.inputs {
                transform_input_plane(
                    &band,
                    &input[c * g.plane()..][..g.plane()],
                    &mut v[c * POINTS * t..][..POINTS * t],
                    &mut rows,
                    &mut strip,
                );
            }
            let mut m = vec![0.0f32; g.outputs * POINTS * t];
            for k in 0..g.outputs {
                for a in 0..POINTS {
                    for tile in 0..t {
                        let acc: f64 = (0..g.inputs)
                            .map(|c| {
                                f64::from(u[(a * g.outputs + k) * g.inputs + c])
                                    * f64::from(v[(c * POINTS + a) * t + tile])
                            })
                            .sum();
                        m[(k * POINTS + a) * t + tile] = acc as f32;
                    }
                }
            }
            let mut plane = vec![0.0f32; band.band_plane()];
            let start = band.band_rows().start * g.width;
            for k in 0..g.outputs {
                transform_output_plane(
                    &band,
                    &m[k * POINTS * t..][..POINTS * t],
                    bias[k],
                    clamp,
                    &mut plane,
                );
                out[k * g.plane() + start..][..plane.len()].copy_from_slice(&plane);
            }
        }
        out
    }

    fn values(n: usize, seed: u32) -> Vec<f32> {
        let mut state = seed.wrapping_mul(2_654_435_761).wrapping_add(1);
        (0..n)
            .map(|_| {
                state ^= state << 13;
                state ^= state >> 17;
                state ^= state << 5;
                (state as f32 / u32::MAX as f32) * 2.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn tiles_agree_with_direct_convolution_at_every_border_remainder_whole_and_in_bands() {
        // Widths and heights that leave 0-3 columns and rows in the last tile.
        for (height, width) in [(8, 8), (5, 7), (6, 9), (1, 3), (11, 10), (13, 4)] {
            let g = WinogradGeometry::whole(5, 3, height, width);
            let input = values(g.inputs * g.plane(), 1);
            let weights = values(g.outputs * g.inputs * 9, 2);
            let bias = values(g.outputs, 3);
            let expected = direct(&g, &input, &weights, &bias);
            for band_rows in [g.tiles_y(), 1, 2] {
                let got = winograd(&g, &input, &weights, &bias, Clamp::NONE, band_rows);
                for (i, (e, o)) in expected.iter().zip(&got).enumerate() {
                    assert!(
                        (e - o).abs() <= 1e-5 * (1.0 + e.abs()),
                        "{height}x{width} in bands of {band_rows} tile rows, value {i}: {o} against {e}"
                    );
                }
            }
        }
    }

    #[test]
    fn the_absorbed_clamp_bounds_every_output() {
        let g = WinogradGeometry::whole(4, 2, 6, 6);
        let input = values(g.inputs * g.plane(), 4);
        let weights = values(g.outputs * g.inputs * 9, 5);
        let bias = values(g.outputs, 6);
        let clamp = Clamp { lo: 0.0, hi: 0.5 };
        let expected = direct(&g, &input, &weights, &bias);
        let got = winograd(&g, &input, &weights, &bias, clamp, g.tiles_y());
        for (e, o) in expected.iter().zip(&got) {
            let e = clamp.apply(*e);
            assert!(
                (e - o).abs() <= 1e-5 * (1.0 + e.abs()),
                "{o} against clamped {e}"
            );
        }
        assert!(got.contains(&0.0) && got.contains(&0.5));
    }
}
