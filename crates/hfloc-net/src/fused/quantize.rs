//! hfloc's int8 casts: tract's `QuantizeLinearI8` (f32 to int8) and `DequantizeLinearF32`
//! (int8 to f32) as one operator, [`Cast`], on vector instructions.
//!
//! tract evaluates both one scalar at a time, and its rounding (`round_ties_to_even`, bit
//! arithmetic with a branch) keeps the compiler from vectorising the loop: once [`super::QConv`]
//! ran the convolutions, the 27 quantising casts of the int8 network cost a quarter of its frame
//! (BENCHMARKS.md). [`Cast`] computes the same values, bit for bit, with the CPU's own rounding
//! instruction, sixteen values per instruction where AVX-512 is present (eight with AVX2, four
//! on aarch64's NEON); and
//! [`super::Depthwise3x3`] absorbs the casts around it ([`super::fuse_depthwise_casts`]).

use tract_onnx::prelude::*;
use tract_onnx::tract_core::internal::*;
use tract_onnx::tract_core::ops::element_wise::ElementWiseOp;
use tract_onnx::tract_core::ops::quant::{DequantizeLinearF32, QuantizeLinearI8};
use tract_onnx::tract_core::{as_op, op_as_typed_op, op_out_of_plan};

/// The cast, with tract's parameters. `scale` is what tract's op holds: the reciprocal of the
/// ONNX scale when quantising, the scale itself when dequantising.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Cast {
    /// `saturate_i8(round_ties_even(x * scale) + zero_point)`; NaN becomes the zero point. As
    /// tract's wherever its own arithmetic does not overflow (`|x * scale|` below 2^31).
    Quantize { scale: f32, zero_point: i8 },
    /// `(q - zero_point) * scale`.
    Dequantize { scale: f32, zero_point: i8 },
}

impl Eq for Cast {}

impl std::hash::Hash for Cast {
    fn hash<H: std::hash::Hasher>(&self, state: &mut H) {
        let (tag, scale, zero) = match *self {
            Cast::Quantize { scale, zero_point } => (0u8, scale, zero_point),
            Cast::Dequantize { scale, zero_point } => (1u8, scale, zero_point),
        };
        (tag, scale.to_bits(), zero).hash(state);
    }
}

/// One value quantised: the portable loop, and the tail of the vector one.
#[inline(always)]
fn quantize(x: f32, scale: f32, zero_point: f32) -> i8 {
    let rounded = (x * scale).round_ties_even();
    // tract casts NaN to 0 before adding the zero point; `as i8` alone would drop the zero
    // point too.
    let rounded = if rounded.is_nan() { 0.0 } else { rounded };
    // Exact: `rounded` is an integer and the zero point a small one, so the sum is exact below
    // 2^24, and beyond it saturates the same way either side of the addition.
    (rounded + zero_point).clamp(i8::MIN as f32, i8::MAX as f32) as i8
}

#[inline(always)]
fn quantize_slice(xs: &[f32], scale: f32, zero_point: i8, out: &mut [i8]) {
    let zero = zero_point as f32;
    for (x, y) in xs.iter().zip(out) {
        *y = quantize(*x, scale, zero);
    }
}

#[inline(always)]
fn dequantize_slice(qs: &[i8], scale: f32, zero_point: i8, out: &mut [f32]) {
    let zero = zero_point as i32;
    for (q, y) in qs.iter().zip(out) {
        *y = (*q as i32 - zero) as f32 * scale;
    }
}

