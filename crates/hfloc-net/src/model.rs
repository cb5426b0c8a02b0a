//! One ONNX model under tract, optimised once for a fixed input size and run many times.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use tract_onnx::prelude::*;

use crate::NetError;
use crate::contract::OutputLayout;

/// Input size and threading of a model, fixed at load.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ModelConfig {
    pub height: usize,
    pub width: usize,
    /// Threads for tract's matrix products and hfloc's int8 convolutions; 1 keeps inference on
    /// the calling thread.
    pub threads: usize,
    /// Run depthwise 3x3 convolutions and their ReLU6 as hfloc's fused operator, full f32 3x3
    /// convolutions as Winograd tiles around tract's products, an int8 network's convolutions
    /// (with AVX2 or VNNI) and casts on hfloc's kernels, and (with one thread) large
    /// MobileNetV2 blocks in bands of rows ([`crate::fused`]), instead of tract's generic
    /// operators on whole tensors; and HF-Net's global head as a plan of its own, run on
    /// demand ([`crate::split`]). On by default; off measures and tests against tract's own
    /// graph in one plan.
    pub fuse_depthwise: bool,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            height: 480,
            width: 640,
            threads: 1,
            fuse_depthwise: true,
        }
    }
}

type Plan = Arc<TypedRunnableModel>;

/// A loaded, optimised model with its input tensor allocated once.
pub struct Model {
    path: PathBuf,
    layout: OutputLayout,
    state: TypedSimpleState,
    /// HF-Net's global head, cut off `state`'s graph ([`crate::split`]): `state`'s output
    /// in the global descriptor's slot is the tensor the tail reads.
    tail: Option<GlobalTail>,
    /// Reused between runs: tract drops its reference after each run, so `Arc::get_mut`
    /// gives the buffer back for the next frame without a new allocation.
    input: Arc<Tensor>,
    /// xxh3-style identity of the file bytes, recorded in maps so a map built with one
    /// model is never localized against another.
    identity: String,
}

/// The global head as its own plan, and the branch tensor of the last local run it has not
/// consumed yet.
struct GlobalTail {
    state: TypedSimpleState,
    /// The output slot of the global descriptor (of the branch tensor in the local plan).
    slot: usize,
    pending: Option<TValue>,
    /// Put in the branch's slot of a run's outputs while the tail holds the branch: a shared
    /// empty tensor, so the swap allocates nothing.
    placeholder: TValue,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("path", &self.path)
            .field("layout", &self.layout)
            .field("global_tail", &self.tail.is_some())
            .finish()
    }
}

/// The outputs of one run, in the model's own output order.
#[derive(Debug)]
pub struct ModelOutputs(pub TVec<TValue>);

impl ModelOutputs {
    /// The f32 data of output `index`.
    pub fn slice(&self, index: usize) -> Option<&[f32]> {
        self.0
            .get(index)
            .and_then(|t| t.as_plain_ram())
            .and_then(|v| v.as_slice::<f32>().ok())
    }
}

/// The tract kernels this crate keeps out of tract's pool, as a `TRACT_CPU_ISA` edit.
///
/// tract 0.23.10's AMX int8 kernel (`avx512amx_mmm_i32_8x8`) loads a full 64-deep K step of its
/// B panel even where the panel is packed to a shorter K: Electric Fence stops it on that
/// over-read in `parity.rs`, and in CI it crashed the test process with SIGSEGV whenever the
/// read crossed into an unmapped page. Without it tract picks its AVX-512 VNNI kernel.
#[cfg(target_arch = "x86_64")]
pub const EXCLUDED_TRACT_KERNELS: &str = "-amx-int8";

/// Installs [`EXCLUDED_TRACT_KERNELS`] once, before tract probes the CPU (it memoises the probe on
/// first use, so this runs at the top of every entry point here). A `TRACT_CPU_ISA` set in the
/// environment still wins, for a deployer who wants to measure the excluded kernels.
fn exclude_faulty_kernels() {
    #[cfg(target_arch = "x86_64")]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            if let Err(e) =
                tract_data::knobs::set_config_global("TRACT_CPU_ISA", EXCLUDED_TRACT_KERNELS)
            {
                log::warn!("could not keep tract's faulty kernels out: {e:#}");
            }
        });
    }
}

