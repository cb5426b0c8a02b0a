//! hfloc's own operator in tract's graph, and the graph rewrites that use it.
//!
//! tract 0.23 runs a depthwise convolution through a generic zone walker (2.5-4.6 GMAC/s on
//! the student, BENCHMARKS.md) and the ReLU6 after it as a second pass over the tensor, it
//! computes every tensor for the whole image before the next node reads it, and it runs a full
//! 3x3 convolution as an im2col product, nine multiply-adds per output and input channel.
//! Rewrites of the decluttered graph, before tract optimises it:
//!
//! - [`fuse_depthwise`]: each `Conv` with one group per channel, a 3x3 kernel, one pixel of
//!   padding and stride 1 or 2, with the `Max`/`Min` pair after it, becomes one [`Depthwise3x3`]
//!   node that convolves, adds the bias and clamps in one pass, with a vector kernel per
//!   architecture ([`kernel`]), in whichever layout tract's decluttering chose (channel-first on
//!   x86, channel-last on aarch64).
//! - [`band_blocks`]: each MobileNetV2 block whose expanded activations are large is computed
//!   in bands of rows, so those activations exist a band at a time and stay in cache between
//!   the expansion and the depthwise convolution.
//! - [`winograd_convolutions`]: each f32 3x3 convolution of stride 1 with 16 or more channels on
//!   each side (the student's two head convolutions) becomes Winograd F(4x4, 3x3) tiles around a
//!   batched product on tract's kernels, a quarter of the multiply-adds ([`winograd`]).
//! - [`fuse_quantized_convolutions`]: on x86_64 with AVX2 or AVX-512 VNNI and on aarch64 with
//!   `sdot`, each int8 1x1 and full 3x3 convolution becomes one [`QConv`] node ([`qconv`],
//!   [`qkernel`]).
//! - [`fuse_casts`]: each int8 quantising and dequantising cast becomes one vectorised [`Cast`]
//!   node ([`quantize`]), and [`fuse_depthwise_casts`] moves those around a depthwise
//!   convolution into its [`Depthwise3x3`] node.

pub mod kernel;
pub mod qconv;
pub mod qkernel;
pub mod quantize;
pub mod winograd;

use std::collections::HashMap;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::array::{Slice, TypedConcat};
use tract_onnx::tract_core::ops::binary::TypedBinOp;
use tract_onnx::tract_core::ops::cnn::{Conv, KernelFormat, PaddingSpec, PoolSpec};
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::nn::DataFormat;
use tract_onnx::tract_core::{as_op, op_as_typed_op, op_out_of_plan};

use kernel::{Clamp, Geometry, Kernel};
pub use qconv::{QConv, fuse_quantized_convolutions, rewrite_quantized_convolutions};
pub use quantize::{Cast, fuse_casts};
pub use winograd::winograd_convolutions;

/// The fused operator. Inputs: the activations, channel-first (`[C, H, W]`, tract's layout on
/// x86) or channel-last (`[H, W, C]`, its layout on aarch64), either with a leading batch axis
/// of 1; the weights, `[C, 1, 3, 3]` channel-first or tap-major `[3, 3, C]` channel-last (so
/// each tap's channels are one vector load); the bias `[C]`.
///
/// In the int8 network the convolution computes in f32 between two casts; the node may absorb
/// them ([`fuse_depthwise_casts`]) and read and write int8, casting one plane (channel-first)
/// or a band of rows (channel-last) at a time in cache instead of passing whole f32 tensors
/// through memory.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct Depthwise3x3 {
    geometry: Geometry,
    /// `Clamp` bounds as bits, so the op is `Eq + Hash` as tract requires.
    clamp_bits: (u32, u32),
    /// Whether the activations carry the leading batch axis of 1.
    batch_axis: bool,
    channel_last: bool,
    /// The dequantising cast of an int8 input ([`Cast::Dequantize`]), if absorbed.
    input_cast: Option<Cast>,
    /// The quantising cast to an int8 output ([`Cast::Quantize`]), if absorbed.
    output_cast: Option<Cast>,
}

impl Depthwise3x3 {
    fn clamp(&self) -> Clamp {
        Clamp {
            lo: f32::from_bits(self.clamp_bits.0),
            hi: f32::from_bits(self.clamp_bits.1),
        }
    }

    fn input_type(&self) -> DatumType {
        match self.input_cast {
            Some(_) => i8::datum_type(),
            None => f32::datum_type(),
        }
    }

    fn output_type(&self) -> DatumType {
        match self.output_cast {
            Some(_) => i8::datum_type(),
            None => f32::datum_type(),
        }
    }

