//! hfloc's quantised convolution: tract's int8 `EinSum` (1x1) and `Conv` (3x3, stride 1 or 2)
//! nodes as one operator each, on the CPU's vector integer product ([`super::qkernel`]).
//!
//! tract 0.23 lowers each quantised convolution to its integer product plus a dozen passes over
//! the i32 result (zero-point sums and corrections, the requantising `Scale`, clamps, casts):
//! 88 % of the int8 frame on a VNNI machine, whose products themselves ran at 1.06x f32
//! (BENCHMARKS.md, "Nor on a machine with VNNI"). [`QConv`] computes the same function in one
//! pass: packed activations, `vpdpbusd` (or AVX2's `vpmaddwd`), and the requantisation in the
//! store, rounded as tract rounds ([`Rounding`]).
//!
//! A 3x3 convolution reads its input through phase planes: the input offset to unsigned,
//! padded by one pixel of the zero point, and (stride 2) split by row and column parity. Each
//! kernel tap of each channel is then one contiguous run of a phase plane, over a grid one or
//! two columns wider than the output, so the taps are the rows of one product (K = 9 x C)
//! with no im2col; the extra columns are dropped when the result is copied out.
//!
//! A 1x1 convolution reads and writes either layout ([`ChannelOrder`]): on x86 tract's
//! decluttering leaves the network channel-first, on aarch64 it moves each depthwise
//! convolution's activations channel-last (tract has a channel-last depthwise kernel there),
//! so the expansions write channel-last and the projections read it.
//!
//! With more than one inference thread, a large product is split over tract's pool by pixels
//! (`product_on_executor`).

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat};
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::nn::DataFormat;
use tract_onnx::tract_core::{as_op, op_as_typed_op, op_out_of_plan};

use super::padded_3x3_stride;
use super::qkernel::{
    BLOCK_PIXELS, Output, PackedWeights, QKernel, Rounding, Rows, Scales, packed_len,
};

/// The shape of one quantised convolution. `kernel` is 1 (no padding, stride 1) or 3 (one pixel
/// of padding, stride 1 or 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct QGeometry {
    pub in_channels: usize,
    pub in_h: usize,
    pub in_w: usize,
    pub out_channels: usize,
    pub kernel: usize,
    pub stride: usize,
}

impl QGeometry {
    pub fn out_h(&self) -> usize {
        self.in_h / self.stride
    }

    pub fn out_w(&self) -> usize {
        self.in_w / self.stride
    }

    /// K of the product: input channels times kernel taps.
    pub fn k(&self) -> usize {
        self.in_channels * self.kernel * self.kernel
    }

    /// Width of a phase plane row, and of the grid the product computes: the padded row split
    /// by the stride.
    fn phase_row(&self) -> usize {
        (self.in_w + 2) / self.stride
    }

    /// Bytes of one phase plane.
    fn phase_plane(&self) -> usize {
        (self.in_h + 2) / self.stride * self.phase_row()
    }

    /// Columns of the product: every output pixel, plus the padding columns of a 3x3 grid.
    fn columns(&self) -> usize {
        if self.kernel == 1 {
            self.in_h * self.in_w
        } else {
            self.out_h() * self.phase_row()
        }
    }

    /// Where each of the K rows of a 3x3 product starts in the phase planes.
    fn tap_starts(&self) -> Vec<usize> {
        let (s, row, plane) = (self.stride, self.phase_row(), self.phase_plane());
        (0..self.k())
            .map(|k| {
                let (c, ky, kx) = (k / 9, k % 9 / 3, k % 3);
                let phase = (ky % s) * s + kx % s;
                (c * s * s + phase) * plane + (ky / s) * row + kx / s
            })
            .collect()
    }

    /// Bytes of the phase planes: every plane, plus the two a tap's run reaches past the last.
    fn phase_bytes(&self) -> usize {
        self.in_channels * self.stride * self.stride * self.phase_plane() + 2
    }