/// The casts on AVX-512, 16 values per instruction. Quantising is written out: the compiler
/// leaves the portable loop scalar (the saturating float-to-int8 conversion), at 1.4 G values
/// per second against 11 for the vectorised dequantising loop (`cargo bench --bench int8`).
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    /// # Safety
    /// The CPU has AVX-512 F, BW and VL.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn quantize_slice(xs: &[f32], scale: f32, zero_point: i8, out: &mut [i8]) {
        let len = xs.len().min(out.len());
        let (scale_v, zero_v) = (_mm512_set1_ps(scale), _mm512_set1_ps(zero_point as f32));
        let (lo, hi) = (
            _mm512_set1_ps(i8::MIN as f32),
            _mm512_set1_ps(i8::MAX as f32),
        );
        let whole = len / 16 * 16;
        for i in (0..whole).step_by(16) {
            // SAFETY: `i + 16 <= len` for both slices.
            unsafe {
                let x = _mm512_loadu_ps(xs.as_ptr().add(i));
                let rounded = _mm512_roundscale_ps::<
                    { _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC },
                >(_mm512_mul_ps(x, scale_v));
                // NaN to 0, as the portable loop; then the zero point and the saturation in
                // f32 (exact, see `quantize`), so the conversion below is exact.
                let ordered = _mm512_cmp_ps_mask::<_CMP_ORD_Q>(rounded, rounded);
                let rounded = _mm512_maskz_mov_ps(ordered, rounded);
                let clamped = _mm512_min_ps(_mm512_max_ps(_mm512_add_ps(rounded, zero_v), lo), hi);
                let bytes = _mm512_cvtepi32_epi8(_mm512_cvtps_epi32(clamped));
                _mm_storeu_si128(out.as_mut_ptr().add(i).cast(), bytes);
            }
        }
        super::quantize_slice(&xs[whole..len], scale, zero_point, &mut out[whole..len]);
    }

    /// # Safety
    /// The CPU has AVX-512 F, BW and VL.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn dequantize_slice(qs: &[i8], scale: f32, zero_point: i8, out: &mut [f32]) {
        super::dequantize_slice(qs, scale, zero_point, out);
    }

    pub(super) fn available() -> bool {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vl")
    }
}

/// The casts on AVX2, 8 values per instruction, for x86_64 CPUs without AVX-512: the same
/// steps as [`avx512`], with the int8 narrowing done by two saturating packs.
#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    /// # Safety
    /// The CPU has AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn quantize_slice(xs: &[f32], scale: f32, zero_point: i8, out: &mut [i8]) {
        let len = xs.len().min(out.len());
        let (scale_v, zero_v) = (_mm256_set1_ps(scale), _mm256_set1_ps(zero_point as f32));
        let (lo, hi) = (
            _mm256_set1_ps(i8::MIN as f32),
            _mm256_set1_ps(i8::MAX as f32),
        );
        let eight = |x: __m256| {
            let rounded = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
                _mm256_mul_ps(x, scale_v),
            );
            // NaN to 0, then the zero point and the saturation in f32, as the AVX-512 loop.
            let ordered = _mm256_cmp_ps::<_CMP_ORD_Q>(rounded, rounded);
            let rounded = _mm256_and_ps(ordered, rounded);
            _mm256_cvtps_epi32(_mm256_min_ps(
                _mm256_max_ps(_mm256_add_ps(rounded, zero_v), lo),
                hi,
            ))
        };
        let whole = len / 16 * 16;
        for i in (0..whole).step_by(16) {
            // SAFETY: `i + 16 <= len` for both slices.
            unsafe {
                let low = eight(_mm256_loadu_ps(xs.as_ptr().add(i)));
                let high = eight(_mm256_loadu_ps(xs.as_ptr().add(i + 8)));
                // Exact packs (the values are int8 already); the permute undoes the first
                // pack's lane interleaving.
                let words =
                    _mm256_permute4x64_epi64::<0b11_01_10_00>(_mm256_packs_epi32(low, high));
                let bytes = _mm_packs_epi16(
                    _mm256_castsi256_si128(words),
                    _mm256_extracti128_si256::<1>(words),
                );
                _mm_storeu_si128(out.as_mut_ptr().add(i).cast(), bytes);
            }
        }
        super::quantize_slice(&xs[whole..len], scale, zero_point, &mut out[whole..len]);
    }

    /// # Safety
    /// The CPU has AVX2.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn dequantize_slice(qs: &[i8], scale: f32, zero_point: i8, out: &mut [f32]) {
        super::dequantize_slice(qs, scale, zero_point, out);
    }

    pub(super) fn available() -> bool {
        std::arch::is_x86_feature_detected!("avx2")
    }
}

/// The quantising cast on NEON, which every aarch64 has, four values per instruction: the same
/// steps as [`avx512`], with the int8 narrowing done by two saturating narrows. (The portable
/// dequantising loop is vectorised by the compiler already.)
#[cfg(target_arch = "aarch64")]
mod neon {
    use std::arch::aarch64::*;