    /// The channel-first convolution between the absorbed casts, a few planes per call (each
    /// thread's share): each input plane dequantised into scratch, each output plane computed
    /// into scratch and quantised out, so the f32 planes stay in L1/L2.
    fn eval_cast_planes(
        &self,
        input: &Tensor,
        weights: &[f32],
        bias: &[f32],
    ) -> TractResult<Tensor> {
        let g = self.geometry;
        let (in_plane, out_plane) = (g.in_plane(), g.out_plane());
        ensure!(
            !self.channel_last && input.len() == g.channels * in_plane && out_plane > 0,
            "hfloc.Depthwise3x3 {g:?}: int8 ends on an input of {} values",
            input.len()
        );
        let (kernel, clamp) = (Kernel::best(), self.clamp());
        let input = input.try_as_plain_ram()?;
        // Input plane `c`, as f32: the tensor's own, or dequantised into `scratch`.
        let plane_in = |c: usize, scratch: &mut [f32]| -> TractResult<()> {
            if let Some(Cast::Dequantize { scale, zero_point }) = self.input_cast {
                let q = &input.as_slice::<i8>()?[c * in_plane..][..in_plane];
                Cast::run_dequantize(scale, zero_point, q, scratch);
            }
            Ok(())
        };
        let floats = match self.input_cast {
            Some(_) => &[][..],
            None => input.as_slice::<f32>()?,
        };
        let conv = |c: usize, scratch: &[f32], out: &mut [f32]| {
            let plane = if self.input_cast.is_some() {
                scratch
            } else {
                &floats[c * in_plane..][..in_plane]
            };
            kernel.run(&g, c, plane, weights, bias, clamp, out);
        };
        // SAFETY: every element is written below (each plane wholly, by one chunk).
        let mut output =
            unsafe { Tensor::uninitialized_dt(self.output_type(), &self.output_shape())? };
        let mut view = output.try_as_plain_ram_mut()?;
        let work = g.channels * out_plane * 9;
        let in_scratch = if self.input_cast.is_some() {
            in_plane
        } else {
            0
        };
        match self.output_cast {
            Some(Cast::Quantize { scale, zero_point }) => {
                let out = view.as_slice_mut::<i8>()?;
                tract_linalg::multithread::par_chunks_mut(
                    out,
                    out_plane,
                    work,
                    |first, planes| {
                        with_cast_planes(in_scratch, out_plane, |dequantised, computed| {
                            for (i, plane) in planes.chunks_exact_mut(out_plane).enumerate() {
                                plane_in(first + i, dequantised)?;
                                conv(first + i, dequantised, computed);
                                Cast::run_quantize(scale, zero_point, computed, plane);
                            }
                            Ok(())
                        })
                    },
                )?;
            }
            _ => {
                let out = view.as_slice_mut::<f32>()?;
                tract_linalg::multithread::par_chunks_mut(
                    out,
                    out_plane,
                    work,
                    |first, planes| {
                        with_cast_planes(in_scratch, 0, |dequantised, _| {
                            for (i, plane) in planes.chunks_exact_mut(out_plane).enumerate() {
                                plane_in(first + i, dequantised)?;
                                conv(first + i, dequantised, plane);
                            }
                            Ok(())
                        })
                    },
                )?;
            }
        }
        Ok(output)
    }

    /// The channel-last convolution between the absorbed casts, a band of output rows at a
    /// time (each thread's share in bands): the input rows a band reads dequantised into
    /// scratch, the band computed into scratch and quantised out.
    fn eval_cast_rows(&self, input: &Tensor, weights: &[f32], bias: &[f32]) -> TractResult<Tensor> {
        let g = self.geometry;
        let (in_row, out_row) = (g.in_w * g.channels, g.out_w() * g.channels);
        ensure!(
            self.channel_last && input.len() == g.channels * g.in_plane() && out_row > 0,
            "hfloc.Depthwise3x3 {g:?}: int8 ends on an input of {} values",
            input.len()
        );
        let (kernel, clamp) = (Kernel::best(), self.clamp());
        let input = input.try_as_plain_ram()?;
        let (floats, quantized) = match self.input_cast {
            Some(_) => (&[][..], input.as_slice::<i8>()?),
            None => (input.as_slice::<f32>()?, &[][..]),
        };
        let band_rows = (CAST_BAND_BYTES / (g.stride * in_row * 4).max(1)).max(1);
        let in_scratch = match self.input_cast {
            Some(_) => ((band_rows - 1) * g.stride + 3).min(g.in_h) * in_row,
            None => 0,
        };
        // Output rows `first..first + count` into `out`, the input rows they read dequantised
        // into `scratch` where the input is int8.
        let band = |first: usize, count: usize, scratch: &mut [f32], out: &mut [f32]| {
            let (top, end, pad_top) = kernel::band_rows(g.stride, g.in_h, first, first + count);
            let band = Geometry {
                in_h: end - top,
                pad_top,
                out_h: count,
                ..g
            };
            let rows = match self.input_cast {
                Some(Cast::Dequantize { scale, zero_point }) => {
                    let q = &quantized[top * in_row..end * in_row];
                    let rows = &mut scratch[..q.len()];
                    Cast::run_dequantize(scale, zero_point, q, rows);
                    &rows[..]
                }
                _ => &floats[top * in_row..end * in_row],
            };
            kernel.run_channel_last(&band, 0, rows, weights, bias, clamp, out);
        };
        // SAFETY: every element is written below (each row wholly, by one chunk).
        let mut output =
            unsafe { Tensor::uninitialized_dt(self.output_type(), &self.output_shape())? };
        let mut view = output.try_as_plain_ram_mut()?;
        let work = g.channels * g.out_plane() * 9;
        let bands = |rows: usize| {
            (0..rows)
                .step_by(band_rows)
                .map(move |r| (r, band_rows.min(rows - r)))
        };
        match self.output_cast {
            Some(Cast::Quantize { scale, zero_point }) => {
                let out = view.as_slice_mut::<i8>()?;
                tract_linalg::multithread::par_chunks_mut(out, out_row, work, |first, rows| {
                    with_cast_planes(in_scratch, band_rows * out_row, |dequantised, computed| {
                        for (r, count) in bands(rows.len() / out_row) {
                            let computed = &mut computed[..count * out_row];
                            band(first + r, count, dequantised, computed);
                            let out = &mut rows[r * out_row..][..count * out_row];
                            Cast::run_quantize(scale, zero_point, computed, out);
                        }
                    });
                    Ok(())
                })?;
            }
            _ => {
                let out = view.as_slice_mut::<f32>()?;
                tract_linalg::multithread::par_chunks_mut(out, out_row, work, |first, rows| {
                    with_cast_planes(in_scratch, 0, |dequantised, _| {
                        for (r, count) in bands(rows.len() / out_row) {
                            let out = &mut rows[r * out_row..][..count * out_row];
                            band(first + r, count, dequantised, out);
                        }
                    });
                    Ok(())
                })?;
            }
        }
        Ok(output)
    }