    /// Offsets the signed input to unsigned, pads it with `zero` and splits it into phase planes.
    fn fill_phase_planes(&self, input: &[i8], zero: u8, planes: &mut [u8]) {
        let (s, row, plane) = (self.stride, self.phase_row(), self.phase_plane());
        let (h, w) = (self.in_h, self.in_w);
        planes.fill(zero);
        for c in 0..self.in_channels {
            let src = &input[c * h * w..][..h * w];
            for y in 0..h {
                let py = y + 1;
                for px_parity in 0..s {
                    let phase = (py % s) * s + px_parity;
                    let base = (c * s * s + phase) * plane + (py / s) * row;
                    // Padded column `px` = `x + 1` has parity `px_parity` and phase column
                    // `px / s`.
                    let first_x = (px_parity + s - 1) % s;
                    let dst = &mut planes[base..][..row];
                    for x in (first_x..w).step_by(s) {
                        dst[(x + 1) / s] = (src[y * w + x] as u8) ^ 0x80;
                    }
                }
            }
        }
    }
}

/// Where the channel axis of a convolution's activations is: before the pixel axes
/// (`[C, H, W]`) or after them (`[H, W, C]`), either with a leading batch axis of 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ChannelOrder {
    First,
    Last,
}

/// The fused operator. Inputs: the int8 activations (a 3x3 convolution's channel-first, a 1x1's
/// in its `input_order`); the weights packed by [`PackedWeights`] (`[O, K rounded up to 4]`);
/// one requantisation multiplier (f32) and one offset (i32) per output channel.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct QConv {
    geometry: QGeometry,
    input_order: ChannelOrder,
    output_order: ChannelOrder,
    /// The input's zero point as an unsigned byte (`a0 + 128`).
    input_zero: u8,
    output_zero: i32,
    rounding: Rounding,
    output_shape: TVec<usize>,
    /// A 3x3's row starts in the phase planes, one per K ([`QGeometry::tap_starts`]), fixed
    /// by the geometry so computed once; empty for a 1x1.
    tap_starts: Vec<usize>,
}

impl Op for QConv {
    fn name(&self) -> StaticName {
        "hfloc.QConv".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!(
            "{:?}, channels {:?} in, {:?} out, kernel {:?}",
            self.geometry,
            self.input_order,
            self.output_order,
            QKernel::best()
        )])
    }

    fn validation(&self) -> Validation {
        Validation::Rounding
    }

    op_as_typed_op!();
}

impl EvalOp for QConv {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let (input, weights, multipliers, offsets) = args_4!(inputs);
        let g = self.geometry;
        let input = input.try_as_plain_ram()?.as_slice::<i8>()?;
        let weights = weights.try_as_plain_ram()?.as_slice::<i8>()?;
        let multipliers = multipliers.try_as_plain_ram()?.as_slice::<f32>()?;
        let offsets = offsets.try_as_plain_ram()?.as_slice::<i32>()?;
        let quads = g.k().div_ceil(4);
        ensure!(
            input.len() == g.in_channels * g.in_h * g.in_w
                && weights.len() == g.out_channels * quads * 4
                && multipliers.len() == g.out_channels
                && offsets.len() == g.out_channels,
            "hfloc.QConv {g:?}: inputs of {} / {} / {} / {} values",
            input.len(),
            weights.len(),
            multipliers.len(),
            offsets.len()
        );
        let weights = PackedWeights {
            out_channels: g.out_channels,
            k: g.k(),
            bytes: weights,
        };
        let scales = Scales {
            multipliers,
            offsets,
            output_zero: self.output_zero,
            rounding: self.rounding,
        };
        // SAFETY: every element is written below: by the product (1x1) or the copy out (3x3).
        let mut output = unsafe { Tensor::uninitialized::<i8>(&self.output_shape)? };
        let mut view = output.try_as_plain_ram_mut()?;
        let out = view.as_slice_mut::<i8>()?;
        let columns = g.columns();
        if g.kernel == 1 {
            let rows = match self.input_order {
                ChannelOrder::First => Rows::Signed {
                    data: input,
                    stride: columns,
                },
                ChannelOrder::Last => Rows::PixelMajor {
                    data: input,
                    channels: g.in_channels,
                },
            };
            product_on_executor(weights, scales, rows, columns, out, self.output_order)?;
        } else {
            let mut planes = vec![0u8; g.phase_bytes()];
            g.fill_phase_planes(input, self.input_zero, &mut planes);
            let rows = Rows::Unsigned {
                data: &planes,
                starts: &self.tap_starts,
            };
            let mut wide = vec![0i8; g.out_channels * columns];
            product_on_executor(
                weights,
                scales,
                rows,
                columns,
                &mut wide,
                ChannelOrder::First,
            )?;
            let (out_h, out_w, row) = (g.out_h(), g.out_w(), g.phase_row());
            for (dst, src) in out
                .chunks_exact_mut(out_w)
                .zip(wide.chunks_exact(row).take(g.out_channels * out_h))
            {
                dst.copy_from_slice(&src[..out_w]);
            }
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl TypedOp for QConv {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 4 && inputs[0].datum_type == i8::datum_type());
        Ok(tvec!(i8::fact(&*self.output_shape)))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let g = &self.geometry;
        Ok(tvec!((
            Cost::FMA(i8::datum_type()),
            (g.out_channels * g.k() * g.out_h() * g.out_w()).to_dim()
        )))
    }

