//! Convolutions. The packed lowering works on gapped, multiplexed layouts ([`lower_conv_gapped`]):
//! each kernel tap is one rotation shared by every output position. [`conv_matrix`] (the sparse matrix
//! on the flat packing) stays for cost estimates and tests; [`conv_direct`] is the f64 reference.

use std::collections::BTreeMap;

use fhec_ir::plan::{ConstData, ConstRun};
use fhec_ir::Tensor;

use super::builder::CircuitBuilder;
use super::layout::GridLayout;
use super::linear::{emit_diagonal_sum, SparseMatrix};
use crate::error::CompileError;

/// Geometry of one 2-D convolution (batch 1, group 1).
#[derive(Clone, Debug, PartialEq)]
pub struct ConvGeometry {
    pub in_c: usize,
    pub in_h: usize,
    pub in_w: usize,
    pub out_c: usize,
    pub k_h: usize,
    pub k_w: usize,
    pub stride: [usize; 2],
    /// [top, left, bottom, right]
    pub pads: [usize; 4],
    pub dilation: [usize; 2],
}

impl ConvGeometry {
    pub fn out_h(&self) -> usize {
        (self.in_h + self.pads[0] + self.pads[2] - self.dilation[0] * (self.k_h - 1) - 1)
            / self.stride[0]
            + 1
    }
    pub fn out_w(&self) -> usize {
        (self.in_w + self.pads[1] + self.pads[3] - self.dilation[1] * (self.k_w - 1) - 1)
            / self.stride[1]
            + 1
    }
}

/// The convolution's matrix: rows are flat output indices (o, y, x), columns flat input indices.
pub fn conv_matrix(g: &ConvGeometry, weight: &Tensor) -> SparseMatrix {
    let (oh, ow) = (g.out_h(), g.out_w());
    let mut entries = Vec::new();
    for o in 0..g.out_c {
        for c in 0..g.in_c {
            for ky in 0..g.k_h {
                for kx in 0..g.k_w {
                    let w = weight.data[((o * g.in_c + c) * g.k_h + ky) * g.k_w + kx];
                    if w == 0.0 {
                        continue;
                    }
                    for y in 0..oh {
                        let iy =
                            (y * g.stride[0] + ky * g.dilation[0]) as isize - g.pads[0] as isize;
                        if iy < 0 || iy as usize >= g.in_h {
                            continue;
                        }
                        for x in 0..ow {
                            let ix = (x * g.stride[1] + kx * g.dilation[1]) as isize
                                - g.pads[1] as isize;
                            if ix < 0 || ix as usize >= g.in_w {
                                continue;
                            }
                            let row = (o * oh + y) * ow + x;
                            let col = (c * g.in_h + iy as usize) * g.in_w + ix as usize;
                            entries.push((row, col, w));
                        }
                    }
                }
            }
        }
    }
    SparseMatrix {
        rows: g.out_c * oh * ow,
        cols: g.in_c * g.in_h * g.in_w,
        entries,
    }
}

/// Direct convolution in f64 (the independent reference for tests): input flat [C, H, W].
pub fn conv_direct(g: &ConvGeometry, weight: &Tensor, bias: &[f64], x: &[f64]) -> Vec<f64> {
    let (oh, ow) = (g.out_h(), g.out_w());
    let mut out = vec![0.0; g.out_c * oh * ow];
    for o in 0..g.out_c {
        for y in 0..oh {
            for xx in 0..ow {
                let mut acc = bias.get(o).copied().unwrap_or(0.0);
                for c in 0..g.in_c {
                    for ky in 0..g.k_h {
                        for kx in 0..g.k_w {
                            let iy = (y * g.stride[0] + ky * g.dilation[0]) as isize
                                - g.pads[0] as isize;
                            let ix = (xx * g.stride[1] + kx * g.dilation[1]) as isize
                                - g.pads[1] as isize;
                            if iy >= 0
                                && ix >= 0
                                && (iy as usize) < g.in_h
                                && (ix as usize) < g.in_w
                            {
                                acc += weight.data[((o * g.in_c + c) * g.k_h + ky) * g.k_w + kx]
                                    * x[(c * g.in_h + iy as usize) * g.in_w + ix as usize];
                            }
                        }
                    }
                }
                out[(o * oh + y) * ow + xx] = acc;
            }
        }
    }
    out
}

/// Plaintext diagonals keyed by (output ciphertext, input ciphertext, rotation), as strided runs.
pub type RunDiagonals = BTreeMap<(usize, usize, usize), Vec<ConstRun>>;