    fn output_shape(&self) -> TVec<usize> {
        let g = &self.geometry;
        let mut shape: TVec<usize> = if self.channel_last {
            tvec![g.out_h, g.out_w(), g.channels]
        } else {
            tvec![g.channels, g.out_h, g.out_w()]
        };
        if self.batch_axis {
            shape.insert(0, 1);
        }
        shape
    }
}

/// A channel-last band's dequantised input rows are at most about this many bytes (at least one
/// output row's), so they stay in L2 while the band's output rows read them.
const CAST_BAND_BYTES: usize = 128 << 10;

thread_local! {
    /// Each thread's f32 planes for [`Depthwise3x3::eval_cast_planes`] and the rows of
    /// [`Depthwise3x3::eval_cast_rows`] (input, output): grown
    /// to the largest plane once, then reused, so steady-state frames allocate nothing on any
    /// thread, tract's workers included.
    static CAST_PLANES: std::cell::RefCell<(Vec<f32>, Vec<f32>)> =
        const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
}

/// Runs `f` on this thread's cast planes, `input` and `output` values long.
fn with_cast_planes<R>(
    input: usize,
    output: usize,
    f: impl FnOnce(&mut [f32], &mut [f32]) -> R,
) -> R {
    CAST_PLANES.with_borrow_mut(|(a, b)| {
        if a.len() < input {
            a.resize(input, 0.0);
        }
        if b.len() < output {
            b.resize(output, 0.0);
        }
        f(&mut a[..input], &mut b[..output])
    })
}

impl Op for Depthwise3x3 {
    fn name(&self) -> StaticName {
        "hfloc.Depthwise3x3".into()
    }

    fn info(&self) -> TractResult<Vec<String>> {
        let c = self.clamp();
        Ok(vec![format!(
            "{:?}, {}, clamp [{}, {}], kernel {:?}, casts {:?} / {:?}",
            self.geometry,
            if self.channel_last {
                "channel-last"
            } else {
                "channel-first"
            },
            c.lo,
            c.hi,
            Kernel::best(),
            self.input_cast,
            self.output_cast
        )])
    }

    fn validation(&self) -> Validation {
        Validation::Rounding
    }

    op_as_typed_op!();
}

impl EvalOp for Depthwise3x3 {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let (input, weights, bias) = args_3!(inputs);
        let g = self.geometry;
        if self.input_cast.is_some() || self.output_cast.is_some() {
            let weights = weights.try_as_plain_ram()?;
            let bias = bias.try_as_plain_ram()?;
            let (weights, bias) = (weights.as_slice::<f32>()?, bias.as_slice::<f32>()?);
            ensure!(
                weights.len() == g.channels * 9 && bias.len() == g.channels,
                "hfloc.Depthwise3x3 {g:?}: {} weights, {} biases",
                weights.len(),
                bias.len()
            );
            let output = if self.channel_last {
                self.eval_cast_rows(&input, weights, bias)?
            } else {
                self.eval_cast_planes(&input, weights, bias)?
            };
            return Ok(tvec!(output.into_tvalue()));
        }
        let (input, weights, bias) = (
            input.try_as_plain_ram()?.as_slice::<f32>()?,
            weights.try_as_plain_ram()?.as_slice::<f32>()?,
            bias.try_as_plain_ram()?.as_slice::<f32>()?,
        );
        ensure!(
            input.len() == g.channels * g.in_plane()
                && weights.len() == g.channels * 9
                && bias.len() == g.channels,
            "hfloc.Depthwise3x3 {g:?}: inputs of {} / {} / {} values",
            input.len(),
            weights.len(),
            bias.len()
        );
        // SAFETY: every element is written below (each plane wholly, by one chunk).
        let mut output = unsafe { Tensor::uninitialized::<f32>(&self.output_shape())? };
        let out_plane = g.out_plane();
        if out_plane > 0 {
            let kernel = Kernel::best();
            let clamp = self.clamp();
            let mut view = output.try_as_plain_ram_mut()?;
            let out = view.as_slice_mut::<f32>()?;
            let work = out.len() * 9;
            if self.channel_last {
                let row = g.out_w() * g.channels;
                tract_linalg::multithread::par_chunks_mut(out, row, work, |first, rows| {
                    kernel.run_channel_last(&g, first, input, weights, bias, clamp, rows);
                    Ok(())
                })?;
                return Ok(tvec!(output.into_tvalue()));
            }
            tract_linalg::multithread::par_chunks_mut(out, out_plane, work, |first, planes| {
                let count = planes.len() / out_plane;
                let start = first * g.in_plane();
                kernel.run(
                    &g,
                    first,
                    &input[start..start + count * g.in_plane()],
                    weights,
                    bias,
                    clamp,
                    planes,
                );
                Ok(())
            })?;
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl TypedOp for Depthwise3x3 {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 3 && inputs[0].datum_type == self.input_type());
        Ok(tvec!(self.output_type().fact(self.output_shape())))
    }

