//! `lower`: turns the tensor graph into an unmanaged ciphertext-op plan.
//!
//! Every tensor has a [`GridLayout`]: model inputs and Dense outputs the flat packing (element e at
//! slot e, replicated every power-of-two period), convolution outputs the gapped, multiplexed layout
//! of `lower::conv` over as many ciphertexts as needed. Reshape/Flatten cost nothing (the next Dense
//! reads the layout's slot positions), elementwise ops and activations run per ciphertext.
//! Non-polynomial ops become polynomials (`lower::activation`).
//! Each activation ends a block ("conv block k" if the block holds a convolution, else "linear block
//! k"); the graph output ends the last one ("gym surrogate" when it contains the action clip).

use std::collections::BTreeMap;

use fhec_ir::plan::{BlockMarker, CtId, CtOp, Plan};
use fhec_ir::{BinaryKind, NodeId, Op, Tensor, ValueId};

use crate::error::CompileError;
use crate::lower::activation::{
    add_per_element, lower_clip, lower_odd_fn, lower_relu, odd_bound, plan_relu_budget_priced,
    relu_bound, ActivationSettings, BiasCorrection, BudgetTargets, ErrorBudget, LevelModel,
    Lowered,
};
use crate::lower::builder::{CircuitBuilder, Packed};
use crate::lower::conv::{lower_conv_gapped, ConvGeometry};
use crate::lower::hft::lower_conv_hft;
use crate::lower::layout::GridLayout;
use crate::lower::linear::{lower_dense_layout, lower_matvec, SparseMatrix};
use crate::pass::Pass;
use crate::passes::select_conv::scratch_plan;
use crate::state::{CompileState, ConvStrategy, Range};

#[derive(Debug)]
pub struct Lower;

/// (channels, height, width) of a tensor shape with batch 1: [1, C, H, W], [1, H, W], [1, n], [n].
fn grid_dims(shape: &[usize]) -> (usize, usize, usize) {
    match shape {
        [1, c, h, w] => (*c, *h, *w),
        [1, h, w] => (1, *h, *w),
        _ => (1, 1, shape.iter().product()),
    }
}

/// A slot vector of `x.replica_period` values with `value(e)` at the slot of each element e of
/// ciphertext `k` of `x`, zero in the gaps.
fn per_element(x: &GridLayout, k: usize, value: impl Fn(usize) -> f64) -> Vec<f64> {
    let mut v = vec![0.0; x.replica_period];
    for run in x.runs_of(k) {
        for q in 0..run.count {
            if let Some(cell) = v.get_mut(run.slot_start + q * run.slot_step) {
                *cell = value(run.element_start + q * run.element_step);
            }
        }
    }
    v
}

/// The constant broadcast to `shape`, flat.
fn broadcast_to(c: &Tensor, shape: &[usize]) -> Option<Vec<f64>> {
    if c.shape.len() > shape.len() {
        return None;
    }
    let offset = shape.len() - c.shape.len();
    let n: usize = shape.iter().product();
    let cs = fhec_ir::tensor::strides(&c.shape);
    let mut out = Vec::with_capacity(n);
    let mut idx = vec![0usize; shape.len()];
    for _ in 0..n {
        let mut flat = 0;
        for (i, &cd) in c.shape.iter().enumerate() {
            let d = idx[i + offset];
            if cd != 1 && cd != shape[i + offset] {
                return None;
            }
            flat += if cd == 1 { 0 } else { d * cs[i] };
        }
        out.push(c.data[flat]);
        for k in (0..shape.len()).rev() {
            idx[k] += 1;
            if idx[k] < shape[k] {
                break;
            }
            idx[k] = 0;
        }
    }
    Some(out)
}

fn dense_matrix(weight: &Tensor, in_shape: &[usize]) -> SparseMatrix {
    let (outs, ins) = (weight.shape[0], weight.shape[1]);
    let lead: usize = in_shape[..in_shape.len().saturating_sub(1)]
        .iter()
        .product();
    let mut entries = Vec::with_capacity(lead * outs * ins);
    for l in 0..lead {
        for o in 0..outs {
            for i in 0..ins {
                let w = weight.data[o * ins + i];
                if w != 0.0 {
                    entries.push((l * outs + o, l * ins + i, w));
                }
            }
        }
    }
    SparseMatrix {
        rows: lead * outs,
        cols: lead * ins,
        entries,
    }
}

