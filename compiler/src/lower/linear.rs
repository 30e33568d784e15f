//! Plaintext-weight matrix-vector products on the flat packing: the generalised diagonal method with
//! baby-step giant-step (BSGS) and hoisted baby-step rotations.
//!
//! With the input replicated every d_in slots and the output every d_out slots (powers of two):
//! - d_out >= d_in: y = sum_i diag_i * rot(x, i) for i < d_in, diag_i[j] = W[j][(j+i) mod d_in];
//! - d_out <  d_in: z = sum_i diag_i * rot(x, i) for i < d_out over d_in-long diagonals, then
//!   log2(d_in/d_out) rotate-and-add folds sum the d_in/d_out partial results.
//!   (Halevi-Shoup's hybrid method.)
//!
//! Zero diagonals are skipped, so a convolution's sparse matrix costs only its nonzero diagonals.
//! BSGS: i = g*b + s; the baby rotations rot(x, s) share one hoisted decomposition, each giant group
//! is rotated once, and the diagonals are pre-rotated by -g*b.

use std::collections::{BTreeMap, BTreeSet};

use fhec_ir::plan::{ConstData, ConstRun, CtId};

use super::builder::{CircuitBuilder, Packed};
use super::conv::RunDiagonals;
use super::layout::GridLayout;
use crate::error::CompileError;

/// A sparse matrix: rows x cols with (row, col, weight) entries (duplicates add up).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SparseMatrix {
    pub rows: usize,
    pub cols: usize,
    pub entries: Vec<(usize, usize, f64)>,
}

impl SparseMatrix {
    /// Dense y = M x (f64 reference).
    pub fn apply(&self, x: &[f64]) -> Vec<f64> {
        let mut y = vec![0.0; self.rows];
        for &(r, c, w) in &self.entries {
            y[r] += w * x[c];
        }
        y
    }
}

/// The nonzero generalised diagonals of `m` for the given input/output periods, keyed by index i.
pub fn diagonals(m: &SparseMatrix, d_in: usize, d_out: usize) -> BTreeMap<usize, Vec<f64>> {
    let len = d_in.max(d_out);
    let mut diags: BTreeMap<usize, Vec<f64>> = BTreeMap::new();
    for &(r, c, w) in &m.entries {
        if w == 0.0 {
            continue;
        }
        let delta = (c % d_in + d_in - r % d_in) % d_in;
        let (i, j) = if d_out >= d_in {
            (delta, r)
        } else {
            (delta % d_out, r + (delta / d_out) * d_out)
        };
        diags.entry(i).or_insert_with(|| vec![0.0; len])[j] += w;
    }
    diags.retain(|_, v| v.iter().any(|x| *x != 0.0));
    diags
}

/// The BSGS baby-step count minimising baby + giant rotations for these diagonal indices.
pub fn best_baby_step(indices: &BTreeSet<usize>, k: usize) -> usize {
    let mut best = (usize::MAX, 1);
    let mut b = 1;
    while b <= k.max(1) {
        let babies: BTreeSet<usize> = indices.iter().map(|i| i % b).collect();
        let giants: BTreeSet<usize> = indices.iter().map(|i| i / b).collect();
        let cost =
            babies.iter().filter(|s| **s != 0).count() + giants.iter().filter(|g| **g != 0).count();
        if cost < best.0 {
            best = (cost, b);
        }
        b *= 2;
    }
    best.1
}

/// Predicted operation counts of a matvec: (rotations, plaintext multiplications).
/// Diagonals whose entries cancel exactly are counted too (only the index set is built, not the
/// diagonals: cost estimates of large layers stay cheap).
pub fn matvec_counts(m: &SparseMatrix, d_in: usize, d_out: usize) -> (usize, usize) {
    let idx: BTreeSet<usize> = m
        .entries
        .iter()
        .filter(|e| e.2 != 0.0)
        .map(|&(r, c, _)| {
            let delta = (c % d_in + d_in - r % d_in) % d_in;
            if d_out >= d_in {
                delta
            } else {
                delta % d_out
            }
        })
        .collect();
    let k = d_in.min(d_out);
    let b = best_baby_step(&idx, k);
    let babies = idx
        .iter()
        .map(|i| i % b)
        .filter(|s| *s != 0)
        .collect::<BTreeSet<_>>()
        .len();
    let giants = idx
        .iter()
        .map(|i| i / b)
        .filter(|g| *g != 0)
        .collect::<BTreeSet<_>>()
        .len();
    let folds = if d_out < d_in {
        (d_in / d_out).trailing_zeros() as usize
    } else {
        0
    };
    (babies + giants + folds, idx.len())
}

