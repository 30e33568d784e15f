//! The plaintext reference interpreter: every op evaluated directly in f64, one frame at a time.
//! It is the numerical ground truth the compiled circuit is compared with.

use std::collections::BTreeMap;

use crate::error::IrError;
use crate::graph::{Graph, NodeId, ValueId};
use crate::op::Op;
use crate::shape::infer_shapes;
use crate::tensor::{broadcast_zip, numel, Tensor};

/// Every value computed during one run, by value id (graph inputs included).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trace {
    values: BTreeMap<ValueId, Tensor>,
}

impl Trace {
    /// The value computed for `value`, if it was computed.
    pub fn get(&self, value: ValueId) -> Option<&Tensor> {
        self.values.get(&value)
    }

    /// The first output of node `node`.
    pub fn node_output(&self, node: NodeId) -> Option<&Tensor> {
        self.get(ValueId::of(node))
    }

    /// All computed values in value-id order.
    pub fn iter(&self) -> impl Iterator<Item = (&ValueId, &Tensor)> {
        self.values.iter()
    }
}

/// Runs the graph on one frame (one tensor per graph input, in order) and returns the graph outputs in
/// order.
pub fn interpret(graph: &Graph, inputs: &[Tensor]) -> Result<Vec<Tensor>, IrError> {
    let trace = interpret_trace(graph, inputs)?;
    graph
        .outputs()
        .iter()
        .map(|o| {
            trace.get(o.value).cloned().ok_or(IrError::UnknownSlot {
                node: o.value.node,
                slot: o.value.slot,
            })
        })
        .collect()
}

/// Runs the graph on one frame and keeps every intermediate value (for calibration and per-block error).
pub fn interpret_trace(graph: &Graph, inputs: &[Tensor]) -> Result<Trace, IrError> {
    let mut traces = interpret_traces(graph, std::slice::from_ref(&inputs.to_vec()))?;
    traces.pop().ok_or(IrError::InputCount {
        expected: graph.inputs().len(),
        got: 0,
    })
}

/// Runs the graph on several frames in lockstep (op by op, every frame) and returns one trace per
/// frame, each exactly what [`interpret_trace`] gives for that frame. Dense layers run over all the
/// frames at once, so their weights are read from memory once per batch rather than once per frame
/// (the full navigation model's first Dense holds 69 MB of weights).
pub fn interpret_traces(graph: &Graph, frames: &[Vec<Tensor>]) -> Result<Vec<Trace>, IrError> {
    let mut traces = vec![Trace::default(); frames.len()];
    for (inputs, trace) in frames.iter().zip(&mut traces) {
        if inputs.len() != graph.inputs().len() {
            return Err(IrError::InputCount {
                expected: graph.inputs().len(),
                got: inputs.len(),
            });
        }
        for (&id, tensor) in graph.inputs().iter().zip(inputs) {
            let node = graph.node(id)?;
            let expected = graph.shape(ValueId::of(id))?;
            if tensor.shape != expected {
                return Err(IrError::InputShape {
                    name: node.name.clone(),
                    expected: expected.to_vec(),
                    got: tensor.shape.clone(),
                });
            }
            trace.values.insert(ValueId::of(id), tensor.clone());
        }
    }
    for id in graph.topo_order()? {
        let node = graph.node(id)?;
        if matches!(node.op, Op::Input { .. }) {
            continue;
        }
        let operands = graph.operands(id)?;
        let located = |e: IrError| match e {
            IrError::OpShape { op, message } => IrError::Shape {
                node: Some(id),
                name: node.name.clone(),
                op,
                message,
            },
            other => other,
        };
        let outs = match &node.op {
            Op::Dense { weight, bias } if traces.len() > 1 => {
                let xs = traces
                    .iter()
                    .map(|t| operand_values(t, &operands).map(|a| a[0]))
                    .collect::<Result<Vec<_>, _>>()?;
                dense_frames(&node.op, weight, bias, &xs).map_err(located)?
            }
            op => traces
                .iter()
                .map(|t| eval_op(op, &operand_values(t, &operands)?).map_err(located))
                .collect::<Result<Vec<_>, _>>()?,
        };
        for (trace, out) in traces.iter_mut().zip(outs) {
            trace.values.insert(ValueId::of(id), out);
        }
    }
    Ok(traces)
}

