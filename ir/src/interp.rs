//! The plaintext reference interpreter: every op evaluated directly in f64, one frame at a time.
//! It is the numerical ground truth the compiled circuit is compared with.

use std::collections::BTreeMap;

use crate::error::IrError;
use crate::graph::{Graph, NodeId, ValueId};
use crate::op::Op;
use crate::shape::infer_shapes;
use crate::tensor::{broadcast_zip, Tensor};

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
    if inputs.len() != graph.inputs().len() {
        return Err(IrError::InputCount {
            expected: graph.inputs().len(),
            got: inputs.len(),
        });
    }
    let mut trace = Trace::default();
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
    for id in graph.topo_order()? {
        let node = graph.node(id)?;
        if matches!(node.op, Op::Input { .. }) {
            continue;
        }
        let operands = graph.operands(id)?;
        let args = operands
            .iter()
            .map(|v| {
                trace.get(*v).ok_or(IrError::UnknownSlot {
                    node: v.node,
                    slot: v.slot,
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        let out = eval_op(&node.op, &args).map_err(|e| match e {
            IrError::OpShape { op, message } => IrError::Shape {
                node: Some(id),
                name: node.name.clone(),
                op,
                message,
            },
            other => other,
        })?;
        trace.values.insert(ValueId::of(id), out);
    }
    Ok(trace)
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
            let mut data = Vec::with_capacity(out_shape.iter().product());
            for row in args[0].data.chunks(ins) {
                for (w, b) in weight.data.chunks(ins).zip(bias) {
                    data.push(w.iter().zip(row).map(|(a, x)| a * x).sum::<f64>() + b);
                }
            }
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
    // Tap-major order: for each (output channel, input channel, tap) the valid output range is
    // computed once, so the inner loop over output columns has no padding branches (calibration
    // and the compile report run this over many frames of the full model).
    let mut out = vec![0.0; n * o * oh * ow];
    // Output positions p (along one axis) whose input index p*stride + k*dilation - pad is in [0, len).
    let valid = |k: usize, stride: usize, dilation: usize, pad: usize, len: usize, outs: usize| {
        let offset = (k * dilation) as isize - pad as isize;
        let first = if offset >= 0 {
            0
        } else {
            ((-offset) as usize).div_ceil(stride)
        };
        let last = if len as isize - offset <= 0 {
            0
        } else {
            (((len as isize - offset - 1) as usize) / stride + 1).min(outs)
        };
        (first.min(last), last, offset)
    };
    for b in 0..n {
        for oc in 0..o {
            let plane = &mut out[(b * o + oc) * oh * ow..(b * o + oc + 1) * oh * ow];
            plane.fill(bias[oc]);
            for ic in 0..c {
                let image = &x.data[(b * c + ic) * h * w..(b * c + ic + 1) * h * w];
                for ky in 0..kh {
                    let (y0, y1, dy) = valid(ky, strides[0], dilations[0], pads[0], h, oh);
                    for kx in 0..kw {
                        let (x0, x1, dx) = valid(kx, strides[1], dilations[1], pads[1], w, ow);
                        let wv = weight.data[((oc * c + ic) * kh + ky) * kw + kx];
                        for y in y0..y1 {
                            let iy = (y * strides[0]) as isize + dy;
                            let row = &image[iy as usize * w..(iy as usize + 1) * w];
                            let out_row = &mut plane[y * ow..(y + 1) * ow];
                            for (xo, acc) in (x0..x1).zip(&mut out_row[x0..x1]) {
                                let ix = ((xo * strides[1]) as isize + dx) as usize;
                                *acc += wv * row[ix];
                            }
                        }
                    }
                }
            }
        }
    }
    Tensor {
        shape: out_shape.to_vec(),
        data: out,
    }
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