/// The fixed `[1, 1, H, W]` input size an ONNX file declares, if it declares one.
pub fn declared_input_size(path: &Path) -> Result<Option<(usize, usize)>, NetError> {
    exclude_faulty_kernels();
    let load_err = |e: TractError| NetError::Load {
        path: path.to_path_buf(),
        message: format!("{e:#}"),
    };
    let model = tract_onnx::onnx().model_for_path(path).map_err(load_err)?;
    let fact = model.input_fact(0).map_err(load_err)?;
    let dims: Option<Vec<usize>> = fact
        .shape
        .dims()
        .map(|d| {
            tract_onnx::tract_hir::infer::Factoid::concretize(d)
                .and_then(|d| tract_onnx::prelude::tract_data::internal::DimLike::to_usize(&d).ok())
        })
        .collect();
    Ok(match dims.as_deref() {
        Some([1, 1, h, w]) => Some((*h, *w)),
        _ => None,
    })
}

impl Model {
    /// Loads `path`, fixes the input to `[1, 1, height, width]`, optimises and checks the contract.
    pub fn load(path: &Path, config: &ModelConfig) -> Result<Self, NetError> {
        exclude_faulty_kernels();
        if !config.height.is_multiple_of(8)
            || !config.width.is_multiple_of(8)
            || config.height == 0
            || config.width == 0
        {
            return Err(NetError::Config(format!(
                "model input {}x{} must be non-zero multiples of 8",
                config.width, config.height
            )));
        }
        let load_err = |e: TractError| NetError::Load {
            path: path.to_path_buf(),
            message: format!("{e:#}"),
        };
        let contract_err = |message: String| NetError::Contract {
            path: path.to_path_buf(),
            message,
        };
        let bytes = std::fs::read(path).map_err(|e| NetError::Load {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let identity = format!(
            "{}:{:016x}",
            path.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
            fnv1a64(&bytes)
        );
        let mut model = tract_onnx::onnx()
            .model_for_read(&mut bytes.as_slice())
            .map_err(load_err)?;
        // The file's bytes are parsed: freeing them now keeps them out of the load's peak, which
        // sets the process's peak resident memory at small input sizes.
        drop(bytes);

        let inputs = model.input_outlets().map_err(load_err)?.to_vec();
        if inputs.len() != 1 {
            return Err(contract_err(format!(
                "has {} inputs, expected exactly one named `image`",
                inputs.len()
            )));
        }
        let input_name = model.node(inputs[0].node).name.clone();
        if input_name != "image" {
            return Err(contract_err(format!(
                "input is named `{input_name}`, expected `image` [1, 1, H, W]"
            )));
        }
        let output_names: Vec<String> = model
            .output_outlets()
            .map_err(load_err)?
            .iter()
            .map(|o| {
                model
                    .outlet_label(*o)
                    .map(str::to_owned)
                    .unwrap_or_else(|| model.node(o.node).name.clone())
            })
            .collect();
        model
            .set_input_fact(0, f32::fact([1, 1, config.height, config.width]).into())
            .map_err(load_err)?;
        // The output shapes an exporter declares hold for its own input size only; dropping them
        // lets one file run at any configured size (the contract checks the shapes below).
        for index in 0..output_names.len() {
            model
                .set_output_fact(index, InferenceFact::default())
                .map_err(load_err)?;
        }
        let typed = model
            .into_typed()
            .and_then(TypedModel::into_decluttered)
            .map_err(load_err)?;
        let global_slot = output_names
            .iter()
            .position(|name| name == crate::contract::GLOBAL);
        let (local, tail) = match global_slot.filter(|_| config.fuse_depthwise) {
            Some(slot) => match crate::split::cut_global_head(&typed, slot).map_err(load_err)? {
                Some((local, tail)) => (local, Some((slot, tail))),
                None => (typed, None),
            },
            None => (typed, None),
        };
        let typed = optimise(local, config, path).map_err(load_err)?;
        let tail = tail
            .map(|(slot, tail)| optimise(tail, config, path).map(|tail| (slot, tail)))
            .transpose()
            .map_err(load_err)?;
        log::debug!(
            "{}: global head {}",
            path.display(),
            if tail.is_some() {
                "cut off, run on demand"
            } else {
                "in the one graph"
            }
        );

        let mut outputs = Vec::with_capacity(output_names.len());
        for (index, name) in output_names.into_iter().enumerate() {
            let fact = match &tail {
                Some((slot, tail)) if *slot == index => tail.output_fact(0),
                _ => typed.output_fact(index),
            }
            .map_err(load_err)?;
            if fact.datum_type != f32::datum_type() {
                return Err(contract_err(format!(
                    "output `{name}` is {:?}, expected f32",
                    fact.datum_type
                )));
            }
            let shape = fact
                .shape
                .as_concrete()
                .ok_or_else(|| {
                    contract_err(format!(
                        "output `{name}` has a symbolic shape {:?}",
                        fact.shape
                    ))
                })?
                .to_vec();
            outputs.push((name, shape));
        }
        let layout = OutputLayout::from_outputs(path, config.height, config.width, &outputs)?;

        let options = RunOptions {
            executor: (config.threads > 1)
                .then(|| tract_linalg::multithread::Executor::multithread(config.threads)),
            // tract's default order ("opt_ram") runs next whichever node lacks the fewest
            // constants, which walks the bands of a banded block breadth-first: every band's
            // expansion is alive at once (19.6 MiB of arena at 640x480). The plain order is a
            // depth-first walk from the outputs through each node's inputs in turn, so each
            // band runs start to end before the next: 10.1 MiB (BENCHMARKS.md, "Memory").
            skip_order_opt_ram: true,
            ..RunOptions::default()
        };
        let plan: Plan = typed
            .into_runnable_with_options(&options)
            .map_err(load_err)?;
        let state = plan.spawn().map_err(load_err)?;
        let tail = match tail {
            Some((slot, tail)) => {
                let plan: Plan = tail
                    .into_runnable_with_options(&options)
                    .map_err(load_err)?;
                Some(GlobalTail {
                    state: plan.spawn().map_err(load_err)?,
                    slot,
                    pending: None,
                    placeholder: Tensor::zero::<f32>(&[0]).map_err(load_err)?.into_tvalue(),
                })
            }
            None => None,
        };
        let input =
            Arc::new(Tensor::zero::<f32>(&[1, 1, config.height, config.width]).map_err(load_err)?);
        Ok(Self {
            path: path.to_path_buf(),
            layout,
            state,
            tail,
            input,
            identity,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn layout(&self) -> &OutputLayout {
        &self.layout
    }

    /// File name and a 64-bit hash of the file's bytes.
    pub fn identity(&self) -> &str {
        &self.identity
    }

    /// Fills the input tensor (`height × width` row-major, values in `[0, 1]`) in place
    /// before [`Self::run`].
    pub fn with_input<R>(&mut self, fill: impl FnOnce(&mut [f32]) -> R) -> Result<R, NetError> {
        let path = &self.path;
        let err = |message: String| NetError::Inference {
            path: path.clone(),
            message,
        };
        let tensor = Arc::get_mut(&mut self.input)
            .ok_or_else(|| err("input tensor still borrowed by a previous run".into()))?;
        let mut view = tensor
            .as_plain_ram_mut()
            .ok_or_else(|| err("input tensor is not in plain memory".into()))?;
        let slice = view
            .as_slice_mut::<f32>()
            .map_err(|e| err(format!("{e:#}")))?;
        Ok(fill(slice))
    }

    /// Runs the model on the current input: every output.
    pub fn run(&mut self) -> Result<ModelOutputs, NetError> {
        let mut outputs = self.run_deferring_global()?;
        if let Some(global) = self.run_deferred_global()?
            && let Some(slot) = self.tail.as_ref().map(|tail| tail.slot)
        {
            outputs.0[slot] = global;
        }
        Ok(outputs)
    }

    /// Runs the model on the current input but for a global head cut off the graph
    /// ([`crate::split`]): that output's slot then holds an empty tensor, and
    /// [`Self::run_deferred_global`] computes it from this run's activations, or nothing does.
    /// Without a cut-off head this is [`Self::run`].
    pub fn run_deferring_global(&mut self) -> Result<ModelOutputs, NetError> {
        // A branch the last frame left unused is freed before this run allocates its own.
        if let Some(tail) = &mut self.tail {
            tail.pending = None;
        }
        let input = self.input.clone().into_tvalue();
        let state = &mut self.state;
        let outputs = crate::arena::scope(|| state.run(tvec!(input)));
        #[cfg(target_arch = "x86_64")]
        clear_upper_vector_state();
        let mut outputs = outputs.map_err(|e| self.inference_error(&e))?;
        if let Some(tail) = &mut self.tail {
            let branch = outputs
                .get_mut(tail.slot)
                .map(|slot| std::mem::replace(slot, tail.placeholder.clone()));
            tail.pending = branch;
        }
        Ok(ModelOutputs(outputs))
    }

    /// The global descriptor of the last [`Self::run_deferring_global`], computed by the cut-off
    /// head; `None` when there is none to compute (no such head, or already computed).
    pub fn run_deferred_global(&mut self) -> Result<Option<TValue>, NetError> {
        let Some(tail) = &mut self.tail else {
            return Ok(None);
        };
        let Some(branch) = tail.pending.take() else {
            return Ok(None);
        };
        let state = &mut tail.state;
        let outputs = crate::arena::scope(|| state.run(tvec!(branch)));
        #[cfg(target_arch = "x86_64")]
        clear_upper_vector_state();
        let mut outputs = outputs.map_err(|e| self.inference_error(&e))?;
        Ok(outputs.pop())
    }

    /// Whether the global head runs as its own plan, on demand.
    pub fn defers_global(&self) -> bool {
        self.tail.is_some()
    }

    fn inference_error(&self, e: &TractError) -> NetError {
        NetError::Inference {
            path: self.path.clone(),
            message: format!("{e:#}"),
        }
    }
}

/// hfloc's graph rewrites ([`ModelConfig::fuse_depthwise`]), then tract's optimisation.
fn optimise(mut typed: TypedModel, config: &ModelConfig, path: &Path) -> TractResult<TypedModel> {
    if config.fuse_depthwise {
        let fused = crate::fused::fuse_depthwise(&mut typed)?;
        let winograd = crate::fused::winograd_convolutions(&mut typed, config.threads <= 1)?;
        let quantized = crate::fused::fuse_quantized_convolutions(&mut typed)?;
        let casts = crate::fused::fuse_casts(&mut typed)?;
        let cast_depthwise = crate::fused::fuse_depthwise_casts(&mut typed)?;
        let banded = if config.threads <= 1 {
            crate::fused::band_blocks(&mut typed)?
        } else {
            0
        };
        log::debug!(
            "{}: {fused} depthwise convolutions fused, {quantized} int8 convolutions and \
             {casts} int8 casts on hfloc's kernels ({cast_depthwise} depthwise with theirs), \
             {winograd} 3x3 convolutions as Winograd F(4x4, 3x3), {banded} blocks banded",
            path.display()
        );
    }
    typed.into_optimized()
}

/// One node of the optimised graph in [`Model::profile`].
#[derive(Debug, Clone, PartialEq)]
pub struct NodeProfile {
    pub name: String,
    /// tract's operator name (`OptMatMul`, `DepthWise`, ...).
    pub op: String,
    /// Fastest of the profiled runs: on a shared machine the minimum drops the runs that
    /// another process interrupted, and the per-node minima still add up to a frame.
    pub best_ms: f64,
    /// Multiply-adds tract counts for the node (0 where it counts none).
    pub macs: u64,
}

impl Model {
    /// Runs the model `runs` times on the current input, timing every node of tract's plan:
    /// the per-operator profile of `tract --profile`, on any device the binary runs on. The
    /// runs allocate as [`Self::run`] does (in the frame arena where one is reserved), so a
    /// node's time includes what its memory costs in a real frame.
    pub fn profile(&mut self, runs: usize) -> Result<Vec<NodeProfile>, NetError> {
        let err = |e: TractError| NetError::Inference {
            path: self.path.clone(),
            message: format!("{e:#}"),
        };
        // Every entry exists before the runs, so the timing closures allocate nothing.
        let mut local = node_entries(&self.state);
        let mut tail = self
            .tail
            .as_ref()
            .map(|tail| node_entries(&tail.state))
            .unwrap_or_default();
        for _ in 0..runs.max(1) {
            let input = self.input.clone().into_tvalue();
            let mut outputs = timed_run(&mut self.state, input, &mut local).map_err(err)?;
            if let Some(global) = &mut self.tail
                && let Some(branch) = outputs.get_mut(global.slot)
            {
                let branch = std::mem::replace(branch, global.placeholder.clone());
                timed_run(&mut global.state, branch, &mut tail).map_err(err)?;
            }
        }
        let mut profile = node_costs(&self.state, local);
        if let Some(global) = &self.tail {
            // The tail's source is the local plan's node it was cut at, already listed.
            let inputs = global.state.model().input_outlets().map_err(err)?;
            for (id, entry) in tail.iter_mut().enumerate() {
                entry.1 &= !inputs.iter().any(|input| input.node == id);
            }
            profile.extend(node_costs(&global.state, tail));
        }
        Ok(profile)
    }
}

/// One empty [`NodeProfile`] per node of `state`'s plan, and whether the node ran.
fn node_entries(state: &TypedSimpleState) -> Vec<(NodeProfile, bool)> {
    state
        .model()
        .nodes()
        .iter()
        .map(|node| {
            let entry = NodeProfile {
                name: node.name.clone(),
                op: node.op().name().to_string(),
                best_ms: f64::INFINITY,
                macs: 0,
            };
            (entry, false)
        })
        .collect()
}

/// One run of `state` on `input`, each node's time kept in `nodes` if it is its fastest.
fn timed_run(
    state: &mut TypedSimpleState,
    input: TValue,
    nodes: &mut [(NodeProfile, bool)],
) -> TractResult<TVec<TValue>> {
    let outputs = crate::arena::scope(|| {
        state.run_plan_with_eval(tvec!(input), |ctx, state, node, inputs| {
            let start = Instant::now();
            let outputs = tract_onnx::tract_core::plan::eval(ctx, state, node, inputs);
            let ms = start.elapsed().as_secs_f64() * 1e3;
            if let Some((entry, ran)) = nodes.get_mut(node.id) {
                entry.best_ms = entry.best_ms.min(ms);
                *ran = true;
            }
            outputs
        })
    });
    #[cfg(target_arch = "x86_64")]
    clear_upper_vector_state();
    outputs
}

/// The nodes that ran, with the multiply-adds tract counts for each.
fn node_costs(state: &TypedSimpleState, nodes: Vec<(NodeProfile, bool)>) -> Vec<NodeProfile> {
    let model = state.model();
    let mut profile = Vec::with_capacity(nodes.len());
    for (id, (mut entry, ran)) in nodes.into_iter().enumerate() {
        if !ran {
            continue;
        }
        let costs = model
            .node_input_facts(id)
            .and_then(|inputs| model.node(id).op.cost(&inputs));
        if let Ok(costs) = costs {
            entry.macs = costs
                .iter()
                .filter(|(c, _)| matches!(c, tract_onnx::tract_core::ops::Cost::FMA(_)))
                .filter_map(|(_, n)| n.to_i64().ok())
                .map(|n| n as u64)
                .sum();
        }
        profile.push(entry);
    }
    profile
}

/// tract's x86 kernels return with the upper halves of the vector registers dirty, and while
/// they are, every legacy-SSE instruction (this workspace is compiled for the x86-64 baseline)
/// carries a false dependency on them: NMS and descriptor sampling ran 6.5x slower right
/// after inference than on their own (50 ms against 7.7 ms at 640x480). `vzeroupper` clears
/// that state once per run, for all the code that follows on this thread.
#[cfg(target_arch = "x86_64")]
fn clear_upper_vector_state() {
    #[target_feature(enable = "avx")]
    fn zero_upper() {
        std::arch::x86_64::_mm256_zeroupper();
    }
    if std::arch::is_x86_feature_detected!("avx") {
        // SAFETY: AVX was detected just above.
        unsafe { zero_upper() }
    }
}

/// FNV-1a: a dependency-free identity hash of model bytes (not a security measure).
fn fnv1a64(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0100_0000_01b3)
    })
}