/// The values of `operands` in `trace`.
fn operand_values<'t>(trace: &'t Trace, operands: &[ValueId]) -> Result<Vec<&'t Tensor>, IrError> {
    operands
        .iter()
        .map(|v| {
            trace.get(*v).ok_or(IrError::UnknownSlot {
                node: v.node,
                slot: v.slot,
            })
        })
        .collect()
}

/// A Dense layer on one input per frame (each [rows, ins] or any shape with `ins` innermost).
fn dense_frames(
    op: &Op,
    weight: &Tensor,
    bias: &[f64],
    xs: &[&Tensor],
) -> Result<Vec<Tensor>, IrError> {
    let shapes: Vec<Vec<usize>> = xs
        .iter()
        .map(|x| infer_shapes(op, &[x.shape.as_slice()]).map(|mut v| v.swap_remove(0)))
        .collect::<Result<_, _>>()?;
    let ins = weight.shape[1];
    // Every input row of every frame is one vector of the product.
    let rows: Vec<&[f64]> = xs.iter().flat_map(|x| x.data.chunks(ins)).collect();
    let mut out = vec![0.0; rows.len() * bias.len()];
    dense_product(&weight.data, ins, bias, &rows, &mut out);
    let mut outs = Vec::with_capacity(xs.len());
    let mut rest = out.as_slice();
    for shape in shapes {
        let (mine, tail) = rest.split_at(numel(&shape));
        rest = tail;
        outs.push(Tensor::new(shape, mine.to_vec())?);
    }
    Ok(outs)
}

/// `out[v * outs + r] = (sum_i w[r][i] * x_v[i]) + bias[r]` for every vector `x_v` of `xs`, with each
/// sum taken in index order starting from -0.0 (what `Iterator::sum` of f64 does), so the result is
/// bitwise the serial dot product. Speed comes from independent sums in flight at once (two weight
/// rows times four vectors) and from walking the columns in chunks, so that a chunk of every vector
/// stays in cache while all the weight rows pass over it.
fn dense_product(w: &[f64], ins: usize, bias: &[f64], xs: &[&[f64]], out: &mut [f64]) {
    const COLS: usize = 1024;
    let outs = bias.len();
    out.fill(-0.0);
    for c0 in (0..ins).step_by(COLS.max(1)) {
        let c1 = (c0 + COLS).min(ins);
        let wrow = |r: usize| &w[r * ins + c0..r * ins + c1];
        let xseg = |v: usize| &xs[v][c0..c1];
        let mut r = 0;
        while r < outs {
            let rn = if r + 2 <= outs { 2 } else { 1 };
            let mut v = 0;
            while v < xs.len() {
                let vn = (xs.len() - v).min(4);
                match (rn, vn) {
                    (2, 4) => tile::<2, 4>(
                        [wrow(r), wrow(r + 1)],
                        [xseg(v), xseg(v + 1), xseg(v + 2), xseg(v + 3)],
                        out,
                        outs,
                        r,
                        v,
                    ),
                    (2, _) => {
                        for u in v..v + vn {
                            tile::<2, 1>([wrow(r), wrow(r + 1)], [xseg(u)], out, outs, r, u);
                        }
                    }
                    (_, 4) => tile::<1, 4>(
                        [wrow(r)],
                        [xseg(v), xseg(v + 1), xseg(v + 2), xseg(v + 3)],
                        out,
                        outs,
                        r,
                        v,
                    ),
                    _ => {
                        for u in v..v + vn {
                            tile::<1, 1>([wrow(r)], [xseg(u)], out, outs, r, u);
                        }
                    }
                }
                v += vn;
            }
            r += rn;
        }
    }
    for o in out.chunks_mut(outs.max(1)) {
        for (o, b) in o.iter_mut().zip(bias) {
            *o += b;
        }
    }
}

