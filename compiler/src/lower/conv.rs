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

/// Plaintext diagonals keyed by (output ciphertext, input ciphertext, rotation), as strided runs. A
/// rotation is signed, any representative modulo the input's period (convolutions use the one
/// nearest zero, so a tap's row and column offsets stay a 2-D box for the BSGS split).
pub type RunDiagonals = BTreeMap<(usize, usize, i64), Vec<ConstRun>>;

/// The representative of `d` modulo `period` in (-period/2, period/2].
fn centered(d: i64, period: i64) -> i64 {
    let r = d.rem_euclid(period);
    if 2 * r > period {
        r - period
    } else {
        r
    }
}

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
                    let delta = centered(
                        pi.base as i64 - po.base as i64
                            + dy * input.row_step as i64
                            + dx * input.col_step as i64,
                        period,
                    );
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
    let (mut cts, out) = match copies_plan(x, &out, &diags, slots) {
        Some(plan) => {
            let y = emit_with_copies(b, x.cts[0], &plan, diags, out.replica_period, label)?;
            let out = GridLayout {
                replica_period: out.replica_period / plan.regions(),
                ..out
            };
            (vec![y], out)
        }
        None => {
            let len = out.replica_period;
            (
                emit_diagonal_sum(b, &x.cts, out.cts.len(), diags, len, label)?,
                out,
            )
        }
    };
    add_conv_bias(b, &mut cts, &out, bias, scale, label);
    Ok(out.with_cts(cts))
}

/// Adds each output ciphertext's bias (times `scale`) at its valid slots.
fn add_conv_bias(
    b: &mut CircuitBuilder,
    cts: &mut [fhec_ir::plan::CtId],
    out: &GridLayout,
    bias: &[f64],
    scale: f64,
    label: &str,
) {
    let len = out.replica_period;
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
}

/// Shifted copies of a convolution's input that let one product serve several rotations (the
/// empty slots of a sparse layout do the work of extra diagonals). With `R` regions of `F = L / R`
/// slots of the output period L, region k computes the partial sum over the rotations
/// `d' + c_k` (d' in the reduced set), reading copy k of the input, which holds the input's slot
/// sigma at `sigma - t_k`, `t_k = c_k - k F`; a rotate-and-add fold over the regions sums them, and
/// the output repeats every F slots. `translates[j]` is the offset `c` of doubling step j (region k
/// = the bits of k), so the copies cost one rotate-and-add per doubling, as does the fold.
#[derive(Clone, Debug, PartialEq)]
pub struct CopiesPlan {
    pub translates: Vec<i64>,
    /// Region size F.
    pub region: usize,
    /// Region of each rotation of the convolution, and its reduced rotation d - c_k.
    pub assign: BTreeMap<i64, (usize, i64)>,
}

impl CopiesPlan {
    pub fn regions(&self) -> usize {
        1 << self.translates.len()
    }

    /// c_k: the sum of the translates of k's bits.
    fn offset(&self, k: usize) -> i64 {
        self.translates
            .iter()
            .enumerate()
            .filter(|(j, _)| k >> j & 1 == 1)
            .map(|(_, c)| c)
            .sum()
    }
}

/// Greedy split of the sorted rotation set `deltas` by translate `c`: a rotation whose `d - c` is
/// already kept goes to the upper half (reduced to `d - c`), else it is kept. Returns the kept set
/// and, per rotation, (upper half?, reduced rotation).
fn split_by_translate(deltas: &[i64], c: i64) -> (Vec<i64>, Vec<(bool, i64)>) {
    let mut kept = std::collections::BTreeSet::new();
    let mut assign = Vec::with_capacity(deltas.len());
    for &d in deltas {
        if kept.contains(&(d - c)) {
            assign.push((true, d - c));
        } else {
            kept.insert(d);
            assign.push((false, d));
        }
    }
    (kept.into_iter().collect(), assign)
}