    fn cost(&self, _inputs: &[&TypedFact]) -> TractResult<TVec<(Cost, TDim)>> {
        let g = &self.geometry;
        Ok(tvec!((
            Cost::FMA(f32::datum_type()),
            (g.channels * g.out_plane() * 9).to_dim()
        )))
    }

    as_op!();
}

/// The constant scalar on the other input of a binary node, if it is one.
fn constant_operand(model: &TypedModel, node: &TypedNode, from: OutletId) -> Option<f32> {
    let other = node.inputs.iter().find(|i| **i != from)?;
    let konst = model.outlet_fact(*other).ok()?.konst.clone()?;
    if konst.len() != 1 || konst.datum_type() != f32::datum_type() {
        return None;
    }
    konst
        .try_as_plain_ram()
        .ok()?
        .as_slice::<f32>()
        .ok()?
        .first()
        .copied()
}

/// The node that alone reads `outlet`, when `outlet` feeds nothing else (no model output
/// either): a node a rewrite may absorb or copy.
fn sole_consumer(model: &TypedModel, outlet: OutletId) -> Option<&TypedNode> {
    let successors = model.outlet_successors(outlet);
    if successors.len() != 1 || model.output_outlets().ok()?.contains(&outlet) {
        return None;
    }
    Some(model.node(successors[0].node))
}

/// The sole consumer of `outlet`, when it is a `Max` or `Min` against a constant.
fn single_clamp_successor<'m>(
    model: &'m TypedModel,
    outlet: OutletId,
    op_name: &str,
) -> Option<(&'m TypedNode, f32)> {
    let node = sole_consumer(model, outlet)?;
    let bin = node.op_as::<TypedBinOp>()?;
    if bin.0.name() != op_name {
        return None;
    }
    Some((node, constant_operand(model, node, outlet)?))
}

/// The stride (1 or 2) of a 3x3 undilated window padded by one pixel on every side: the
/// convolutions the kernels and the bands cover.
fn padded_3x3_stride(spec: &PoolSpec) -> Option<usize> {
    let padded_by_one =
        matches!(&spec.padding, PaddingSpec::Explicit(b, a) if b[..] == [1, 1] && a[..] == [1, 1]);
    let undilated = spec
        .dilations
        .as_ref()
        .is_none_or(|d| d.iter().all(|d| *d == 1));
    if spec.kernel_shape[..] != [3, 3] || !padded_by_one || !undilated {
        return None;
    }
    match spec.strides.as_deref() {
        None | Some([1, 1]) => Some(1),
        Some([2, 2]) => Some(2),
        _ => None,
    }
}

/// A depthwise 3x3 convolution this kernel covers, read off a `Conv` node.
struct Candidate {
    geometry: Geometry,
    batch_axis: bool,
    channel_last: bool,
    /// The `[C, 1, 3, 3]` weights.
    weights: Arc<Tensor>,
}

/// The [`Candidate`] a `Conv` node is, if it is one.
fn depthwise_candidate(model: &TypedModel, node: &TypedNode) -> Option<Candidate> {
    let conv = node.op_as::<Conv>()?;
    let channels = conv.pool_spec.input_channels;
    let stride = padded_3x3_stride(&conv.pool_spec)?;
    if conv.q_params.is_some()
        || conv.kernel_fmt != KernelFormat::OIHW
        || conv.group != channels
        || conv.pool_spec.output_channels != channels
        || node.inputs.len() != 3
    {
        return None;
    }
    let data_format = &conv.pool_spec.data_format;
    let (batch_axis, channel_last) = match data_format {
        DataFormat::NCHW => (true, false),
        DataFormat::CHW => (false, false),
        DataFormat::NHWC => (true, true),
        DataFormat::HWC => (false, true),
    };
    let input = model.outlet_fact(node.inputs[0]).ok()?;
    if input.datum_type != f32::datum_type() {
        return None;
    }
    let shape = input.shape.as_concrete()?;
    let (c, h, w) = match (batch_axis, channel_last, shape) {
        (true, false, [1, c, h, w]) | (false, false, [c, h, w]) => (*c, *h, *w),
        (true, true, [1, h, w, c]) | (false, true, [h, w, c]) => (*c, *h, *w),
        _ => return None,
    };
    let weights = model.outlet_fact(node.inputs[1]).ok()?.konst.clone()?;
    let bias = model.outlet_fact(node.inputs[2]).ok()?.konst.clone()?;
    let f32_const = |t: &Tensor, len: usize| t.datum_type() == f32::datum_type() && t.len() == len;
    if c != channels || h == 0 || w == 0 || !f32_const(&weights, c * 9) || !f32_const(&bias, c) {
        return None;
    }
    Some(Candidate {
        geometry: Geometry::padded(c, h, w, stride),
        batch_axis,
        channel_last,
        weights,
    })
}