/// Multiplicative depth of `out` over the instructions of one node's lowering, from its inputs.
fn segment_depth(instrs: &[fhec_ir::plan::Instr], inputs: &[CtId], outs: &[CtId]) -> u32 {
    let mut depth: BTreeMap<fhec_ir::plan::CtId, u32> = inputs.iter().map(|c| (*c, 0)).collect();
    for ins in instrs {
        let base = ins
            .op
            .operands()
            .iter()
            .map(|v| depth.get(v).copied().unwrap_or(0))
            .max()
            .unwrap_or(0);
        let mult = matches!(
            ins.op,
            CtOp::MulPlain { .. } | CtOp::MulConst { .. } | CtOp::MulCt { .. }
        );
        depth.insert(ins.out, base + u32::from(mult));
    }
    outs.iter()
        .map(|o| depth.get(o).copied().unwrap_or(0))
        .max()
        .unwrap_or(0)
}

/// A matvec, divided by `scale` when given (recorded in `prescaled` for the ReLU that follows).
#[expect(
    clippy::too_many_arguments,
    reason = "the lowering's shared tables are passed explicitly"
)]
fn lower_linear(
    b: &mut CircuitBuilder,
    x: Packed,
    mut m: SparseMatrix,
    mut bias: Vec<f64>,
    name: &str,
    scale: Option<f64>,
    prescaled: &mut BTreeMap<ValueId, f64>,
    value: ValueId,
) -> Result<Packed, CompileError> {
    if let Some(k) = scale {
        for e in &mut m.entries {
            e.2 /= k;
        }
        for v in &mut bias {
            *v /= k;
        }
        prescaled.insert(value, k);
    }
    lower_matvec(b, x, &m, Some(&bias), name, 1)
}

