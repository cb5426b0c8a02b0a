//! HF-Net's global head cut off the graph of its local outputs, so a frame can run it only
//! when retrieval needs it.
//!
//! In the paper's network the local heads branch off the encoder at layer 7 and the global
//! head reads layer 18: layers 8 to 18 and NetVLAD serve the global descriptor alone, about a
//! quarter of the student's time at 640x480. A frame that localizes against the temporal
//! prior's place never retrieves, so it never needs them. [`cut_global_head`] splits the
//! decluttered graph at the one tensor both sides read into a local model (its outputs, with
//! that tensor in the global descriptor's place) and a tail from that tensor to the global
//! descriptor; [`crate::Model`] runs the tail on demand.

use std::collections::HashSet;

use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::konst::Const;

/// The nodes `outputs` depend on, themselves included.
fn ancestors(model: &TypedModel, outputs: &[OutletId]) -> HashSet<usize> {
    let mut seen = HashSet::new();
    let mut stack: Vec<usize> = outputs.iter().map(|o| o.node).collect();
    while let Some(node) = stack.pop() {
        if seen.insert(node) {
            stack.extend(model.node(node).inputs.iter().map(|i| i.node));
        }
    }
    seen
}

/// Splits `model` into the graph of every output but `global` (whose slot then carries the
/// branch tensor) and the graph from that tensor to output `global`, when exactly one
/// non-constant tensor computed for the other outputs is read by nodes only the global output
/// needs. `None` when the outputs share no such single tensor (a two-network model set, or a
/// graph whose global branch reads several).
pub fn cut_global_head(
    model: &TypedModel,
    global: usize,
) -> TractResult<Option<(TypedModel, TypedModel)>> {
    let outputs = model.output_outlets()?.to_vec();
    let Some(&global_outlet) = outputs.get(global) else {
        return Ok(None);
    };
    let others: Vec<OutletId> = outputs
        .iter()
        .enumerate()
        .filter(|(i, _)| *i != global)
        .map(|(_, o)| *o)
        .collect();
    let local_nodes = ancestors(model, &others);
    if others.is_empty() || local_nodes.contains(&global_outlet.node) {
        return Ok(None);
    }
    let mut cut: Vec<OutletId> = Vec::new();
    for &node in &ancestors(model, &[global_outlet]) {
        if local_nodes.contains(&node) {
            continue;
        }
        for input in &model.node(node).inputs {
            let shared = local_nodes.contains(&input.node)
                && !model.node(input.node).op_is::<Const>()
                && !cut.contains(input);
            if shared {
                cut.push(*input);
            }
        }
    }
    // The tail's input replaces the branch's node, so that node must have no other output.
    let [branch] = cut[..] else {
        return Ok(None);
    };
    if branch.slot != 0 || model.node(branch.node).outputs.len() != 1 {
        return Ok(None);
    }
    let mut local = model.clone();
    let mut local_outputs = outputs;
    local_outputs[global] = branch;
    local.select_output_outlets(&local_outputs)?;
    let mut tail = model.clone();
    tail.set_input_outlets(&[branch])?;
    tail.select_output_outlets(&[global_outlet])?;
    // Compaction keeps what the outputs need from the inputs on, and turns the branch's node
    // into the tail's source.
    Ok(Some((local.into_compact()?, tail.into_compact()?)))
}