    #[target_feature(enable = "neon")]
    pub(super) fn quantize_slice(xs: &[f32], scale: f32, zero_point: i8, out: &mut [i8]) {
        let len = xs.len().min(out.len());
        let (scale_v, zero_v) = (vdupq_n_f32(scale), vdupq_n_f32(zero_point as f32));
        let (lo, hi) = (vdupq_n_f32(i8::MIN as f32), vdupq_n_f32(i8::MAX as f32));
        let four = |x: float32x4_t| {
            // `frintn`: to nearest, ties to even.
            let rounded = vrndnq_f32(vmulq_f32(x, scale_v));
            // NaN to 0, then the zero point and the saturation in f32, as the AVX-512 loop; the
            // conversion is then exact.
            let ordered = vceqq_f32(rounded, rounded);
            let rounded = vreinterpretq_f32_u32(vandq_u32(ordered, vreinterpretq_u32_f32(rounded)));
            vcvtq_s32_f32(vminq_f32(vmaxq_f32(vaddq_f32(rounded, zero_v), lo), hi))
        };
        let whole = len / 16 * 16;
        for i in (0..whole).step_by(16) {
            // SAFETY: `i + 16 <= len` for both slices.
            unsafe {
                let x = xs.as_ptr().add(i);
                let [a, b, c, d] = [0, 4, 8, 12].map(|j| four(vld1q_f32(x.add(j))));
                let words = [
                    vcombine_s16(vqmovn_s32(a), vqmovn_s32(b)),
                    vcombine_s16(vqmovn_s32(c), vqmovn_s32(d)),
                ];
                let bytes = vcombine_s8(vqmovn_s16(words[0]), vqmovn_s16(words[1]));
                vst1q_s8(out.as_mut_ptr().add(i), bytes);
            }
        }
        super::quantize_slice(&xs[whole..len], scale, zero_point, &mut out[whole..len]);
    }
}