/// Power of two at least n (and at least 1).
pub fn pow2_at_least(n: usize) -> usize {
    n.max(1).next_power_of_two()
}

fn rotate_vec(v: &[f64], steps: i64) -> Vec<f64> {
    let n = v.len() as i64;
    (0..v.len())
        .map(|j| v[((j as i64 + steps).rem_euclid(n)) as usize])
        .collect()
}

/// Emits y = M x + bias. `x.period` must be a power of two >= m.cols; the result has period
/// pow2(m.rows) (or `min_out_period` if larger).
pub fn lower_matvec(
    b: &mut CircuitBuilder,
    x: Packed,
    m: &SparseMatrix,
    bias: Option<&[f64]>,
    label: &str,
    min_out_period: usize,
) -> Result<Packed, CompileError> {
    let slots = b.plan.slots;
    let d_in = x.period;
    let d_out = pow2_at_least(m.rows).max(min_out_period);
    if d_in < m.cols || !d_in.is_power_of_two() {
        return Err(CompileError::Invalid {
            what: format!("matvec {label}"),
            message: format!("input period {d_in} does not hold {} columns", m.cols),
        });
    }
    let len = d_in.max(d_out);
    if len > slots {
        return Err(CompileError::TooLarge {
            node: label.to_string(),
            elements: len,
            slots,
            what: "matrix-vector product".into(),
        });
    }
    let diags = diagonals(m, d_in, d_out);
    let idx: BTreeSet<usize> = diags.keys().copied().collect();
    let k = d_in.min(d_out);
    let bs = best_baby_step(&idx, k);
    let hoist = b.new_hoist_group();
    let mut baby: BTreeMap<usize, fhec_ir::plan::CtId> = BTreeMap::new();
    for s in idx.iter().map(|i| i % bs).collect::<BTreeSet<_>>() {
        let r = b.rotate(x.ct, s as i64, Some(hoist));
        baby.insert(s, r);
    }
    let mut giant_terms = Vec::new();
    let mut giants: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for &i in &idx {
        giants.entry(i / bs).or_default().push(i);
    }
    for (g, members) in giants {
        let shift = (g * bs) as i64;
        let mut terms = Vec::new();
        for i in members {
            let diag = &diags[&i];
            let pre = rotate_vec(diag, -shift);
            let c = b.constant(format!("{label}.diag{i}"), ConstData::Real(pre));
            terms.push(b.mul_plain(baby[&(i % bs)], c));
        }
        if let Some(inner) = b.sum(terms) {
            giant_terms.push(b.rotate(inner, shift, None));
        }
    }
    let mut y = match b.sum(giant_terms) {
        Some(y) => y,
        None => {
            // An all-zero matrix: x * 0 keeps the value a ciphertext.
            let c = b.constant(format!("{label}.zero"), ConstData::Real(vec![0.0; d_out]));
            b.mul_plain(x.ct, c)
        }
    };
    y = fold_and_add_bias(b, y, d_in, d_out, bias, label);
    Ok(Packed {
        ct: y,
        period: d_out,
        numel: m.rows,
    })
}