    as_op!();
}

/// The constant behind `outlet` as `len` values of `T`, a scalar broadcast to `len`.
fn konst_values<T: Datum + Copy>(
    model: &TypedModel,
    outlet: OutletId,
    len: usize,
) -> Option<Vec<T>> {
    let konst = model.outlet_fact(outlet).ok()?.konst.clone()?;
    if konst.datum_type() != T::datum_type() {
        return None;
    }
    let values = konst
        .try_as_plain_ram()
        .ok()?
        .as_slice::<T>()
        .ok()?
        .to_vec();
    match values.len() {
        1 => Some(vec![values[0]; len]),
        n if n == len => Some(values),
        _ => None,
    }
}

/// A quantised convolution [`QConv`] covers, read off a node.
struct Candidate {
    geometry: QGeometry,
    input_order: ChannelOrder,
    output_order: ChannelOrder,
    /// `[O][K]`, row-major.
    weights: Vec<i8>,
    output_shape: TVec<usize>,
}

/// A constant's int8 values, where it has them in memory.
fn i8_values(tensor: &Tensor) -> Option<Vec<i8>> {
    Some(
        tensor
            .try_as_plain_ram()
            .ok()?
            .as_slice::<i8>()
            .ok()?
            .to_vec(),
    )
}

/// Splits einsum axes `axes` around the channel axis `channel`: whether a batch axis `N` leads,
/// where the channel axis is, and the pixel axes.
fn channel_axis(axes: &str, channel: char) -> Option<(bool, ChannelOrder, &str)> {
    let (batch, rest) = match axes.strip_prefix('N') {
        Some(rest) => (true, rest),
        None => (false, axes),
    };
    if let Some(pixels) = rest.strip_prefix(channel) {
        Some((batch, ChannelOrder::First, pixels))
    } else {
        let pixels = rest.strip_suffix(channel)?;
        Some((batch, ChannelOrder::Last, pixels))
    }
}