impl Cast {
    /// Casts `input` into `out` (equal lengths), on the widest vectors the CPU has.
    pub fn run_quantize(scale: f32, zero_point: i8, input: &[f32], out: &mut [i8]) {
        #[cfg(target_arch = "x86_64")]
        if avx512::available() {
            // SAFETY: the CPU has the features the function is compiled for (checked above).
            unsafe { avx512::quantize_slice(input, scale, zero_point, out) };
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if avx2::available() {
            // SAFETY: the CPU has the features the function is compiled for (checked above).
            unsafe { avx2::quantize_slice(input, scale, zero_point, out) };
            return;
        }
        // SAFETY: NEON is part of the aarch64 baseline.
        #[cfg(target_arch = "aarch64")]
        return unsafe { neon::quantize_slice(input, scale, zero_point, out) };
        #[cfg(not(target_arch = "aarch64"))]
        quantize_slice(input, scale, zero_point, out);
    }

    /// Casts `input` into `out` (equal lengths), on the widest vectors the CPU has.
    pub fn run_dequantize(scale: f32, zero_point: i8, input: &[i8], out: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if avx512::available() {
            // SAFETY: the CPU has the features the function is compiled for (checked above).
            unsafe { avx512::dequantize_slice(input, scale, zero_point, out) };
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if avx2::available() {
            // SAFETY: the CPU has the features the function is compiled for (checked above).
            unsafe { avx2::dequantize_slice(input, scale, zero_point, out) };
            return;
        }
        dequantize_slice(input, scale, zero_point, out);
    }

    fn input_type(&self) -> DatumType {
        match self {
            Cast::Quantize { .. } => f32::datum_type(),
            Cast::Dequantize { .. } => i8::datum_type(),
        }
    }

    fn output_type(&self) -> DatumType {
        match self {
            Cast::Quantize { .. } => i8::datum_type(),
            Cast::Dequantize { .. } => f32::datum_type(),
        }
    }

    /// The cast a tract node computes, where it is one [`Cast`] covers.
    fn of_node(model: &TypedModel, node: &TypedNode) -> Option<Cast> {
        let input = model.outlet_fact(*node.inputs.first()?).ok()?.datum_type;
        if let Some(op) = node.op_as::<ElementWiseOp>() {
            let q = op.0.downcast_ref::<QuantizeLinearI8>()?;
            return (input == f32::datum_type()).then_some(Cast::Quantize {
                scale: q.scale,
                zero_point: q.zero_point,
            });
        }
        let dq = node.op_as::<DequantizeLinearF32>()?;
        let zero_point = i8::try_from(dq.zero_point).ok()?;
        (input == i8::datum_type()).then_some(Cast::Dequantize {
            scale: dq.scale,
            zero_point,
        })
    }
}

impl Op for Cast {
    fn name(&self) -> StaticName {
        match self {
            Cast::Quantize { .. } => "hfloc.QuantizeI8".into(),
            Cast::Dequantize { .. } => "hfloc.DequantizeI8".into(),
        }
    }

    fn info(&self) -> TractResult<Vec<String>> {
        Ok(vec![format!("{self:?}")])
    }

    fn validation(&self) -> Validation {
        Validation::Accurate
    }

    op_as_typed_op!();
}

impl EvalOp for Cast {
    op_out_of_plan!();

    fn eval(&self, _ctx: &EvalContext, inputs: TVec<TValue>) -> TractResult<TVec<TValue>> {
        let input = args_1!(inputs);
        ensure!(
            input.datum_type() == self.input_type(),
            "{}: input of {:?}",
            self.name(),
            input.datum_type()
        );
        // SAFETY: every element is written below, each chunk by one call (tract's threads, when
        // it runs several, split the tensor as they split its own element-wise operators).
        let mut output = unsafe { Tensor::uninitialized_dt(self.output_type(), input.shape())? };
        let mut view = output.try_as_plain_ram_mut()?;
        let plain = input.try_as_plain_ram()?;
        let len = input.len();
        match *self {
            Cast::Quantize { scale, zero_point } => {
                let xs = plain.as_slice::<f32>()?;
                let out = view.as_slice_mut::<i8>()?;
                tract_linalg::multithread::par_chunks_mut(out, 1, len, |first, chunk| {
                    Cast::run_quantize(scale, zero_point, &xs[first..][..chunk.len()], chunk);
                    Ok(())
                })?;
            }
            Cast::Dequantize { scale, zero_point } => {
                let qs = plain.as_slice::<i8>()?;
                let out = view.as_slice_mut::<f32>()?;
                tract_linalg::multithread::par_chunks_mut(out, 1, len, |first, chunk| {
                    Cast::run_dequantize(scale, zero_point, &qs[first..][..chunk.len()], chunk);
                    Ok(())
                })?;
            }
        }
        Ok(tvec!(output.into_tvalue()))
    }
}

impl TypedOp for Cast {
    fn output_facts(&self, inputs: &[&TypedFact]) -> TractResult<TVec<TypedFact>> {
        ensure!(inputs.len() == 1 && inputs[0].datum_type == self.input_type());
        Ok(tvec!(self.output_type().fact(inputs[0].shape.clone())))
    }

    fn axes_mapping(
        &self,
        inputs: &[&TypedFact],
        outputs: &[&TypedFact],
    ) -> TractResult<AxesMapping> {
        AxesMapping::natural(inputs, outputs)
    }

    fn change_axes(
        &self,
        model: &TypedModel,
        node: &TypedNode,
        _io: InOut,
        change: &AxisOp,
    ) -> TractResult<Option<AxisChangeConsequence>> {
        Ok(Some(AxisChangeConsequence::new(model, node, None, change)))
    }

    as_op!();
}

/// Replaces every int8 cast of `model` (decluttered) that [`Cast`] covers by one; returns how
/// many it replaced.
pub fn fuse_casts(model: &mut TypedModel) -> TractResult<usize> {
    let mut fused = 0;
    for id in model.eval_order()? {
        let node = model.node(id);
        let Some(cast) = Cast::of_node(model, node) else {
            continue;
        };
        let name = node.name.clone();
        let patch = TypedModelPatch::replace_single_op(model, node, &node.inputs, cast)?
            .with_context(format!("hfloc int8 cast {name}"));
        patch.apply(model)?;
        fused += 1;
    }
    Ok(fused)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tract_onnx::tract_core::ops::quant::quantize_linear_f32_i8;

    /// Values around every rounding tie, the saturation bounds and the specials.
    fn awkward_values() -> Vec<f32> {
        let mut values: Vec<f32> = (-600..=600).map(|i| i as f32 * 0.25).collect();
        values.extend((-300..=300).map(|i| i as f32 * 0.5 + 0.5f32.next_up()));
        values.extend([
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            f32::MIN,
            1e9,
            -1e9,
            16_777_217.0,
            -0.0,
            f32::MIN_POSITIVE,
        ]);
        values
    }

    #[test]
    fn quantize_matches_tract_bit_for_bit_on_ties_saturation_and_specials() {
        let xs = awkward_values();
        type Quantize = fn(f32, i8, &[f32], &mut [i8]);
        #[allow(unused_mut)] // no second vector implementation outside x86_64
        let mut implementations: Vec<(&str, Quantize)> = vec![
            ("portable", |s, z, x, o| quantize_slice(x, s, z, o)),
            ("best", Cast::run_quantize),
        ];
        #[cfg(target_arch = "x86_64")]
        if avx2::available() {
            // SAFETY: the CPU has AVX2 (checked).
            implementations.push(("avx2", |s, z, x, o| unsafe {
                avx2::quantize_slice(x, s, z, o)
            }));
        }
        let check = |scale: f32, zero_point: i8, xs: &[f32]| {
            for (name, quantize) in &implementations {
                let mut vector = vec![0i8; xs.len()];
                quantize(scale, zero_point, xs, &mut vector);
                for (x, got) in xs.iter().zip(&vector) {
                    let want = quantize_linear_f32_i8(*x, scale, zero_point as i32);
                    assert_eq!(
                        *got, want,
                        "{name}: x {x}, scale {scale}, zero point {zero_point}"
                    );
                }
            }
        };
        // The specials and the huge values with a zero point of 0: past 2^31 tract's own
        // `as i32 + zero_point` overflows, and no cast defines what it should give then.
        for scale in [1.0, 3.0, 0.37, 21.3] {
            check(scale, 0, &xs);
        }
        for (scale, zero_point) in [(1.0, -128i8), (3.0, -7), (0.37, 1), (0.8, 57), (21.3, 127)] {
            let bounded: Vec<f32> = xs
                .iter()
                .copied()
                .filter(|x| (x * scale).abs() < 1e9)
                .collect();
            check(scale, zero_point, &bounded);
        }
    }

    /// A model of `QuantizeLinearI8` then `DequantizeLinearF32`, run as it is and with
    /// [`fuse_casts`] applied.
    fn quantize_dequantize_outputs(xs: &[f32], fuse: bool) -> (usize, Vec<f32>) {
        let mut model = TypedModel::default();
        let source = model
            .add_source("x", f32::fact([xs.len()]))
            .expect("source");
        let q = ElementWiseOp(
            Box::new(QuantizeLinearI8 {
                scale: 1.0 / 0.037,
                zero_point: -5,
            }),
            None,
        );
        let q = model.wire_node("q", q, &[source]).expect("q");
        let dq = DequantizeLinearF32::new(0.037, -5);
        let dq = model.wire_node("dq", dq, &q).expect("dq");
        model.select_output_outlets(&dq).expect("outputs");
        let fused = if fuse {
            fuse_casts(&mut model).expect("fuse")
        } else {
            0
        };
        let plan = model.into_runnable().expect("plan");
        let input = Tensor::from_shape(&[xs.len()], xs)
            .expect("input")
            .into_tvalue();
        let outputs = plan.run(tvec!(input)).expect("run");
        let plain = outputs[0].try_as_plain_ram().expect("plain");
        (fused, plain.as_slice::<f32>().expect("f32").to_vec())
    }

    #[test]
    fn fused_casts_replace_both_nodes_and_reproduce_tract_bit_for_bit() {
        let xs: Vec<f32> = awkward_values()
            .into_iter()
            .filter(|x| x.abs() < 1e6)
            .map(|x| x * 0.0093)
            .collect();
        let (_, tract) = quantize_dequantize_outputs(&xs, false);
        let (fused, ours) = quantize_dequantize_outputs(&xs, true);
        assert_eq!(fused, 2);
        for ((x, want), got) in xs.iter().zip(&tract).zip(&ours) {
            assert_eq!(got.to_bits(), want.to_bits(), "x {x}");
        }
    }
}
