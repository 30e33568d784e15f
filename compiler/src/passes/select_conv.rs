//! `select-conv`: picks the lowering of each convolution (`--conv hft|packed|auto`) and records the
//! predicted cost of both candidates for the report.
//!
//! Both candidates are emitted on a scratch builder from the contiguous CHW packing (the encryptor's
//! layout): packed by `lower::conv::lower_conv_gapped` (the lowering the lower pass emits), HFT by
//! `lower::hft::lower_conv_hft`; their instructions are priced by `cost::lowering_cost` at the
//! fresh level (levels from the products before each instruction, hoisting, rescales). The note
//! gives depth, rotations, products, output ciphertexts and constants of both, and with
//! bootstrapping declared the cost with the consumed levels priced at the bootstrap's cost.

use fhec_ir::ckks_params::CkksParamsLiteral;
use fhec_ir::plan::{CtOp, Plan, PLAN_FORMAT_VERSION};

use crate::cost::{lowering_cost, CostTable, LoweringCost};
use crate::error::CompileError;
use crate::lower::builder::CircuitBuilder;
use crate::lower::conv::{lower_conv_gapped, ConvGeometry};
use crate::lower::hft::lower_conv_hft;
use crate::lower::layout::{ChannelPlace, GridLayout};
use crate::pass::Pass;
use crate::state::{CompileState, ConvChoice, ConvStrategy};
use fhec_ir::{Op, ValueId};
use rayon::prelude::*;

#[derive(Debug)]
pub struct SelectConv;

/// Predicted cost of the packed lowering (`lower::conv::lower_conv_gapped`, the one the lower pass
/// emits) on a scratch builder from the contiguous CHW packing, priced like the HFT one, and the
/// number of output ciphertexts. Err if the layer does not fit.
pub fn packed_cost(
    g: &ConvGeometry,
    weight: &fhec_ir::Tensor,
    params: &CkksParamsLiteral,
    level: u32,
    bias: &[f64],
    name: &str,
) -> Result<(LoweringCost, usize), CompileError> {
    let mut b = CircuitBuilder::new(scratch_plan(params));
    let slots = b.plan.slots;
    let layout = GridLayout::contiguous(g.in_c, g.in_h, g.in_w, slots).map_err(|what| {
        CompileError::TooLarge {
            node: name.to_string(),
            elements: g.in_h * g.in_w,
            slots,
            what,
        }
    })?;
    let cts = (0..layout.cts.len())
        .map(|k| {
            b.emit(CtOp::Input {
                input: 0,
                ct: k as u32,
            })
        })
        .collect();
    let input = layout.with_cts(cts);
    let out = lower_conv_gapped(&mut b, &input, g, weight, bias, 1.0, name)?;
    Ok((scratch_cost(b, params, level), out.cts.len()))
}

/// The predicted cost of what was emitted into a scratch builder, from `level`.
fn scratch_cost(b: CircuitBuilder, params: &CkksParamsLiteral, level: u32) -> LoweringCost {
    let plan = b.finish();
    lowering_cost(
        &plan.instrs,
        &plan.constants,
        &CostTable::new(params),
        level,
    )
}

/// An empty plan for the given parameters: what a lowering is emitted into to count its cost.
pub fn scratch_plan(params: &CkksParamsLiteral) -> Plan {
    Plan {
        format_version: PLAN_FORMAT_VERSION,
        model_name: "scratch".into(),
        model_fingerprint: String::new(),
        source_model: None,
        params: params.clone(),
        bootstrap: None,
        slots: 1usize << params.log_slots,
        inputs: Vec::new(),
        outputs: Vec::new(),
        constants: Vec::new(),
        instrs: Vec::new(),
        rotations: Vec::new(),
        needs_conjugation: false,
        blocks: Vec::new(),
        domains: Vec::new(),
        nodes: Vec::new(),
    }
}

/// The dense CHW packing of a [C, H, W] tensor: element (c, y, x) at slot (c*H + y)*W + x of as
/// many ciphertexts as needed (whole channels per ciphertext), fresh `Input` ciphertexts of `b`.
/// None if one channel does not fit a ciphertext.
pub fn dense_chw_input(
    b: &mut CircuitBuilder,
    channels: usize,
    height: usize,
    width: usize,
) -> Option<GridLayout> {
    let slots = b.plan.slots;
    let per_channel = height * width;
    if per_channel == 0 || per_channel > slots {
        return None;
    }
    let per_ct = slots / per_channel;
    let n_ct = channels.div_ceil(per_ct);
    let cts = (0..n_ct)
        .map(|k| {
            b.emit(CtOp::Input {
                input: 0,
                ct: k as u32,
            })
        })
        .collect();
    Some(GridLayout {
        cts,
        channels,
        height,
        width,
        row_step: width,
        col_step: 1,
        places: (0..channels)
            .map(|c| ChannelPlace {
                ct: c / per_ct,
                base: (c % per_ct) * per_channel,
            })
            .collect(),
        replica_period: slots,
    })
}

/// Predicted cost of the HFT lowering: `lower_conv_hft` emitted on a scratch builder from the dense
/// CHW packing, priced at `level`, and the number of output ciphertexts. Err if the layer does not
/// fit (the error names it).
pub fn hft_cost(
    g: &ConvGeometry,
    weight: &fhec_ir::Tensor,
    params: &CkksParamsLiteral,
    level: u32,
    bias: &[f64],
    name: &str,
) -> Result<(LoweringCost, usize), CompileError> {
    let mut b = CircuitBuilder::new(scratch_plan(params));
    let input =
        dense_chw_input(&mut b, g.in_c, g.in_h, g.in_w).ok_or_else(|| CompileError::TooLarge {
            node: name.to_string(),
            elements: g.in_h * g.in_w,
            slots: b.plan.slots,
            what: "one input channel".into(),
        })?;
    let out = lower_conv_hft(&mut b, &input, g, weight, bias, name)?;
    Ok((scratch_cost(b, params, level), out.cts.len()))
}