impl Pass for Lower {
    fn name(&self) -> &'static str {
        "lower"
    }
    fn doc(&self) -> &'static str {
        "lower tensor ops to ciphertext ops (flat packing, BSGS matvecs, CompG/minimax activations)"
    }
    fn run(&self, state: &mut CompileState) -> Result<(), CompileError> {
        let ranges = state.ranges.clone().ok_or(CompileError::MissingState {
            pass: "lower",
            what: "value ranges",
            needs: "calibrate",
        })?;
        let o = &state.options;
        let slots = 1usize << o.params.log_slots;
        let settings = ActivationSettings {
            margin: o.range_margin,
            precision_bits: o.explicit_precision(),
            budget: ErrorBudget::default(),
            relu: o.relu,
        };
        let plan = Plan {
            model_name: o.model_name.clone(),
            model_fingerprint: o.fingerprint.clone(),
            source_model: o.source_model.clone(),
            bootstrap: o.bootstrap.clone(),
            ..scratch_plan(&o.params)
        };
        let mut b = CircuitBuilder::new(plan);
        let g = &state.graph;
        // Without --precision, each ReLU's error target comes from the measured sensitivities.
        let relu_targets = match settings.precision_bits {
            Some(_) => BTreeMap::new(),
            // With bootstrapping the rungs are then re-priced by the refreshes they cost.
            None => plan_relu_budget_priced(
                g,
                &ranges,
                &state.calibration,
                settings.margin,
                slots,
                LevelModel::of_options(o),
                BudgetTargets::default(),
                BiasCorrection::On,
            )?,
        };
        let mut packed: BTreeMap<ValueId, GridLayout> = BTreeMap::new();
        // Linear outputs whose only user is a ReLU (Tanh, Sigmoid) are computed divided by the ReLU's
        // bound M (the fit's half-width B), so the approximation needs no separate scaling level.
        let mut prescaled: BTreeMap<ValueId, f64> = BTreeMap::new();
        let relu_scale = |v: ValueId| -> Result<Option<f64>, CompileError> {
            let users = g.users(v);
            let is_output = g.outputs().iter().any(|o| o.value == v);
            let range = ranges.get(&v);
            match users.as_slice() {
                [(u, _)] if !is_output => Ok(match g.op(*u)? {
                    Op::Relu => range.map(|r| relu_bound(*r, settings.margin)),
                    Op::Tanh | Op::Sigmoid => range.map(|r| odd_bound(*r, settings.margin)),
                    _ => None,
                }),
                _ => Ok(None),
            }
        };
        let mut block_has_conv = false;
        let mut block_has_clip = false;
        let (mut conv_blocks, mut linear_blocks) = (0usize, 0usize);
        let mut approximations = Vec::new();
        let mut level_hints = BTreeMap::new();
        let mut relu_variants = Vec::new();
        let output_nodes: Vec<NodeId> = g.outputs().iter().map(|o| o.value.node).collect();

        for id in g.topo_order()? {
            let node = g.node(id)?;
            let name = node.name.clone();
            let out_shape = g.shape(ValueId::of(id))?.to_vec();
            let numel: usize = out_shape.iter().product();
            b.set_node(&name);
            let operands = g.operands(id)?;
            let arg = |k: usize| -> Result<GridLayout, CompileError> {
                operands
                    .get(k)
                    .and_then(|v| packed.get(v))
                    .cloned()
                    .ok_or_else(|| CompileError::Unsupported {
                        node: name.clone(),
                        op: node.op.name(),
                        reason: "an operand is a constant tensor or not lowerable; fold it first"
                            .into(),
                    })
            };
            let range_of = |k: usize| -> Range {
                operands
                    .get(k)
                    .and_then(|v| ranges.get(v))
                    .copied()
                    .unwrap_or(Range {
                        min: -1.0,
                        max: 1.0,
                    })
            };
            let unsupported = |reason: &str| CompileError::Unsupported {
                node: name.clone(),
                op: node.op.name(),
                reason: reason.to_string(),
            };
            let mut lowered_act: Option<Lowered> = None;
            let first_instr = b.plan.instrs.len();
            let operand_cts: Vec<CtId> = operands
                .iter()
                .filter_map(|v| packed.get(v))
                .flat_map(|p| p.cts.iter().copied())
                .collect();
            let result: Option<GridLayout> = match &node.op {
                Op::Input {
                    name: input_name,
                    shape,
                } => {
                    let (c, h, w) = grid_dims(shape);
                    let layout = GridLayout::contiguous(c, h, w, slots).map_err(|message| {
                        CompileError::TooLarge {
                            node: name.clone(),
                            elements: numel,
                            slots,
                            what: format!("model input: {message}"),
                        }
                    })?;
                    let index = b.plan.inputs.len() as u32;
                    let cts = (0..layout.cts.len() as u32)
                        .map(|ct| b.emit(CtOp::Input { input: index, ct }))
                        .collect();
                    let layout = layout.with_cts(cts);
                    b.plan.inputs.push(layout.signature(input_name, shape));
                    Some(layout)
                }
                Op::Constant { .. } => None,
                // The element order is unchanged; a later Conv reinterprets the grid (`as_grid`).
                Op::Reshape { .. } => Some(arg(0)?),
                Op::Dense { weight, bias } => {
                    let in_shape = g.shape(operands[0])?.to_vec();
                    let (outs, ins) = (weight.shape[0], weight.shape[1]);
                    let lead = numel / outs.max(1);
                    let full_bias: Vec<f64> =
                        (0..lead).flat_map(|_| bias.iter().copied()).collect();
                    let scale = relu_scale(ValueId::of(id))?;
                    let x = arg(0)?;
                    let p = match x.as_packed() {
                        Some(p) => lower_linear(
                            &mut b,
                            p,
                            dense_matrix(weight, &in_shape),
                            full_bias,
                            &name,
                            scale,
                            &mut prescaled,
                            ValueId::of(id),
                        )?,
                        None => {
                            let k = scale.unwrap_or(1.0);
                            if let Some(m) = scale {
                                prescaled.insert(ValueId::of(id), m);
                            }
                            let bias_k: Vec<f64> = full_bias.iter().map(|v| v / k).collect();
                            lower_dense_layout(
                                &mut b,
                                &x,
                                lead * outs,
                                |r, e| {
                                    if r / outs == e / ins {
                                        weight.data[(r % outs) * ins + e % ins] / k
                                    } else {
                                        0.0
                                    }
                                },
                                Some(&bias_k),
                                &name,
                            )?
                        }
                    };
                    Some(GridLayout::flat(p.ct, p.numel, p.period))
                }
                Op::Conv {
                    weight,
                    bias,
                    strides,
                    pads,
                    dilations,
                } => {
                    let in_shape = g.shape(operands[0])?.to_vec();
                    let [1, c, h, w] = in_shape[..] else {
                        return Err(unsupported("convolution input must be [1, C, H, W]"));
                    };
                    if weight.shape.len() != 4 || weight.shape[1] != c {
                        return Err(unsupported(
                            "grouped convolutions are not supported (group must be 1)",
                        ));
                    }
                    let geom = ConvGeometry {
                        in_c: c,
                        in_h: h,
                        in_w: w,
                        out_c: weight.shape[0],
                        k_h: weight.shape[2],
                        k_w: weight.shape[3],
                        stride: *strides,
                        pads: *pads,
                        dilation: *dilations,
                    };
                    let chosen = state
                        .conv_choices
                        .get(&id)
                        .map(|c| c.chosen)
                        .unwrap_or(ConvStrategy::Packed);
                    block_has_conv = true;
                    let x = arg(0)?.as_grid(c, h, w).ok_or_else(|| {
                        unsupported("the convolution's input is not laid out as a [C, H, W] grid")
                    })?;
                    if chosen == ConvStrategy::Hft {
                        // The frequency-domain lowering takes unscaled weights (no prescaled ReLU).
                        Some(lower_conv_hft(&mut b, &x, &geom, weight, bias, &name)?)
                    } else {
                        let scale = relu_scale(ValueId::of(id))?;
                        if let Some(m) = scale {
                            prescaled.insert(ValueId::of(id), m);
                        }
                        Some(lower_conv_gapped(
                            &mut b,
                            &x,
                            &geom,
                            weight,
                            bias,
                            1.0 / scale.unwrap_or(1.0),
                            &name,
                        )?)
                    }
                }
                Op::BatchNorm {
                    scale,
                    bias,
                    mean,
                    var,
                    epsilon,
                } => {
                    let x = arg(0)?;
                    let channels = out_shape.get(1).copied().unwrap_or(1);
                    let per = numel / channels.max(1);
                    let k_of = |e: usize| {
                        let ch = (e / per) % channels;
                        (ch, scale[ch] / (var[ch] + epsilon).sqrt())
                    };
                    let mut cts = Vec::with_capacity(x.cts.len());
                    for (k, &ct) in x.cts.iter().enumerate() {
                        let mul = per_element(&x, k, |e| k_of(e).1);
                        let add = per_element(&x, k, |e| {
                            let (ch, m) = k_of(e);
                            bias[ch] - mean[ch] * m
                        });
                        let cm = b
                            .constant(format!("{name}.scale"), fhec_ir::plan::ConstData::Real(mul));
                        let ca = b
                            .constant(format!("{name}.shift"), fhec_ir::plan::ConstData::Real(add));
                        let t = b.mul_plain(ct, cm);
                        cts.push(b.add_plain(t, ca));
                    }
                    Some(x.with_cts(cts))
                }
                Op::BinaryConst {
                    kind,
                    constant,
                    constant_is_lhs,
                } => {
                    let x = arg(0)?;
                    let in_shape = g.shape(operands[0])?.to_vec();
                    if in_shape != out_shape {
                        return Err(unsupported(
                            "the constant broadcasts the tensor to a larger shape",
                        ));
                    }
                    let scalar = constant.as_scalar();
                    let flat = match scalar {
                        Some(_) => Vec::new(),
                        None => broadcast_to(constant, &out_shape)
                            .ok_or_else(|| unsupported("constant does not broadcast"))?,
                    };
                    let mut cts = Vec::with_capacity(x.cts.len());
                    for (k, &ct) in x.cts.iter().enumerate() {
                        let mut vec_of = |f: &dyn Fn(f64) -> f64| {
                            let v = per_element(&x, k, |e| f(flat[e]));
                            b.constant(format!("{name}.c"), fhec_ir::plan::ConstData::Real(v))
                        };
                        let out =
                            match (kind, constant_is_lhs, scalar) {
                                (BinaryKind::Add, _, Some(s)) => b.add_const(ct, s),
                                (BinaryKind::Sub, false, Some(s)) => b.add_const(ct, -s),
                                (BinaryKind::Mul, _, Some(s)) => b.mul_const(ct, s),
                                (BinaryKind::Div, false, Some(s)) if s != 0.0 => {
                                    b.mul_const(ct, 1.0 / s)
                                }
                                (BinaryKind::Sub, true, Some(s)) => {
                                    let n = b.emit(CtOp::Neg { x: ct });
                                    b.add_const(n, s)
                                }
                                (BinaryKind::Add, _, None) | (BinaryKind::Sub, false, None) => {
                                    let sign = if *kind == BinaryKind::Sub { -1.0 } else { 1.0 };
                                    let c = vec_of(&|v| sign * v);
                                    b.add_plain(ct, c)
                                }
                                (BinaryKind::Sub, true, None) => {
                                    let c = vec_of(&|v| v);
                                    let n = b.emit(CtOp::Neg { x: ct });
                                    b.add_plain(n, c)
                                }
                                (BinaryKind::Mul, _, None) => {
                                    let c = vec_of(&|v| v);
                                    b.mul_plain(ct, c)
                                }
                                (BinaryKind::Div, false, None) => {
                                    let c = vec_of(&|v| if v == 0.0 { 0.0 } else { 1.0 / v });
                                    b.mul_plain(ct, c)
                                }
                                _ => return Err(unsupported(
                                    "division by an encrypted value has no polynomial form here",
                                )),
                            };
                        cts.push(out);
                    }
                    Some(x.with_cts(cts))
                }
                Op::Binary { kind } => {
                    let (x, y) = (arg(0)?, arg(1)?);
                    let shapes_equal = g.shape(operands[0])? == g.shape(operands[1])?;
                    if !shapes_equal || x.with_cts(y.cts.clone()) != y {
                        return Err(unsupported(
                            "elementwise ops of two encrypted tensors need equal shapes and layouts",
                        ));
                    }
                    let mut cts = Vec::with_capacity(x.cts.len());
                    for (&a, &c) in x.cts.iter().zip(&y.cts) {
                        cts.push(match kind {
                            BinaryKind::Add => b.add(a, c),
                            BinaryKind::Sub => b.sub(a, c),
                            BinaryKind::Mul => b.mul_ct(a, c),
                            BinaryKind::Div => {
                                return Err(unsupported(
                                    "division by an encrypted value has no polynomial form here",
                                ))
                            }
                        });
                    }
                    Some(x.with_cts(cts))
                }
                Op::Relu => {
                    let pre = operands.first().and_then(|v| prescaled.get(v)).copied();
                    let target = relu_targets.get(&id);
                    let mut s = settings;
                    if let Some(t) = target {
                        s.budget.relu = t.max_error;
                    }
                    let mut l = lower_relu(&mut b, &arg(0)?, range_of(0), s, &name, pre)?;
                    if let (Some(t), Some(c)) = (target, l.choices.first_mut()) {
                        c.what += &format!(
                            " (budget: alone it moves the output by {:.1e}, a block's MAE by {:.1e})",
                            t.output_effect, t.mae_effect
                        );
                        if !t.correction.is_empty() {
                            let mean = t.correction.iter().sum::<f64>() / t.correction.len() as f64;
                            c.what += &format!(
                                "; mean error corrected per {} ({} values, mean {mean:.1e})",
                                if t.correction_inner > 1 {
                                    "channel"
                                } else {
                                    "element"
                                },
                                t.correction.len()
                            );
                        }
                    }
                    if let Some(t) = target.filter(|t| !t.correction.is_empty()) {
                        let inner = t.correction_inner.max(1);
                        l.out = add_per_element(
                            &mut b,
                            &l.out,
                            |e| t.correction.get(e / inner).copied().unwrap_or(0.0),
                            &name,
                        );
                    }
                    let p = l.out.clone();
                    lowered_act = Some(l);
                    Some(p)
                }
                Op::Tanh => {
                    let l = lower_odd_fn(
                        &mut b,
                        &arg(0)?,
                        range_of(0),
                        settings,
                        &name,
                        "tanh",
                        f64::tanh,
                        0.0,
                        operands.first().and_then(|v| prescaled.get(v)).copied(),
                    )?;
                    let p = l.out.clone();
                    lowered_act = Some(l);
                    Some(p)
                }
                Op::Sigmoid => {
                    let l = lower_odd_fn(
                        &mut b,
                        &arg(0)?,
                        range_of(0),
                        settings,
                        &name,
                        "sigmoid",
                        |x| 1.0 / (1.0 + (-x).exp()) - 0.5,
                        0.5,
                        operands.first().and_then(|v| prescaled.get(v)).copied(),
                    )?;
                    let p = l.out.clone();
                    lowered_act = Some(l);
                    Some(p)
                }
                Op::Clip { min, max } => {
                    block_has_clip = true;
                    let l = lower_clip(&mut b, &arg(0)?, range_of(0), *min, *max, settings, &name)?;
                    let p = l.out.clone();
                    lowered_act = Some(l);
                    Some(p)
                }
                #[allow(
                    unreachable_patterns,
                    reason = "the IR's op set grows; new ops are refused until lowered"
                )]
                other => {
                    return Err(unsupported(&format!(
                        "op {} has no CKKS lowering yet",
                        other.name()
                    )))
                }
            };
            let Some(p) = result else { continue };
            let depth = segment_depth(&b.plan.instrs[first_instr..], &operand_cts, &p.cts);
            for ct in &operand_cts {
                let h = level_hints.entry(*ct).or_insert(0);
                *h = (*h).max(depth);
            }
            let is_act = matches!(node.op, Op::Relu | Op::Tanh | Op::Sigmoid);
            if let Some(l) = lowered_act {
                approximations.extend(l.choices);
                b.plan.domains.extend(l.domains);
                // A staged approximation (CompG, composite minimax) is refreshed at its stage
                // boundaries: the stage's depth replaces the whole node's there.
                for (ct, stage_depth) in l.checkpoints {
                    level_hints.insert(ct, stage_depth);
                }
                relu_variants.extend(l.variants);
            }
            let is_output = output_nodes.contains(&id);
            // The Gym surrogate (the MLP standing in for the action clip) is one block, as in the
            // paper's Table I: recognised by its node names, or the clip it replaces.
            let in_surrogate =
                name.contains("surrogate") || state.options.model_name.contains("surrogate");
            if (is_act && !in_surrogate) || is_output {
                let block = if is_output && (block_has_clip || in_surrogate) {
                    "gym surrogate".to_string()
                } else if block_has_conv {
                    conv_blocks += 1;
                    format!("conv block {conv_blocks}")
                } else if is_output && !is_act {
                    "output".to_string()
                } else {
                    linear_blocks += 1;
                    format!("linear block {linear_blocks}")
                };
                b.plan.blocks.push(BlockMarker {
                    name: block,
                    ir_node: name.clone(),
                    tensor: p.signature(&name, &out_shape),
                });
                block_has_conv = false;
                block_has_clip = false;
            }
            packed.insert(ValueId::of(id), p);
        }
        for out in g.outputs() {
            let p = packed
                .get(&out.value)
                .cloned()
                .ok_or_else(|| CompileError::Unsupported {
                    node: out.name.clone(),
                    op: "output",
                    reason: "the graph output is a constant".into(),
                })?;
            let shape = g.shape(out.value)?.to_vec();
            b.plan.outputs.push(p.signature(&out.name, &shape));
        }
        state.approximations = approximations;
        state.level_hints = level_hints;
        state.relu_variants = relu_variants;
        state.plan = Some(b.finish());
        state.managed = false;
        Ok(())
    }
}