/// The copies plan with the fewest rotations (copies + BSGS over the reduced rotations + folds), if
/// it beats the plain diagonal sum: one input and one output ciphertext, the output's data inside
/// the first region, the copies sharing no input slot. At most 4 regions (2 doublings).
pub fn copies_plan(
    x: &GridLayout,
    out: &GridLayout,
    diags: &RunDiagonals,
    slots: usize,
) -> Option<CopiesPlan> {
    use super::linear::{best_split, split_rotations};
    if x.cts.len() != 1 || out.cts.len() != 1 || diags.is_empty() {
        return None;
    }
    let keys: Vec<(usize, usize, i64)> = diags.keys().copied().collect();
    let plain = split_rotations(&keys, best_split(&keys));
    let out_end = out
        .places
        .iter()
        .map(|p| p.base + out.span())
        .max()
        .unwrap_or(0);
    let deltas: Vec<i64> = keys.iter().map(|k| k.2).collect();
    let bs = best_split(&keys) as i64;
    let span =
        deltas.iter().max().copied().unwrap_or(0) - deltas.iter().min().copied().unwrap_or(0);
    // Candidate translates: whole giant steps (image rows, for a convolution) and small offsets
    // (columns), up to the rotations' spread.
    let mut candidates: Vec<i64> = (1..=64).filter(|c| *c <= span).collect();
    let mut m = 1;
    while m * bs <= span && m <= 64 {
        candidates.push(m * bs);
        m += 1;
    }
    let mut best: Option<(usize, CopiesPlan)> = None;
    let mut level: Vec<(Vec<i64>, Vec<i64>)> = vec![(deltas.clone(), Vec::new())];
    for doublings in 1..=2usize {
        let regions = 1usize << doublings;
        let region = out.replica_period / regions;
        if region == 0 || out_end > region || !out.replica_period.is_multiple_of(regions) {
            break;
        }
        // Extend the best few reduced sets of the previous level by one more translate.
        let mut next: Vec<(usize, Vec<i64>, Vec<i64>)> = Vec::new();
        for (set, translates) in &level {
            for &c in &candidates {
                let (kept, _) = split_by_translate(set, c);
                let k: Vec<(usize, usize, i64)> = kept.iter().map(|&d| (0, 0, d)).collect();
                next.push((split_rotations(&k, bs as usize), kept, {
                    let mut t = translates.clone();
                    t.push(c);
                    t
                }));
            }
        }
        next.sort_by_key(|e| e.0);
        next.truncate(4);
        for (_, kept, translates) in &next {
            let Some(plan) = build_copies_plan(&deltas, translates, region, x, slots) else {
                continue;
            };
            let k: Vec<(usize, usize, i64)> = kept.iter().map(|&d| (0, 0, d)).collect();
            let cost = split_rotations(&k, best_split(&k)) + 2 * doublings;
            if cost < plain && best.as_ref().is_none_or(|b| cost < b.0) {
                best = Some((cost, plan));
            }
        }
        level = next.into_iter().map(|(_, k, t)| (k, t)).collect();
    }
    best.map(|b| b.1)
}

/// The region and reduced rotation of every rotation for these translates (applied in turn), if
/// the copies of `x` they need share no slot.
fn build_copies_plan(
    deltas: &[i64],
    translates: &[i64],
    region: usize,
    x: &GridLayout,
    slots: usize,
) -> Option<CopiesPlan> {
    let mut assign: BTreeMap<i64, (usize, i64)> = deltas.iter().map(|&d| (d, (0, d))).collect();
    let mut set: Vec<i64> = deltas.to_vec();
    for (j, &c) in translates.iter().enumerate() {
        let (kept, halves) = split_by_translate(&set, c);
        let moved: BTreeMap<i64, (bool, i64)> = set.iter().copied().zip(halves).collect();
        for v in assign.values_mut() {
            if let Some(&(upper, reduced)) = moved.get(&v.1) {
                if upper {
                    *v = (v.0 | 1 << j, reduced);
                }
            }
        }
        set = kept;
    }
    let plan = CopiesPlan {
        translates: translates.to_vec(),
        region,
        assign,
    };
    // Copy k holds the input's slot sigma at sigma - t_k (mod the input's period).
    let period = x.replica_period as i64;
    if region as i64 * plan.regions() as i64 > slots as i64 {
        return None;
    }
    let mut used = vec![false; x.replica_period];
    for run in x.runs_of(0) {
        for q in 0..run.count {
            let sigma = (run.slot_start + q * run.slot_step) as i64;
            for k in 0..plan.regions() {
                let t = plan.offset(k) - (k * region) as i64;
                let at = (sigma - t).rem_euclid(period) as usize;
                if std::mem::replace(&mut used[at], true) {
                    return None;
                }
            }
        }
    }
    Some(plan)
}

/// Emits the convolution's diagonal sum through the copies of `plan`: the copies of `x` (one
/// rotate-and-add per doubling), the BSGS sum over the reduced rotations with each diagonal moved
/// into its region, then the fold over the regions. `len` is the output period before the fold.
fn emit_with_copies(
    b: &mut CircuitBuilder,
    x: fhec_ir::plan::CtId,
    plan: &CopiesPlan,
    diags: RunDiagonals,
    len: usize,
    label: &str,
) -> Result<fhec_ir::plan::CtId, CompileError> {
    let mut copies = x;
    for (j, &c) in plan.translates.iter().enumerate() {
        let t = c - ((1usize << j) * plan.region) as i64;
        let r = b.rotate(copies, t, None);
        copies = b.add(copies, r);
    }
    emit_regions(b, copies, plan, diags, len, label)
}

/// The BSGS sum over the reduced rotations of `plan` on `copies` (the input with its copies in
/// place), each diagonal moved into its region, then the fold over the regions.
fn emit_regions(
    b: &mut CircuitBuilder,
    copies: fhec_ir::plan::CtId,
    plan: &CopiesPlan,
    diags: RunDiagonals,
    len: usize,
    label: &str,
) -> Result<fhec_ir::plan::CtId, CompileError> {
    let mut reduced: RunDiagonals = BTreeMap::new();
    for ((_, _, d), runs) in diags {
        let Some(&(k, dr)) = plan.assign.get(&d) else {
            continue;
        };
        let lift = k * plan.region;
        reduced
            .entry((0, 0, dr))
            .or_default()
            .extend(runs.into_iter().map(|mut r| {
                r.start = (r.start + lift) % len;
                r
            }));
    }
    let mut y = emit_diagonal_sum(b, &[copies], 1, reduced, len, label)?
        .pop()
        .ok_or_else(|| CompileError::Invalid {
            what: format!("convolution {label}"),
            message: "no output".into(),
        })?;
    let mut step = plan.region;
    while step < len {
        let r = b.rotate(y, step as i64, None);
        y = b.add(y, r);
        step *= 2;
    }
    Ok(y)
}