/// Emits `out_j = sum over (j, i, d) of diag_(j,i,d) * rot(inputs[i], d)` for j < `n_out`: the
/// multi-ciphertext diagonal method with BSGS. Rotations d = g*bs + s; the baby rotations rot(x_i, s)
/// of each input form one hoisting group shared by every output; each output rotates once per giant
/// step g, after summing over the inputs (diagonals pre-shifted by g*bs). `bs` minimises the rotation
/// count. Diagonals have period `len`; an output without diagonals is an encrypted zero.
pub fn emit_diagonal_sum(
    b: &mut CircuitBuilder,
    inputs: &[CtId],
    n_out: usize,
    diags: RunDiagonals,
    len: usize,
    label: &str,
) -> Result<Vec<CtId>, CompileError> {
    let first = *inputs.first().ok_or_else(|| CompileError::Invalid {
        what: format!("linear map {label}"),
        message: "no input ciphertext".into(),
    })?;
    let max_delta = diags.keys().map(|k| k.2).max().unwrap_or(0);
    let rotations_for = |bs: usize| -> usize {
        let babies: BTreeSet<(usize, usize)> = diags
            .keys()
            .map(|&(_, i, d)| (i, d % bs))
            .filter(|k| k.1 != 0)
            .collect();
        let giants: BTreeSet<(usize, usize)> = diags
            .keys()
            .map(|&(j, _, d)| (j, d / bs))
            .filter(|k| k.1 != 0)
            .collect();
        babies.len() + giants.len()
    };
    let mut bs = 1;
    let mut best = (rotations_for(1), 1);
    while bs <= max_delta {
        bs *= 2;
        let r = rotations_for(bs);
        if r < best.0 {
            best = (r, bs);
        }
    }
    let bs = best.1;
    let mut baby: BTreeMap<(usize, usize), CtId> = BTreeMap::new();
    let needed: BTreeSet<(usize, usize)> = diags.keys().map(|&(_, i, d)| (i, d % bs)).collect();
    let mut group = None;
    let mut group_input = usize::MAX;
    for &(i, s) in &needed {
        let x = *inputs.get(i).ok_or_else(|| CompileError::Invalid {
            what: format!("linear map {label}"),
            message: format!("diagonal reads input ciphertext {i} of {}", inputs.len()),
        })?;
        if group_input != i {
            group = Some(b.new_hoist_group());
            group_input = i;
        }
        baby.insert((i, s), b.rotate(x, s as i64, group));
    }
    // (output ct, giant step) -> (input ct, rotation, diagonal) of its members.
    type Member = (usize, usize, Vec<ConstRun>);
    let mut by_giant: BTreeMap<(usize, usize), Vec<Member>> = BTreeMap::new();
    for ((j, i, d), runs) in diags {
        by_giant.entry((j, d / bs)).or_default().push((i, d, runs));
    }
    let mut per_out: Vec<Vec<CtId>> = vec![Vec::new(); n_out];
    for ((j, g), members) in by_giant {
        let shift = g * bs;
        let mut terms = Vec::with_capacity(members.len());
        for (i, d, runs) in members {
            let shifted = runs
                .into_iter()
                .map(|mut r| {
                    r.start = (r.start + shift) % len;
                    r
                })
                .collect();
            let c = b.constant(
                format!("{label}.d{j}.{i}.{d}"),
                ConstData::Runs { len, runs: shifted },
            );
            terms.push(b.mul_plain(baby[&(i, d % bs)], c));
        }
        if let (Some(inner), Some(out)) = (b.sum(terms), per_out.get_mut(j)) {
            out.push(b.rotate(inner, shift as i64, None));
        }
    }
    let mut outs = Vec::with_capacity(n_out);
    for (j, terms) in per_out.into_iter().enumerate() {
        outs.push(match b.sum(terms) {
            Some(y) => y,
            None => {
                let c = b.constant(
                    format!("{label}.zero{j}"),
                    ConstData::Runs {
                        len,
                        runs: Vec::new(),
                    },
                );
                b.mul_plain(first, c)
            }
        });
    }
    Ok(outs)
}