impl Pass for SelectConv {
    fn name(&self) -> &'static str {
        "select-conv"
    }
    fn doc(&self) -> &'static str {
        "choose HFT or packed lowering per convolution by predicted cost (--conv)"
    }
    fn run(&self, state: &mut CompileState) -> Result<(), CompileError> {
        let t = CostTable::new(&state.options.params);
        let level = state.options.params.log_q.len().saturating_sub(1) as u32;
        state.conv_choices.clear();
        // Every convolution's geometry first, then both lowerings of every layer priced on the
        // threads (each on its own scratch builder; they share nothing), then the choices in order.
        let mut convs = Vec::new();
        for id in state.graph.topo_order()? {
            let node = state.graph.node(id)?;
            let Op::Conv {
                weight,
                bias,
                strides,
                pads,
                dilations,
                ..
            } = &node.op
            else {
                continue;
            };
            let operands = state.graph.operands(id)?;
            let in_shape = match operands.first() {
                Some(v) => state.graph.shape(*v)?.to_vec(),
                None => continue,
            };
            let [_, c, h, w] = in_shape[..] else { continue };
            let g = ConvGeometry {
                in_c: c,
                in_h: h,
                in_w: w,
                out_c: weight.shape[0],
                k_h: weight.shape.get(2).copied().unwrap_or(1),
                k_w: weight.shape.get(3).copied().unwrap_or(1),
                stride: *strides,
                pads: *pads,
                dilation: *dilations,
            };
            convs.push((id, node, weight, bias, g));
        }
        let params = &state.options.params;
        let priced: Vec<_> = convs
            .par_iter()
            .flat_map_iter(|(_, node, weight, bias, g)| {
                [false, true].map(|hft| (hft, *node, *weight, *bias, g))
            })
            .map(|(hft, node, weight, bias, g)| {
                if hft {
                    hft_cost(g, weight, params, level, bias, &node.name)
                } else {
                    packed_cost(g, weight, params, level, bias, &node.name)
                }
            })
            .collect();
        let mut priced = priced.into_iter();
        for (id, node, _, _, _) in convs {
            let (Some(packed), Some(hft)) = (priced.next(), priced.next()) else {
                break;
            };
            // The levels a lowering consumes are paid later by bootstraps: each output ciphertext
            // needs depth / output_level of one.
            let per_level = state
                .options
                .bootstrap
                .as_ref()
                .map(|boot| t.bootstrap_seconds / f64::from(boot.output_level.max(1)));
            let describe = |what: &str, r: &Result<(LoweringCost, usize), CompileError>| match r {
                Ok((c, outs)) => {
                    let mut text = format!(
                        "{what}: depth {} of {level} levels, {} rotations, {} ct-pt mults, {} \
                         rescales, {outs} output ciphertexts, {:.1} MiB of constants",
                        c.depth,
                        c.rotations,
                        c.ct_pt_mults,
                        c.rescales,
                        c.constant_bytes as f64 / (1024.0 * 1024.0)
                    );
                    if let Some(p) = per_level {
                        text += &format!(
                            ", {:.1} s with its levels at the bootstrap's price",
                            c.seconds + p * f64::from(c.depth) * *outs as f64
                        );
                    }
                    text
                }
                Err(e) => format!("{what} does not fit: {e}"),
            };
            // A packed conv feeding only a ReLU takes the ReLU's 1/M into its weights; after HFT the
            // ReLU spends a level on it.
            let users = state.graph.users(ValueId::of(id));
            let feeds_relu =
                matches!(users.as_slice(), [(u, _)] if matches!(state.graph.op(*u)?, Op::Relu));
            let effective = |r: &Result<(LoweringCost, usize), CompileError>, extra: u32| {
                r.as_ref().ok().map(|(c, outs)| {
                    c.seconds
                        + per_level.map_or(0.0, |p| p * f64::from(c.depth + extra) * *outs as f64)
                })
            };
            let cheaper = match (
                effective(&hft, u32::from(feeds_relu)),
                effective(&packed, 0),
            ) {
                (Some(h), Some(p)) if h < p => ConvStrategy::Hft,
                (Some(_), None) => ConvStrategy::Hft,
                _ => ConvStrategy::Packed,
            };
            let chosen = match state.options.conv {
                ConvStrategy::Hft => ConvStrategy::Hft,
                ConvStrategy::Packed => ConvStrategy::Packed,
                // Auto takes HFT only where packed does not fit. The prediction prices each layer
                // alone: it misses what HFT's layout (one channel per grid block) costs the layers
                // after it (on the small navigation model, HFT where "predicted cheaper" took the
                // plan from ~350 to ~1800 rotations), and HFT's depth (8-12 levels against 1) can
                // exhaust a chain without bootstrapping.
                ConvStrategy::Auto if packed.is_err() && hft.is_ok() => ConvStrategy::Hft,
                ConvStrategy::Auto => ConvStrategy::Packed,
            };
            let cheaper = match cheaper {
                ConvStrategy::Hft => "hft",
                _ => "packed",
            };
            let note = format!(
                "{}; {}; predicted cheaper: {cheaper}",
                describe("hft", &hft),
                describe("packed", &packed)
            );
            let hft = hft.ok().map(|(c, _)| c.seconds);
            let packed = packed.ok().map(|(c, _)| c.seconds);
            state.conv_choices.insert(
                id,
                ConvChoice {
                    node: node.name.clone(),
                    chosen,
                    hft_seconds: hft,
                    packed_seconds: packed,
                    note,
                },
            );
        }
        Ok(())
    }
}