/// A 1x1 convolution as tract declutters it: an int8 `EinSum` of activations (`[C, H, W]`,
/// `[H, W, C]` or `[C]`, perhaps with a batch axis) and `[O, C]` weights into either layout,
/// with per-tensor or per-channel quantisation inputs.
fn pointwise_candidate(model: &TypedModel, node: &TypedNode) -> Option<Candidate> {
    let einsum = node.op_as::<EinSum>()?;
    if einsum.q_params != Some(i8::datum_type()) || node.inputs.len() != 9 {
        return None;
    }
    let formula = einsum.axes.to_string();
    let (inputs, output) = formula.split_once("->")?;
    let inputs: Vec<&str> = inputs.split(',').collect();
    let per_channel = |s: &str| s.is_empty() || s == "O";
    let (batch, input_order, pixel_axes) = channel_axis(inputs[0], 'I')?;
    let (_, output_order, output_pixels) = channel_axis(output, 'O')?;
    // The same pixel axes in and out, or none out, where the global head's projection squeezes
    // its 1x1 input.
    let pointwise = inputs.len() == 9
        && !pixel_axes.contains(['I', 'O', 'N'])
        && inputs[1] == "OI"
        && inputs[2] == "O"
        && inputs[3..5].iter().all(|s| s.is_empty())
        && inputs[5..7].iter().all(|s| per_channel(s))
        && inputs[7..9].iter().all(|s| s.is_empty())
        && (output_pixels.is_empty() || output_pixels == pixel_axes);
    if !pointwise {
        return None;
    }
    let input = model.outlet_fact(node.inputs[0]).ok()?;
    let shape = match (batch, input.shape.as_concrete()?) {
        (true, [1, rest @ ..]) => rest,
        (false, shape) => shape,
        _ => return None,
    };
    let (c, pixels) = match input_order {
        ChannelOrder::First => shape.split_first()?,
        ChannelOrder::Last => shape.split_last()?,
    };
    // The pixels as one row of the product.
    let (h, w) = (1, pixels.iter().product::<usize>());
    if output_pixels.is_empty() && w != 1 {
        return None;
    }
    let c = *c;
    let weights = model.outlet_fact(node.inputs[1]).ok()?.konst.clone()?;
    let o = *weights.shape().first()?;
    if input.datum_type != i8::datum_type()
        || weights.datum_type() != i8::datum_type()
        || weights.shape() != [o, c]
    {
        return None;
    }
    let output_shape: TVec<usize> = node.outputs[0].fact.shape.as_concrete()?.into();
    if output_shape.iter().product::<usize>() != o * h * w {
        return None;
    }
    Some(Candidate {
        geometry: QGeometry {
            in_channels: c,
            in_h: h,
            in_w: w,
            out_channels: o,
            kernel: 1,
            stride: 1,
        },
        input_order,
        output_order,
        weights: i8_values(&weights)?,
        output_shape,
    })
}

/// A full 3x3 convolution padded by one pixel, stride 1 or 2 (even input sizes), channel-first.
fn full_3x3_candidate(model: &TypedModel, node: &TypedNode) -> Option<Candidate> {
    let conv = node.op_as::<Conv>()?;
    let stride = padded_3x3_stride(&conv.pool_spec)?;
    if conv.q_params != Some(i8::datum_type())
        || node.inputs.len() != 9
        || conv.group != 1
        || conv.kernel_fmt != KernelFormat::OIHW
        || !matches!(
            conv.pool_spec.data_format,
            DataFormat::CHW | DataFormat::NCHW
        )
    {
        return None;
    }
    let input = model.outlet_fact(node.inputs[0]).ok()?;
    let (c, h, w) = match input.shape.as_concrete()? {
        [1, c, h, w] | [c, h, w] => (*c, *h, *w),
        _ => return None,
    };
    let weights = model.outlet_fact(node.inputs[1]).ok()?.konst.clone()?;
    let o = conv.pool_spec.output_channels;
    if input.datum_type != i8::datum_type()
        || weights.datum_type() != i8::datum_type()
        || weights.shape() != [o, c, 3, 3]
        || c != conv.pool_spec.input_channels
        || (stride == 2 && (h % 2 != 0 || w % 2 != 0))
    {
        return None;
    }
    let geometry = QGeometry {
        in_channels: c,
        in_h: h,
        in_w: w,
        out_channels: o,
        kernel: 3,
        stride,
    };
    let output_shape: TVec<usize> = node.outputs[0].fact.shape.as_concrete()?.into();
    if output_shape.iter().product::<usize>() != o * geometry.out_h() * geometry.out_w() {
        return None;
    }
    Some(Candidate {
        geometry,
        input_order: ChannelOrder::First,
        output_order: ChannelOrder::First,
        weights: i8_values(&weights)?,
        output_shape,
    })
}