/// Continues the R x F partial sums `out[(v0 + f) * outs + r0 + r]` over one column chunk.
fn tile<const R: usize, const F: usize>(
    w: [&[f64]; R],
    x: [&[f64]; F],
    out: &mut [f64],
    outs: usize,
    r0: usize,
    v0: usize,
) {
    let n = w[0].len();
    let w = w.map(|s| &s[..n]);
    let x = x.map(|s| &s[..n]);
    let mut acc = [[0.0f64; F]; R];
    for (r, a) in acc.iter_mut().enumerate() {
        for (f, a) in a.iter_mut().enumerate() {
            *a = out[(v0 + f) * outs + r0 + r];
        }
    }
    for i in 0..n {
        for r in 0..R {
            let wv = w[r][i];
            for f in 0..F {
                acc[r][f] += wv * x[f][i];
            }
        }
    }
    for (r, a) in acc.iter().enumerate() {
        for (f, a) in a.iter().enumerate() {
            out[(v0 + f) * outs + r0 + r] = *a;
        }
    }
}

/// Evaluates one op on concrete operands (also used by constant folding).
pub fn eval_op(op: &Op, args: &[&Tensor]) -> Result<Tensor, IrError> {
    let shapes: Vec<&[usize]> = args.iter().map(|t| t.shape.as_slice()).collect();
    let out_shape = infer_shapes(op, &shapes)?.swap_remove(0);
    let map = |f: &dyn Fn(f64) -> f64| {
        Tensor::new(
            out_shape.clone(),
            args[0].data.iter().map(|&x| f(x)).collect(),
        )
    };
    match op {
        Op::Input { name, .. } => Err(IrError::OpShape {
            op: op.name(),
            message: format!(
                "graph input \"{name}\" has no value to evaluate; it is supplied by the caller"
            ),
        }),
        Op::Constant { value } => Ok(value.clone()),
        Op::Conv {
            weight,
            bias,
            strides,
            pads,
            dilations,
        } => Ok(conv2d(
            args[0], weight, bias, *strides, *pads, *dilations, &out_shape,
        )),
        Op::BatchNorm {
            scale,
            bias,
            mean,
            var,
            epsilon,
        } => {
            let x = args[0];
            let channels = x.shape[1];
            let inner: usize = x.shape[2..].iter().product();
            let mut data = x.data.clone();
            for (i, v) in data.iter_mut().enumerate() {
                let c = (i / inner) % channels;
                *v = scale[c] * (*v - mean[c]) / (var[c] + epsilon).sqrt() + bias[c];
            }
            Tensor::new(out_shape, data)
        }
        Op::Dense { weight, bias } => {
            let ins = weight.shape[1];
            let rows: Vec<&[f64]> = args[0].data.chunks(ins.max(1)).collect();
            let mut data = vec![0.0; rows.len() * bias.len()];
            dense_product(&weight.data, ins, bias, &rows, &mut data);
            Tensor::new(out_shape, data)
        }
        Op::Binary { kind } => broadcast_zip(args[0], args[1], |a, b| kind.apply(a, b)),
        Op::BinaryConst {
            kind,
            constant,
            constant_is_lhs,
        } => {
            if *constant_is_lhs {
                broadcast_zip(constant, args[0], |a, b| kind.apply(a, b))
            } else {
                broadcast_zip(args[0], constant, |a, b| kind.apply(a, b))
            }
        }
        Op::Relu => map(&|x| x.max(0.0)),
        Op::Tanh => map(&f64::tanh),
        Op::Sigmoid => map(&|x| 1.0 / (1.0 + (-x).exp())),
        Op::Clip { min, max } => map(&|x| x.clamp(*min, *max)),
        Op::Reshape { .. } => args[0].reshaped(out_shape),
    }
}