/// The diagonals of a convolution from layout `input` to layout `output` (from
/// [`GridLayout::conv_output`]), weights multiplied by `scale`. Output (co, y, x) at slot
/// base_out(co) + y*RS + x*CS reads input (ci, y*s_h + ky*d_h - p_t, x*s_w + kx*d_w - p_l), so the
/// rotation `input slot - output slot` depends only on (co, ci, ky, kx): one run per (co, ci, ky, kx,
/// output row) holds that weight on the valid output slots, zero elsewhere (the gaps stay zero; taps
/// that fall into the padding are left out).
pub fn conv_diagonals(
    g: &ConvGeometry,
    weight: &Tensor,
    scale: f64,
    input: &GridLayout,
    output: &GridLayout,
) -> RunDiagonals {
    let period = input.replica_period.max(1) as i64;
    let (oh, ow) = (g.out_h(), g.out_w());
    // Valid output columns [lo, hi) for each kx (input column inside the image).
    let x_range = |kx: usize| -> (usize, usize) {
        let off = (kx * g.dilation[1]) as i64 - g.pads[1] as i64;
        let s = g.stride[1] as i64;
        let lo = if off >= 0 { 0 } else { (-off + s - 1) / s };
        let hi = (g.in_w as i64 - 1 - off).div_euclid(s) + 1;
        (lo.max(0) as usize, hi.clamp(0, ow as i64) as usize)
    };
    let mut diags: RunDiagonals = BTreeMap::new();
    for co in 0..g.out_c {
        let po = output.places[co];
        for ci in 0..g.in_c {
            let pi = input.places[ci];
            for ky in 0..g.k_h {
                let dy = (ky * g.dilation[0]) as i64 - g.pads[0] as i64;
                for kx in 0..g.k_w {
                    let w = weight.data[((co * g.in_c + ci) * g.k_h + ky) * g.k_w + kx] * scale;
                    let (x_lo, x_hi) = x_range(kx);
                    if w == 0.0 || x_lo >= x_hi {
                        continue;
                    }
                    let dx = (kx * g.dilation[1]) as i64 - g.pads[1] as i64;
                    let delta = (pi.base as i64 - po.base as i64
                        + dy * input.row_step as i64
                        + dx * input.col_step as i64)
                        .rem_euclid(period) as usize;
                    let runs = diags.entry((po.ct, pi.ct, delta)).or_default();
                    for y in 0..oh {
                        let iy = (y * g.stride[0]) as i64 + dy;
                        if iy < 0 || iy >= g.in_h as i64 {
                            continue;
                        }
                        runs.push(ConstRun::uniform(
                            po.base + y * output.row_step + x_lo * output.col_step,
                            output.col_step,
                            x_hi - x_lo,
                            w,
                        ));
                    }
                }
            }
        }
    }
    diags.retain(|_, r| !r.is_empty());
    diags
}

/// Emits a convolution in the gapped, multiplexed layout (see [`GridLayout::conv_output`]): a sum of
/// rotations of the input ciphertexts times the diagonals, BSGS over the rotations, and the bias at the
/// valid slots. Weights and bias are multiplied by `scale`.
pub fn lower_conv_gapped(
    b: &mut CircuitBuilder,
    x: &GridLayout,
    g: &ConvGeometry,
    weight: &Tensor,
    bias: &[f64],
    scale: f64,
    label: &str,
) -> Result<GridLayout, CompileError> {
    let slots = b.plan.slots;
    let out = x
        .conv_output(g, slots)
        .map_err(|message| CompileError::TooLarge {
            node: label.to_string(),
            elements: g.out_c * g.out_h() * g.out_w(),
            slots,
            what: format!("convolution output: {message}"),
        })?;
    let diags = conv_diagonals(g, weight, scale, x, &out);
    let len = out.replica_period;
    let mut cts = emit_diagonal_sum(b, &x.cts, out.cts.len(), diags, len, label)?;
    for (k, ct) in cts.iter_mut().enumerate() {
        let mut runs = Vec::new();
        for (co, p) in out.places.iter().enumerate() {
            let v = bias.get(co).copied().unwrap_or(0.0) * scale;
            if p.ct != k || v == 0.0 {
                continue;
            }
            for y in 0..out.height {
                runs.push(ConstRun::uniform(
                    p.base + y * out.row_step,
                    out.col_step,
                    out.width,
                    v,
                ));
            }
        }
        if !runs.is_empty() {
            let c = b.constant(format!("{label}.bias{k}"), ConstData::Runs { len, runs });
            *ct = b.add_plain(*ct, c);
        }
    }
    Ok(out.with_cts(cts))
}