/// `[C, 1, 3, 3]` weights as `[3, 3, C]`: tap-major, for the channel-last kernel.
fn tap_major(weights: &Tensor, channels: usize) -> TractResult<Tensor> {
    let w = weights.try_as_plain_ram()?.as_slice::<f32>()?;
    let taps: Vec<f32> = (0..9 * channels)
        .map(|i| w[(i % channels) * 9 + i / channels])
        .collect();
    Tensor::from_shape(&[3, 3, channels], &taps)
}

/// Replaces every depthwise 3x3 convolution of `model` (decluttered, not yet optimised) and the
/// clamp after it by one [`Depthwise3x3`]; returns how many it replaced.
pub fn fuse_depthwise(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(candidate) = depthwise_candidate(model, node) else {
            continue;
        };
        let (name, inputs) = (node.name.clone(), node.inputs.clone());
        let mut clamp = Clamp::NONE;
        let mut last = OutletId::new(id, 0);
        let mut absorbed = Vec::new();
        if let Some((max, lo)) = single_clamp_successor(model, last, "Max") {
            clamp.lo = lo;
            last = OutletId::new(max.id, 0);
            absorbed.push(max.name.clone());
            if let Some((min, hi)) = single_clamp_successor(model, last, "Min") {
                clamp.hi = hi;
                last = OutletId::new(min.id, 0);
                absorbed.push(min.name.clone());
            }
        }
        if clamp.lo > clamp.hi || clamp.lo.is_nan() || clamp.hi.is_nan() {
            continue;
        }
        let op = Depthwise3x3 {
            geometry: candidate.geometry,
            clamp_bits: (clamp.lo.to_bits(), clamp.hi.to_bits()),
            batch_axis: candidate.batch_axis,
            channel_last: candidate.channel_last,
            input_cast: None,
            output_cast: None,
        };
        let mut patch = TypedModelPatch::new(format!("fuse {name} with {absorbed:?}"));
        let mut taps = patch.taps(model, &inputs)?;
        if candidate.channel_last {
            let weights = tap_major(&candidate.weights, candidate.geometry.channels)?;
            taps[1] = patch.add_const(format!("{name}.taps_hwc"), weights)?;
        }
        let out = patch.wire_node(format!("{name}.hfloc_depthwise"), op, &taps)?;
        patch.shunt_outside(model, last, out[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}

/// Has every [`Depthwise3x3`] of `model` absorb the dequantising [`Cast`] before
/// it and the quantising one after it (run after [`fuse_casts`]): an int8 network's depthwise
/// convolutions then read and write int8. Returns how many nodes absorbed a cast. The
/// dequantising node stays where something else reads its output.
pub fn fuse_depthwise_casts(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(op) = node.op_as::<Depthwise3x3>() else {
            continue;
        };
        if op.input_cast.is_some() || op.output_cast.is_some() {
            continue;
        }
        let producer = model.node(node.inputs[0].node);
        let input_cast = producer
            .op_as::<Cast>()
            .filter(|c| matches!(c, Cast::Dequantize { .. }))
            .copied();
        let quantize = sole_consumer(model, OutletId::new(id, 0)).and_then(|n| {
            n.op_as::<Cast>()
                .filter(|c| matches!(c, Cast::Quantize { .. }))
                .map(|c| (n.id, *c))
        });
        if input_cast.is_none() && quantize.is_none() {
            continue;
        }
        let fused_op = Depthwise3x3 {
            input_cast,
            output_cast: quantize.map(|(_, c)| c),
            ..op.clone()
        };
        let name = node.name.clone();
        let mut inputs = node.inputs.clone();
        if input_cast.is_some() {
            inputs[0] = producer.inputs[0];
        }
        let last = OutletId::new(quantize.map_or(id, |(q, _)| q), 0);
        let mut patch = TypedModelPatch::new(format!("{name} with its int8 casts"));
        let taps = patch.taps(model, &inputs)?;
        let out = patch.wire_node(format!("{name}.int8"), fused_op, &taps)?;
        patch.shunt_outside(model, last, out[0])?;
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}

/// Bands of at most this many bytes of a block's expanded activations are computed at a time:
/// small enough to stay in a core's L2 cache, where the depthwise convolution then reads them.
pub const BAND_BYTES: usize = 1 << 20;

/// Blocks whose expanded activations are smaller than this stay whole.
const BANDED_ABOVE_BYTES: usize = 2 << 20;

/// A node that maps each row of its one data input to one row of its output: a 1x1
/// convolution (`EinSum` against constant 2-D weights, which may also move the axes: on aarch64
/// tract switches to channel-last inside the expansion) or a binary op against a constant that
/// is broadcast along the rows (a bias, a clamp bound). For the row axis `in_h` of its data
/// input, returns that input and the row axis of its output.
fn row_local(model: &TypedModel, node: &TypedNode, in_h: usize) -> Option<(OutletId, usize)> {
    let konst = |o: &OutletId| model.outlet_fact(*o).ok().and_then(|f| f.konst.clone());
    let data: Vec<&OutletId> = node.inputs.iter().filter(|o| konst(o).is_none()).collect();
    let [data] = data[..] else { return None };
    let consts = node.inputs.iter().filter_map(konst);
    if let Some(einsum) = node.op_as::<EinSum>() {
        // A 1x1 convolution: the rows pass straight through, the weights have no row axis.
        let slot = node.inputs.iter().position(|i| i == data)?;
        let rows = einsum.axes.axis((InOut::In(slot), in_h)).ok()?;
        let out_h = match rows.outputs.first().map(|o| &o[..]) {
            Some([out_h]) => *out_h,
            _ => return None,
        };
        let through = rows
            .inputs
            .iter()
            .enumerate()
            .all(|(i, a)| i == slot || a.is_empty());
        let weights_2d = consts.into_iter().all(|k| k.rank() == 2);
        return (through && weights_2d && node.inputs.len() == 2).then_some((*data, out_h));
    }
    if node.op_is::<TypedBinOp>() {
        let rank = model.outlet_fact(*data).ok()?.rank();
        let out_rank = model.outlet_fact(OutletId::new(node.id, 0)).ok()?.rank();
        let broadcast_along_rows = consts.into_iter().all(|k| {
            // Constants align to the data's trailing axes.
            let axis = (in_h + k.rank()).checked_sub(rank);
            axis.is_none_or(|a| k.shape()[a] == 1)
        });
        // The output aligns to the data's trailing axes too.
        let out_h = (in_h + out_rank).checked_sub(rank)?;
        return broadcast_along_rows.then_some((*data, out_h));
    }
    None
}

/// The data input of row-local `node` and that input's row axis, for the row axis `out_h` of
/// the node's output.
fn row_local_input(
    model: &TypedModel,
    node: &TypedNode,
    out_h: usize,
) -> Option<(OutletId, usize)> {
    let rank = node
        .inputs
        .iter()
        .filter_map(|o| model.outlet_fact(*o).ok())
        .map(|f| f.rank())
        .max()?;
    (0..rank).find_map(|in_h| {
        row_local(model, node, in_h)
            .filter(|&(_, o)| o == out_h)
            .map(|(data, _)| (data, in_h))
    })
}

/// The single successor of `outlet` and its output's row axis, if it is row-local for the row
/// axis `h_axis` of `outlet` and `outlet` feeds nothing else.
fn single_row_local_successor(
    model: &TypedModel,
    outlet: OutletId,
    h_axis: usize,
) -> Option<(usize, usize)> {
    let node = sole_consumer(model, outlet)?;
    match row_local(model, node, h_axis) {
        Some((data, out_h)) if data == outlet => Some((node.id, out_h)),
        _ => None,
    }
}

/// One MobileNetV2 block around a fused depthwise node: the row-local nodes that expand its
/// input (1x1 conv, bias, clamp), the depthwise node, and the row-local nodes that project
/// its output.
struct Block {
    /// Data input of the first expanding node (of `strided` where there is one).
    input: OutletId,
    /// The row axis of `input`.
    in_h_axis: usize,
    /// A full 3x3 convolution before the expansion (the network's stem), banded with its own
    /// halo of input rows.
    strided: Option<StridedConv>,
    expand: Vec<usize>,
    depthwise: usize,
    project: Vec<usize>,
    /// The row axis of the block's output.
    out_h_axis: usize,
}

fn block_around(model: &TypedModel, depthwise: usize, h_axis: usize) -> Option<Block> {
    let mut expand = Vec::new();
    let mut input = model.node(depthwise).inputs[0];
    let mut in_h_axis = h_axis;
    loop {
        let producer = model.node(input.node);
        let single_use = sole_consumer(model, input).is_some();
        let same_rank = |o: OutletId| model.outlet_fact(o).map(|f| f.rank()).ok();
        match row_local_input(model, producer, in_h_axis) {
            Some((data, data_h)) if single_use && same_rank(data) == same_rank(input) => {
                expand.insert(0, producer.id);
                input = data;
                in_h_axis = data_h;
                // The expansion starts at its 1x1 convolution; what feeds it is the previous
                // block's.
                if producer.op_is::<EinSum>() {
                    break;
                }
            }
            _ => break,
        }
    }
    let mut strided = None;
    if !expand.iter().any(|id| model.node(*id).op_is::<EinSum>()) {
        let conv = strided_conv(model, input, in_h_axis)?;
        input = model.node(conv.node).inputs[0];
        strided = Some(conv);
    }
    let mut project = Vec::new();
    let mut last = OutletId::new(depthwise, 0);
    // The projection may move the row axis (`NIHW,OI->OHW` drops the batch axis; on aarch64
    // it goes back to channel-first): it is followed through each node.
    let mut out_h_axis = h_axis;
    while let Some((next, axis)) = single_row_local_successor(model, last, out_h_axis) {
        let next_out = OutletId::new(next, 0);
        // The next block's expansion is row-local too: the projection ends before a second
        // 1x1 convolution.
        let second_conv = model.node(next).op_is::<EinSum>()
            && project.iter().any(|id| model.node(*id).op_is::<EinSum>());
        let rows = |o: OutletId, axis: usize| {
            let fact = model.outlet_fact(o).ok()?;
            fact.shape.as_concrete()?.get(axis).copied()
        };
        let next_rows = rows(next_out, axis);
        if second_conv || next_rows.is_none() || next_rows != rows(last, out_h_axis) {
            break;
        }
        project.push(next);
        out_h_axis = axis;
        last = next_out;
    }
    Some(Block {
        input,
        in_h_axis,
        strided,
        expand,
        depthwise,
        project,
        out_h_axis,
    })
}

/// A full (one-group) 3x3 convolution padded by one on every side, whose rows a band
/// recomputes from the rows of its input it covers.
struct StridedConv {
    node: usize,
    stride: usize,
    in_h: usize,
}

/// The convolution producing `outlet`, if it is a [`StridedConv`] that feeds nothing else.
fn strided_conv(model: &TypedModel, outlet: OutletId, h_axis: usize) -> Option<StridedConv> {
    let node = model.node(outlet.node);
    let conv = node.op_as::<Conv>()?;
    let stride = padded_3x3_stride(&conv.pool_spec)?;
    let plain = conv.group == 1
        && conv.q_params.is_none()
        && sole_consumer(model, outlet).is_some()
        && node.inputs[1..]
            .iter()
            .all(|i| model.outlet_fact(*i).is_ok_and(|f| f.konst.is_some()));
    let input = model.outlet_fact(node.inputs[0]).ok()?;
    let output = model.outlet_fact(outlet).ok()?;
    // The same data layout on both sides, so the band's row axis is the same axis.
    if !plain || input.rank() != output.rank() {
        return None;
    }
    let in_h = input.shape.as_concrete()?.get(h_axis).copied()?;
    Some(StridedConv {
        node: node.id,
        stride,
        in_h,
    })
}

/// Computes each large MobileNetV2 block (1x1 expansion, fused depthwise, 1x1 projection) in
/// bands of rows, so that the expanded activations, six times the block's input, never exist
/// for the whole image at once: the largest tensor of the student at 640x480 is layer 2's
/// expansion, 29.5 MB, and the depthwise convolution reading it from memory ran at a fraction
/// of its speed from cache. Each band slices the rows it needs (one more above and below for
/// the 3x3 kernel, recomputed by both neighbours) and the bands' projected outputs are
/// concatenated. Returns how many blocks it banded.
///
/// For one inference thread: a band's products are too small for tract to share between
/// threads, so with two threads the banded student ran 8-15 % slower than whole tensors
/// (BENCHMARKS.md), and [`crate::Model::load`] leaves several-thread models unbanded.
///
/// The row axis is followed through every node of a block: on aarch64 tract's decluttering
/// moves to channel-last inside each expansion's 1x1 convolution and back in its projection.
pub fn band_blocks(model: &mut TypedModel) -> TractResult<usize> {
    let mut banded = 0;
    for id in model.eval_order()? {
        let Some(op) = model.node(id).op_as::<Depthwise3x3>().cloned() else {
            continue;
        };
        let h_axis = usize::from(op.batch_axis) + usize::from(!op.channel_last);
        let Some(block) = block_around(model, id, h_axis) else {
            continue;
        };
        let g = op.geometry;
        let expanded_row = g.channels * g.in_w * 4;
        if expanded_row * g.in_h <= BANDED_ABOVE_BYTES {
            continue;
        }
        let rows_per_band = (BAND_BYTES / (expanded_row * g.stride)).max(1);
        let name = model.node(id).name.clone();
        let last = OutletId::new(*block.project.last().unwrap_or(&block.depthwise), 0);
        let mut patch = TypedModelPatch::new(format!("band {name}"));
        let input = patch.tap_model(model, block.input)?;
        // Every band reads the same constants: tap each once.
        let mut taps = HashMap::new();
        let mut bands = TVec::new();
        let mut a = 0;
        while a < g.out_h {
            let b = (a + rows_per_band).min(g.out_h);
            let (first, end, pad_top) = kernel::band_rows(g.stride, g.in_h, a, b);
            let tag = format!("{name}.band{a}");
            let mut wire = match &block.strided {
                None => patch.wire_node(
                    format!("{tag}.rows"),
                    Slice::new(block.in_h_axis, first, end),
                    &[input],
                )?[0],
                Some(conv) => {
                    // Rows [first, end) of the convolution's output, from its own input rows.
                    let (conv_first, conv_end, conv_top) =
                        kernel::band_rows(conv.stride, conv.in_h, first, end);
                    let bottom = (conv.stride * (end - 1) + 2).saturating_sub(conv.in_h);
                    let node = model.node(conv.node);
                    let mut op = node
                        .op_as::<Conv>()
                        .cloned()
                        .ok_or_else(|| format_err!("{} is no longer a Conv", node.name))?;
                    op.pool_spec.padding =
                        PaddingSpec::Explicit(tvec![conv_top, 1], tvec![bottom, 1]);
                    let rows = patch.wire_node(
                        format!("{tag}.rows"),
                        Slice::new(block.in_h_axis, conv_first, conv_end),
                        &[input],
                    )?[0];
                    let mut inputs = tvec![rows];
                    for konst in &node.inputs[1..] {
                        inputs.push(tap_once(&mut patch, &mut taps, model, *konst)?);
                    }
                    patch.wire_node(format!("{tag}.conv"), op, &inputs)?[0]
                }
            };
            for node_id in &block.expand {
                wire = rewire_row_local(&mut patch, &mut taps, model, *node_id, wire, &tag)?;
            }
            let band_op = Depthwise3x3 {
                geometry: Geometry {
                    in_h: end - first,
                    pad_top,
                    out_h: b - a,
                    ..g
                },
                ..op.clone()
            };
            let node = model.node(id);
            let weights = tap_once(&mut patch, &mut taps, model, node.inputs[1])?;
            let bias = tap_once(&mut patch, &mut taps, model, node.inputs[2])?;
            wire = patch.wire_node(format!("{tag}.depthwise"), band_op, &[wire, weights, bias])?[0];
            for node_id in &block.project {
                wire = rewire_row_local(&mut patch, &mut taps, model, *node_id, wire, &tag)?;
            }
            bands.push(wire);
            a = b;
        }
        let out = patch.wire_node(
            format!("{name}.bands"),
            TypedConcat {
                axis: block.out_h_axis,
            },
            &bands,
        )?;
        patch.shunt_outside(model, last, out[0])?;
        patch.apply(model)?;
        banded += 1;
    }
    Ok(banded)
}

/// `outlet` of `model` as a source of `patch`, tapped on first use.
fn tap_once(
    patch: &mut TypedModelPatch,
    taps: &mut HashMap<OutletId, OutletId>,
    model: &TypedModel,
    outlet: OutletId,
) -> TractResult<OutletId> {
    if let Some(tapped) = taps.get(&outlet) {
        return Ok(*tapped);
    }
    let tapped = patch.tap_model(model, outlet)?;
    taps.insert(outlet, tapped);
    Ok(tapped)
}

/// Wires a copy of row-local node `node_id` into `patch`, its data input replaced by `data`
/// and its constants tapped from `model`.
fn rewire_row_local(
    patch: &mut TypedModelPatch,
    taps: &mut HashMap<OutletId, OutletId>,
    model: &TypedModel,
    node_id: usize,
    data: OutletId,
    tag: &str,
) -> TractResult<OutletId> {
    let node = model.node(node_id);
    let mut inputs = TVec::new();
    for input in &node.inputs {
        let is_const = model.outlet_fact(*input)?.konst.is_some();
        inputs.push(if is_const {
            tap_once(patch, taps, model, *input)?
        } else {
            data
        });
    }
    let short = node.name.rsplit('/').next().unwrap_or(&node.name);
    Ok(patch.wire_node(format!("{tag}.{short}.{node_id}"), node.op.clone(), &inputs)?[0])
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

    use super::*;

    /// A channel-last depthwise convolution with its int8 casts absorbed, computed a band of
    /// rows at a time, gives what the casts and the convolution give one after the other on
    /// the whole image, bit for bit, at both strides, with an int8 or an f32 output. (On x86
    /// tract's graphs are channel-first; this is aarch64's path, checked on every machine.)
    #[test]
    fn channel_last_depthwise_with_casts_in_bands_matches_the_casts_then_the_convolution() {
        let (channels, in_h, in_w) = (24, 37, 50);
        let values = |n: usize, seed: u32| -> Vec<f32> {
            (0..n as u32)
                .map(|i| ((i.wrapping_mul(2654435761) ^ seed) % 1000) as f32 / 500.0 - 1.0)
                .collect()
        };
        let quantized: Vec<i8> = values(in_h * in_w * channels, 7)
            .iter()
            .map(|v| (v * 127.0) as i8)
            .collect();
        let taps = values(9 * channels, 11);
        let bias = values(channels, 13);
        let (dequantize, quantize) = (
            Cast::Dequantize {
                scale: 0.021,
                zero_point: -3,
            },
            Cast::Quantize {
                scale: 1.0 / 0.047,
                zero_point: -128,
            },
        );
        let clamp = Clamp { lo: 0.0, hi: 6.0 };
        for stride in [1, 2] {
            let geometry = Geometry::padded(channels, in_h, in_w, stride);
            // The reference: the whole image dequantised, convolved, quantised.
            let mut floats = vec![0.0f32; quantized.len()];
            let Cast::Dequantize { scale, zero_point } = dequantize else {
                unreachable!()
            };
            Cast::run_dequantize(scale, zero_point, &quantized, &mut floats);
            let mut convolved = vec![0.0f32; geometry.out_plane() * channels];
            Kernel::best().run_channel_last(
                &geometry,
                0,
                &floats,
                &taps,
                &bias,
                clamp,
                &mut convolved,
            );
            let Cast::Quantize { scale, zero_point } = quantize else {
                unreachable!()
            };
            let mut want = vec![0i8; convolved.len()];
            Cast::run_quantize(scale, zero_point, &convolved, &mut want);
            let input = Tensor::from_shape(&[in_h, in_w, channels], &quantized).unwrap();
            for output_cast in [Some(quantize), None] {
                let op = Depthwise3x3 {
                    geometry,
                    clamp_bits: (clamp.lo.to_bits(), clamp.hi.to_bits()),
                    batch_axis: false,
                    channel_last: true,
                    input_cast: Some(dequantize),
                    output_cast,
                };
                let got = op.eval_cast_rows(&input, &taps, &bias).unwrap();
                let got = got.try_as_plain_ram().unwrap();
                if output_cast.is_some() {
                    assert_eq!(got.as_slice::<i8>().unwrap(), &want[..], "stride {stride}");
                } else {
                    let got = got.as_slice::<f32>().unwrap();
                    let same = got
                        .iter()
                        .zip(&convolved)
                        .all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(same, "stride {stride}, f32 output");
                }
            }
        }
    }
}