/// y = W x + bias for an input in any layout (several ciphertexts, gaps): the hybrid diagonal method
/// on slot positions. `weight(r, e)` is the entry of output r and flat input element e. With the
/// input period P and d_out = pow2(rows): if P >= d_out, diagonal d < d_out holds at slot t = s - d the
/// weight W[t mod d_out][element at s], summed over the inputs, then log2(P/d_out) rotate-and-add folds;
/// otherwise diagonal d < P holds W[r][element at (r + d) mod P] at slot r (no folds). Result: flat,
/// replicated every d_out slots.
pub fn lower_dense_layout(
    b: &mut CircuitBuilder,
    x: &GridLayout,
    rows: usize,
    weight: impl Fn(usize, usize) -> f64,
    bias: Option<&[f64]>,
    label: &str,
) -> Result<Packed, CompileError> {
    let slots = b.plan.slots;
    let period = x.replica_period;
    let d_out = pow2_at_least(rows);
    let len = period.max(d_out);
    if len > slots {
        return Err(CompileError::TooLarge {
            node: label.to_string(),
            elements: rows,
            slots,
            what: "matrix-vector product output".into(),
        });
    }
    let mut diags: RunDiagonals = BTreeMap::new();
    if period >= d_out {
        for (k, _) in x.cts.iter().enumerate() {
            for run in x.runs_of(k) {
                for d in 0..d_out {
                    let values: Vec<f64> = (0..run.count)
                        .map(|q| {
                            let s = run.slot_start + q * run.slot_step;
                            let r = (s + d_out - d % d_out) % d_out;
                            if r < rows {
                                weight(r, run.element_start + q * run.element_step)
                            } else {
                                0.0
                            }
                        })
                        .collect();
                    if values.iter().all(|v| *v == 0.0) {
                        continue;
                    }
                    diags.entry((0, k, d)).or_default().push(ConstRun {
                        start: (run.slot_start + period - d) % period,
                        step: run.slot_step,
                        count: run.count,
                        values,
                    });
                }
            }
        }
    } else {
        // Element at each slot of the (small, replicated) input block.
        for (k, _) in x.cts.iter().enumerate() {
            let mut at_slot: Vec<Option<usize>> = vec![None; period];
            for run in x.runs_of(k) {
                for q in 0..run.count {
                    if let Some(cell) = at_slot.get_mut(run.slot_start + q * run.slot_step) {
                        *cell = Some(run.element_start + q * run.element_step);
                    }
                }
            }
            for d in 0..period {
                let values: Vec<f64> = (0..rows)
                    .map(|r| at_slot[(r + d) % period].map_or(0.0, |e| weight(r, e)))
                    .collect();
                if values.iter().any(|v| *v != 0.0) {
                    diags.entry((0, k, d)).or_default().push(ConstRun {
                        start: 0,
                        step: 1,
                        count: rows,
                        values,
                    });
                }
            }
        }
    }
    let mut y = emit_diagonal_sum(b, &x.cts, 1, diags, len, label)?
        .pop()
        .ok_or_else(|| CompileError::Invalid {
            what: format!("matvec {label}"),
            message: "no output".into(),
        })?;
    y = fold_and_add_bias(b, y, period, d_out, bias, label);
    Ok(Packed {
        ct: y,
        period: d_out,
        numel: rows,
    })
}

/// Folds a diagonal sum whose products repeat every `period` slots down to period `d_out` by
/// rotate-and-add (nothing to fold when `d_out >= period`), then adds the bias on the first `d_out` slots.
fn fold_and_add_bias(
    b: &mut CircuitBuilder,
    mut y: CtId,
    period: usize,
    d_out: usize,
    bias: Option<&[f64]>,
    label: &str,
) -> CtId {
    let mut step = period / 2;
    while step >= d_out {
        let r = b.rotate(y, step as i64, None);
        y = b.add(y, r);
        step /= 2;
    }
    if let Some(bias) = bias {
        if bias.iter().any(|v| *v != 0.0) {
            let mut v = vec![0.0; d_out];
            v[..bias.len().min(d_out)].copy_from_slice(&bias[..bias.len().min(d_out)]);
            let c = b.constant(format!("{label}.bias"), ConstData::Real(v));
            y = b.add_plain(y, c);
        }
    }
    y
}