/// A candidate's constants, as [`QConv`] takes them.
struct Requantisation {
    /// The input zero point as an unsigned byte.
    input_zero: u8,
    output_zero: i32,
    rounding: Rounding,
    /// [`PackedWeights`] bytes.
    packed: Vec<i8>,
    multipliers: Vec<f32>,
    offsets: Vec<i32>,
}

/// The quantisation inputs of a candidate node (inputs 2 to 8: bias, input zero point and scale,
/// weight zero points and scales, output zero point and scale), folded into the operator's
/// zero points and per-channel requantisation. `None` where one is not a constant, or the
/// weights are not symmetric (the product has no weight zero point).
fn requantisation(
    model: &TypedModel,
    node: &TypedNode,
    candidate: &Candidate,
) -> Option<Requantisation> {
    let o = candidate.geometry.out_channels;
    let input = |i: usize| node.inputs[i];
    let bias = konst_values::<i32>(model, input(2), o)?;
    let a_zero = *konst_values::<i32>(model, input(3), 1)?.first()?;
    let a_scale = *konst_values::<f32>(model, input(4), 1)?.first()?;
    let w_zero = konst_values::<i32>(model, input(5), o)?;
    let w_scale = konst_values::<f32>(model, input(6), o)?;
    let c_zero = *konst_values::<i32>(model, input(7), 1)?.first()?;
    let c_scale = *konst_values::<f32>(model, input(8), 1)?.first()?;
    if w_zero.iter().any(|&z| z != 0) || !(-128..=127).contains(&a_zero) {
        return None;
    }
    let k = candidate.geometry.k();
    let bytes = PackedWeights::pack(&candidate.weights, o, k);
    let packed = PackedWeights {
        out_channels: o,
        k,
        bytes: &bytes,
    };
    // tract's order: `(a_scale * w_scale) / c_scale`, in f32.
    let multipliers: Vec<f32> = w_scale.iter().map(|s| a_scale * s / c_scale).collect();
    let offsets = QKernel::best().offsets(&bias, packed, a_zero);
    // tract folds the scales into one constant and applies it in fixed point when all its
    // values are equal, else by an f32 multiply ([`Rounding`]).
    let rounding = if multipliers
        .iter()
        .all(|m| m.to_bits() == multipliers[0].to_bits())
    {
        Rounding::ExactProduct
    } else {
        Rounding::F32Product
    };
    Some(Requantisation {
        input_zero: (a_zero + 128) as u8,
        output_zero: c_zero,
        rounding,
        packed: bytes,
        multipliers,
        offsets,
    })
}

/// Below this many multiply-adds a convolution runs on the calling thread: a hand-over to
/// tract's pool costs tens of microseconds, and each share packs its input again.
const PARALLEL_MACS: usize = 4 << 20;