/// Direct 2-D convolution (cross-correlation, as ONNX and torch define it) with zero padding.
///
/// Each output is its bias plus the products of the taps in (input channel, ky, kx) order, taps in
/// the padding left out (not added as zeros), every addition rounded separately: the same sums, in
/// the same order, as the textbook loop. For speed the input is first split by column phase (for
/// stride s, columns p, p+s, p+2s, ... of each row stored contiguously), so the inputs of one tap
/// for consecutive outputs are contiguous; the outputs of a row are then accumulated in blocks of
/// [`CONV_BLOCK`] held in registers across all the taps.
fn conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: &[f64],
    strides: [usize; 2],
    pads: [usize; 4],
    dilations: [usize; 2],
    out_shape: &[usize],
) -> Tensor {
    let (n, c, h, w) = (x.shape[0], x.shape[1], x.shape[2], x.shape[3]);
    let (o, kh, kw) = (weight.shape[0], weight.shape[2], weight.shape[3]);
    let (oh, ow) = (out_shape[2], out_shape[3]);
    let (sh, sw) = (strides[0].max(1), strides[1].max(1));
    let mut out = vec![0.0; n * o * oh * ow];
    // Column-phase split: `split[((b*c + ic)*sw + p)*h*wd + iy*wd + j]` = x[b, ic, iy, j*sw + p].
    let wd = w.div_ceil(sw);
    let mut split = vec![0.0; n * c * sw * h * wd];
    for (plane, image) in x.data.chunks(h * w).enumerate().take(n * c) {
        for p in 0..sw {
            let base = (plane * sw + p) * h * wd;
            for iy in 0..h {
                let row = &image[iy * w..(iy + 1) * w];
                let dst = &mut split[base + iy * wd..base + (iy + 1) * wd];
                for (d, v) in dst.iter_mut().zip(row.iter().skip(p).step_by(sw)) {
                    *d = *v;
                }
            }
        }
    }
    // Per kx: the column phase, the offset in split columns, and the outputs [x0, x1) whose input
    // column is inside the image.
    let column = |kx: usize| {
        let dx = (kx * dilations[1]) as isize - pads[1] as isize;
        let p = dx.rem_euclid(sw as isize) as usize;
        let off = dx.div_euclid(sw as isize);
        let cols = (w.saturating_sub(p)).div_ceil(sw) as isize; // split columns of phase p
        let x0 = (-off).clamp(0, ow as isize) as usize;
        let x1 = (cols - off).clamp(0, ow as isize) as usize;
        (p, off, x0, x1.max(x0))
    };
    let columns: Vec<(usize, isize, usize, usize)> = (0..kw).map(column).collect();
    // Outputs every kx reaches: the interior, where no tap is skipped for a column reason.
    let inner0 = columns.iter().map(|c| c.2).max().unwrap_or(0);
    let inner1 = columns.iter().map(|c| c.3).min().unwrap_or(ow).max(inner0);
    // Per tap: its weight and the split index of output column 0's input (`base + xo` is the
    // input of output column xo, non-negative for the columns of that kx's range).
    let has_edges = inner0 > 0 || inner1 < ow;
    let row_shift = (sh * wd) as isize;
    // The taps of one output channel with every ky inside the image (most rows): built once per
    // channel for output row 0 (`base + y * row_shift` is then row y's), in order.
    let mut all_taps: Vec<(f64, isize, usize, usize)> = Vec::with_capacity(c * kh * kw);
    let mut taps: Vec<(f64, isize)> = Vec::with_capacity(c * kh * kw);
    let mut edge_taps: Vec<(f64, isize, usize, usize)> = Vec::with_capacity(c * kh * kw);
    // Taps of (b, oc) whose ky passes `keep`, for output row 0's bases shifted by `shift`.
    let tap_list = |b: usize,
                    oc: usize,
                    shift: isize,
                    keep: &dyn Fn(usize) -> bool,
                    out: &mut Vec<(f64, isize, usize, usize)>| {
        out.clear();
        for ic in 0..c {
            for ky in (0..kh).filter(|&ky| keep(ky)) {
                let dy = (ky * dilations[0]) as isize - pads[0] as isize;
                for (kx, &(p, off, x0, x1)) in columns.iter().enumerate() {
                    let wv = weight.data[((oc * c + ic) * kh + ky) * kw + kx];
                    let plane = (((b * c + ic) * sw + p) * h * wd) as isize;
                    out.push((wv, plane + dy * wd as isize + off + shift, x0, x1));
                }
            }
        }
    };
    let mut all_bases: Vec<(f64, isize)> = Vec::with_capacity(c * kh * kw);
    for b in 0..n {
        for oc in 0..o {
            tap_list(b, oc, 0, &|_| true, &mut all_taps);
            all_bases.clear();
            all_bases.extend(all_taps.iter().map(|&(wv, base, _, _)| (wv, base)));
            for y in 0..oh {
                let iy0 = (y * sh) as isize - pads[0] as isize;
                let iy_last = iy0 + (kh.saturating_sub(1) * dilations[0]) as isize;
                // This row's taps, their edge form, and the shift of their bases.
                let (row_taps, row_edges, shift) = if iy0 >= 0 && iy_last < h as isize {
                    (&all_bases, &all_taps, y as isize * row_shift)
                } else {
                    let keep = |ky: usize| {
                        let iy = iy0 + (ky * dilations[0]) as isize;
                        iy >= 0 && iy < h as isize
                    };
                    tap_list(b, oc, y as isize * row_shift, &keep, &mut edge_taps);
                    taps.clear();
                    taps.extend(edge_taps.iter().map(|&(wv, base, _, _)| (wv, base)));
                    (&taps, &edge_taps, 0)
                };
                let out_row =
                    &mut out[((b * o + oc) * oh + y) * ow..((b * o + oc) * oh + y + 1) * ow];
                if has_edges {
                    let edge = |xo: usize| -> f64 {
                        let mut acc = bias[oc];
                        for &(wv, base, x0, x1) in row_edges {
                            if (x0..x1).contains(&xo) {
                                acc += wv * split[(base + shift + xo as isize) as usize];
                            }
                        }
                        acc
                    };
                    for (xo, v) in out_row.iter_mut().enumerate().take(inner0) {
                        *v = edge(xo);
                    }
                    for (xo, v) in out_row.iter_mut().enumerate().skip(inner1) {
                        *v = edge(xo);
                    }
                }
                let mut xo = inner0;
                while xo + CONV_BLOCK <= inner1 {
                    let start = shift + xo as isize;
                    conv_block::<CONV_BLOCK>(row_taps, &split, bias[oc], start, &mut out_row[xo..]);
                    xo += CONV_BLOCK;
                }
                while xo < inner1 {
                    let start = shift + xo as isize;
                    conv_block::<1>(row_taps, &split, bias[oc], start, &mut out_row[xo..]);
                    xo += 1;
                }
            }
        }
    }
    Tensor {
        shape: out_shape.to_vec(),
        data: out,
    }
}