/// The product `out = weights x rows` in `order`, split evenly over tract's executor by
/// pixels, whole packed blocks at a time: as many shares as it has threads, each packing only
/// its own pixels into its thread's scratch (split by output channels, every share packed every
/// pixel again); one share, on this thread, when tract runs single-threaded or the product is
/// small.
fn product_on_executor(
    weights: PackedWeights<'_>,
    scales: Scales<'_>,
    rows: Rows<'_>,
    columns: usize,
    out: &mut [i8],
    order: ChannelOrder,
) -> TractResult<()> {
    use tract_linalg::multithread::{current_threading_element_threshold, par_chunks_mut};
    let macs = weights.out_channels * weights.k * columns;
    // `par_chunks_mut` splits work of two element thresholds into one share per thread, and
    // runs anything under that inline.
    let work = if macs >= PARALLEL_MACS {
        2 * current_threading_element_threshold().max(1)
    } else {
        0
    };
    let kernel = QKernel::best();
    let out = match order {
        ChannelOrder::First => Output::channel_first(out, columns),
        ChannelOrder::Last => Output::channel_last(out, weights.out_channels),
    };
    // One zero-sized item per packed block (no allocation): the pool hands each share a run of
    // blocks, whose pixels it alone writes.
    let mut blocks = vec![(); columns.div_ceil(BLOCK_PIXELS)];
    par_chunks_mut(&mut blocks, 1, work, |first, share| {
        let p = first * BLOCK_PIXELS;
        let count = (share.len() * BLOCK_PIXELS).min(columns - p);
        // SAFETY: the shares' pixel ranges are disjoint, and `out` is not written meanwhile.
        let mut out = unsafe { out.share(p) };
        with_packed(packed_len(weights.k), |packed| {
            kernel.run(weights, scales, rows.from_pixel(p), count, packed, &mut out)
        });
        Ok(())
    })
}

thread_local! {
    /// Each thread's packing scratch for [`product_on_executor`]: grown to the largest
    /// convolution's once, then reused, so steady-state frames allocate nothing for it on any
    /// thread.
    static PACKED: std::cell::RefCell<Vec<u8>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Runs `f` on this thread's packing scratch, `len` bytes long.
fn with_packed<R>(len: usize, f: impl FnOnce(&mut [u8]) -> R) -> R {
    PACKED.with_borrow_mut(|packed| {
        if packed.len() < len {
            packed.resize(len, 0);
        }
        f(&mut packed[..len])
    })
}

/// Replaces every int8 1x1 and full 3x3 convolution of `model` (decluttered, not yet optimised)
/// that [`QConv`] covers by one; returns how many it replaced. Does nothing on a CPU without
/// a vector integer product the kernels use (AVX2, AVX-512 VNNI or `sdot`), where tract's own
/// lowering stays.
pub fn fuse_quantized_convolutions(model: &mut TypedModel) -> TractResult<usize> {
    if !QKernel::has_vector_product() {
        return Ok(0);
    }
    rewrite_quantized_convolutions(model)
}

/// [`fuse_quantized_convolutions`] on any CPU (the tests run the portable kernel through it).
pub fn rewrite_quantized_convolutions(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(candidate) =
            pointwise_candidate(model, node).or_else(|| full_3x3_candidate(model, node))
        else {
            continue;
        };
        let Some(Requantisation {
            input_zero,
            output_zero,
            rounding,
            packed,
            multipliers,
            offsets,
        }) = requantisation(model, node, &candidate)
        else {
            continue;
        };
        let (name, data) = (node.name.clone(), node.inputs[0]);
        let o = candidate.geometry.out_channels;
        let quads = candidate.geometry.k().div_ceil(4);
        let geometry = candidate.geometry;
        let op = QConv {
            geometry,
            input_order: candidate.input_order,
            output_order: candidate.output_order,
            input_zero,
            output_zero,
            rounding,
            output_shape: candidate.output_shape,
            tap_starts: if geometry.kernel == 1 {
                Vec::new()
            } else {
                geometry.tap_starts()
            },
        };
        let mut patch = TypedModelPatch::new(format!("hfloc int8 convolution {name}"));
        let data = patch.tap_model(model, data)?;
        let weights = patch.add_const(
            format!("{name}.packed_weights"),
            Tensor::from_shape(&[o, quads * 4], &packed)?,
        )?;
        let multipliers = patch.add_const(
            format!("{name}.multipliers"),
            Tensor::from_shape(&[o], &multipliers)?,
        )?;
        let offsets = patch.add_const(
            format!("{name}.offsets"),
            Tensor::from_shape(&[o], &offsets)?,
        )?;
        let out = patch.wire_node(
            format!("{name}.hfloc_qconv"),
            op,
            &[data, weights, multipliers, offsets],
        )?;
        patch.shunt_outside(model, OutletId::new(id, 0), out[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}