/// Output columns accumulated together in registers by [`conv2d`].
const CONV_BLOCK: usize = 8;

/// `out[l] = bias + sum over taps of w * split[base + start + l]` for l < N, taps in order.
fn conv_block<const N: usize>(
    taps: &[(f64, isize)],
    split: &[f64],
    bias: f64,
    start: isize,
    out: &mut [f64],
) {
    let mut acc = [bias; N];
    for &(wv, base) in taps {
        let first = (base + start) as usize;
        let src = &split[first..first + N];
        for l in 0..N {
            acc[l] += wv * src[l];
        }
    }
    out[..N].copy_from_slice(&acc);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::op::BinaryKind;

    #[test]
    fn conv_with_padding_matches_hand_computation() {
        // 1x1x2x2 input, one 2x2 kernel of ones, pad 1 on every side: each output sums the input pixels
        // under the window, so the corners see one pixel and the centre all four.
        let mut g = Graph::new();
        let x = g.add_input("x", vec![1, 1, 2, 2]);
        let weight = Tensor::new(vec![1, 1, 2, 2], vec![1.0; 4]).unwrap();
        let conv = Op::Conv {
            weight,
            bias: vec![0.5],
            strides: [1, 1],
            pads: [1, 1, 1, 1],
            dilations: [1, 1],
        };
        let y = g.add_node("conv", conv, &[x]).unwrap();
        g.add_output("y", y).unwrap();
        let input = Tensor::new(vec![1, 1, 2, 2], vec![1., 2., 3., 4.]).unwrap();
        let out = interpret(&g, &[input]).unwrap();
        assert_eq!(out[0].shape, vec![1, 1, 3, 3]);
        assert_eq!(
            out[0].data,
            vec![1.5, 3.5, 2.5, 4.5, 10.5, 6.5, 3.5, 7.5, 4.5]
        );
    }

    #[test]
    fn dense_and_constant_lhs_division() {
        let mut g = Graph::new();
        let x = g.add_input("x", vec![1, 2]);
        let weight = Tensor::new(vec![2, 2], vec![1., 2., 3., 4.]).unwrap();
        let d = g
            .add_node(
                "fc",
                Op::Dense {
                    weight,
                    bias: vec![1., -1.],
                },
                &[x],
            )
            .unwrap();
        let inv = Op::BinaryConst {
            kind: BinaryKind::Div,
            constant: Tensor::scalar(1.0),
            constant_is_lhs: true,
        };
        let r = g.add_node("inv", inv, &[d]).unwrap();
        g.add_output("y", r).unwrap();
        let trace = interpret_trace(&g, &[Tensor::new(vec![1, 2], vec![1., 1.]).unwrap()]).unwrap();
        assert_eq!(trace.get(d).unwrap().data, vec![4., 6.]);
        assert_eq!(trace.get(r).unwrap().data, vec![0.25, 1.0 / 6.0]);
    }

    /// Deterministic values in [-1, 1) with some exact zeros (an LCG; no dependency needed).
    fn values(n: usize, seed: u64) -> Vec<f64> {
        let mut state = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let v = ((state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0;
                if state.is_multiple_of(7) {
                    0.0
                } else {
                    v
                }
            })
            .collect()
    }

    /// The textbook convolution: per output, bias then the valid taps in (ic, ky, kx) order.
    #[expect(
        clippy::needless_range_loop,
        reason = "the textbook loop, index by index"
    )]
    fn conv_textbook(
        x: &Tensor,
        weight: &Tensor,
        bias: &[f64],
        strides: [usize; 2],
        pads: [usize; 4],
        dilations: [usize; 2],
        out_shape: &[usize],
    ) -> Vec<f64> {
        let (n, c, h, w) = (x.shape[0], x.shape[1], x.shape[2], x.shape[3]);
        let (o, kh, kw) = (weight.shape[0], weight.shape[2], weight.shape[3]);
        let (oh, ow) = (out_shape[2], out_shape[3]);
        let mut out = Vec::new();
        for b in 0..n {
            for oc in 0..o {
                for y in 0..oh {
                    for xo in 0..ow {
                        let mut acc = bias[oc];
                        for ic in 0..c {
                            for ky in 0..kh {
                                for kx in 0..kw {
                                    let iy = (y * strides[0] + ky * dilations[0]) as isize
                                        - pads[0] as isize;
                                    let ix = (xo * strides[1] + kx * dilations[1]) as isize
                                        - pads[1] as isize;
                                    if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                        continue;
                                    }
                                    acc += weight.data[((oc * c + ic) * kh + ky) * kw + kx]
                                        * x.data
                                            [((b * c + ic) * h + iy as usize) * w + ix as usize];
                                }
                            }
                        }
                        out.push(acc);
                    }
                }
            }
        }
        out
    }

    #[test]
    fn blocked_conv_is_bitwise_the_textbook_loop() {
        // Strides 1-3, paddings (asymmetric too), dilation, kernels wider than the padded input
        // on one side, widths around the register block: every output bit for bit.
        // (input shape, weight shape, strides, pads, dilations)
        type Case = ([usize; 4], [usize; 4], [usize; 2], [usize; 4], [usize; 2]);
        let cases: &[Case] = &[
            ([2, 3, 9, 23], [4, 3, 3, 3], [1, 1], [1, 1, 1, 1], [1, 1]),
            ([1, 1, 50, 150], [3, 1, 8, 8], [2, 2], [0, 0, 0, 0], [1, 1]),
            ([1, 2, 11, 20], [2, 2, 4, 4], [2, 3], [2, 0, 1, 3], [1, 1]),
            ([1, 2, 7, 17], [3, 2, 3, 3], [1, 2], [0, 2, 0, 1], [2, 2]),
            ([1, 1, 5, 5], [1, 1, 5, 5], [1, 1], [4, 4, 4, 4], [1, 1]),
            ([1, 3, 6, 9], [2, 3, 2, 5], [3, 3], [1, 1, 0, 2], [1, 2]),
        ];
        for (k, &(xs, ws, strides, pads, dilations)) in cases.iter().enumerate() {
            let x = Tensor::new(xs.to_vec(), values(xs.iter().product(), k as u64)).unwrap();
            let weight =
                Tensor::new(ws.to_vec(), values(ws.iter().product(), 100 + k as u64)).unwrap();
            let bias = values(ws[0], 200 + k as u64);
            let op = Op::Conv {
                weight: weight.clone(),
                bias: bias.clone(),
                strides,
                pads,
                dilations,
            };
            let got = eval_op(&op, &[&x]).unwrap();
            let want = conv_textbook(&x, &weight, &bias, strides, pads, dilations, &got.shape);
            assert_eq!(got.data.len(), want.len(), "case {k}");
            for (i, (a, b)) in got.data.iter().zip(&want).enumerate() {
                assert_eq!(a.to_bits(), b.to_bits(), "case {k} output {i}: {a} vs {b}");
            }
        }
    }

    #[test]
    fn dense_over_frames_is_bitwise_the_serial_dot_product() {
        // 1..=9 frames (every tile shape and remainder), rows odd, inputs longer than one column
        // chunk: each output equals the serial `sum` of products plus the bias, bit for bit, in
        // `eval_op` (one frame) and in the lockstep run over frames.
        let (rows, ins) = (7, 2500);
        let weight = Tensor::new(vec![rows, ins], values(rows * ins, 1)).unwrap();
        let bias = values(rows, 2);
        let mut g = Graph::new();
        let x = g.add_input("x", vec![1, ins]);
        let op = Op::Dense {
            weight: weight.clone(),
            bias: bias.clone(),
        };
        let d = g.add_node("fc", op.clone(), &[x]).unwrap();
        g.add_output("y", d).unwrap();
        for frames in 1..=9 {
            let inputs: Vec<Vec<Tensor>> = (0..frames)
                .map(|f| vec![Tensor::new(vec![1, ins], values(ins, 10 + f as u64)).unwrap()])
                .collect();
            let traces = interpret_traces(&g, &inputs).unwrap();
            for (f, (input, trace)) in inputs.iter().zip(&traces).enumerate() {
                let want: Vec<f64> = weight
                    .data
                    .chunks(ins)
                    .zip(&bias)
                    .map(|(w, b)| {
                        w.iter()
                            .zip(&input[0].data)
                            .map(|(a, x)| a * x)
                            .sum::<f64>()
                            + b
                    })
                    .collect();
                let single = eval_op(&op, &[&input[0]]).unwrap();
                for (r, want) in want.iter().enumerate() {
                    let batched = trace.get(d).unwrap().data[r];
                    assert_eq!(
                        batched.to_bits(),
                        want.to_bits(),
                        "{frames} frames, frame {f}, row {r}"
                    );
                    assert_eq!(
                        single.data[r].to_bits(),
                        want.to_bits(),
                        "one frame, row {r}"
                    );
                }
            }
        }
    }

    #[test]
    fn wrong_input_shape_is_an_error() {
        let mut g = Graph::new();
        let x = g.add_input("x", vec![1, 3]);
        let r = g.add_node("r", Op::Relu, &[x]).unwrap();
        g.add_output("y", r).unwrap();
        let err = interpret(&g, &[Tensor::zeros(vec![1, 4])]).unwrap_err();
        assert_eq!(
            err,
            IrError::InputShape {
                name: "x".into(),
                expected: vec![1, 3],
                got: vec![1, 4]
            }
        );
    }
}
