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

/// The BSGS decomposition `d = g * bs + s` of a signed rotation, `0 <= s < bs`: (baby s, giant g).
fn split(d: i64, bs: usize) -> (usize, i64) {
    let bs = bs.max(1) as i64;
    (d.rem_euclid(bs) as usize, d.div_euclid(bs))
}

/// Rotations of the BSGS split with baby step `bs` over diagonal keys (output ct, input ct,
/// rotation): the distinct nonzero babies `(i, s)` plus the distinct nonzero giants `(j, g)`.
pub fn split_rotations(keys: &[(usize, usize, i64)], bs: usize) -> usize {
    let mut babies: Vec<(usize, usize)> = keys
        .iter()
        .map(|&(_, i, d)| (i, split(d, bs).0))
        .filter(|k| k.1 != 0)
        .collect();
    let mut giants: Vec<(usize, i64)> = keys
        .iter()
        .map(|&(j, _, d)| (j, split(d, bs).1))
        .filter(|k| k.1 != 0)
        .collect();
    babies.sort_unstable();
    babies.dedup();
    giants.sort_unstable();
    giants.dedup();
    babies.len() + giants.len()
}

/// Largest baby step tried exhaustively by [`best_split`]; above it only powers of two.
const EXHAUSTIVE_BABY_STEPS: usize = 2048;

/// The baby step minimising [`split_rotations`] (ties: the smaller step). Every step up to
/// [`EXHAUSTIVE_BABY_STEPS`] is tried, not only powers of two: a convolution's rotations form a 2-D
/// box `row * R + C` (R and C signed ranges of a few tens), which a step of one image row splits
/// into the column offsets as babies and the row offsets as giants, about `|R| + |C|` rotations
/// where a power of two needs up to twice as many.
pub fn best_split(keys: &[(usize, usize, i64)]) -> usize {
    let max_delta = keys
        .iter()
        .map(|k| k.2.unsigned_abs() as usize)
        .max()
        .unwrap_or(0);
    let mut best = (split_rotations(keys, 1), 1);
    let mut consider = |bs: usize| {
        let r = split_rotations(keys, bs);
        if r < best.0 {
            best = (r, bs);
        }
    };
    for bs in 2..=max_delta.min(EXHAUSTIVE_BABY_STEPS) + 1 {
        consider(bs);
    }
    let mut bs = EXHAUSTIVE_BABY_STEPS.next_power_of_two();
    while bs <= max_delta {
        bs *= 2;
        consider(bs);
    }
    best.1
}

/// Emits `out_j = sum over (j, i, d) of diag_(j,i,d) * rot(inputs[i], d)` for j < `n_out`: the
/// multi-ciphertext diagonal method with BSGS. Rotations d = g*bs + s (d signed, 0 <= s < bs); the
/// baby rotations rot(x_i, s) of each input form one hoisting group shared by every output; each
/// output rotates once per giant step g, after summing over the inputs (diagonals pre-shifted by
/// g*bs). `bs` minimises the rotation count ([`best_split`]). Diagonals have period `len`; an output
/// without diagonals is an encrypted zero.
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
    let keys: Vec<(usize, usize, i64)> = diags.keys().copied().collect();
    let bs = best_split(&keys);
    let mut baby: BTreeMap<(usize, usize), CtId> = BTreeMap::new();
    let needed: BTreeSet<(usize, usize)> =
        diags.keys().map(|&(_, i, d)| (i, split(d, bs).0)).collect();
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
    type Member = (usize, i64, Vec<ConstRun>);
    let mut by_giant: BTreeMap<(usize, i64), Vec<Member>> = BTreeMap::new();
    for ((j, i, d), runs) in diags {
        by_giant
            .entry((j, split(d, bs).1))
            .or_default()
            .push((i, d, runs));
    }
    let mut per_out: Vec<Vec<CtId>> = vec![Vec::new(); n_out];
    let period = len.max(1) as i64;
    for ((j, g), members) in by_giant {
        let shift = g * bs as i64;
        let mut terms = Vec::with_capacity(members.len());
        for (i, d, runs) in members {
            let shifted = runs
                .into_iter()
                .map(|mut r| {
                    r.start = (r.start as i64 + shift).rem_euclid(period) as usize;
                    r
                })
                .collect();
            let c = b.constant(
                format!("{label}.d{j}.{i}.{d}"),
                ConstData::Runs { len, runs: shifted },
            );
            terms.push(b.mul_plain(baby[&(i, split(d, bs).0)], c));
        }
        if let (Some(inner), Some(out)) = (b.sum(terms), per_out.get_mut(j)) {
            out.push(b.rotate(inner, shift, None));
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
    // With the input's data sparse in its period, `copies` shifted copies of it (made by
    // rotate-and-add) let each product serve `copies` rows per slot: diagonal d < d_out / copies of
    // copy r covers rows `s - r * d_out / copies - d` (see `dense_copies`).
    let (copies, copy_shift) = if period >= d_out {
        dense_copies(x, d_out)
    } else {
        (1, 0)
    };
    let mut inputs = x.cts.clone();
    if copies > 1 {
        for ct in &mut inputs {
            let mut step = 1;
            while step < copies {
                let r = b.rotate(*ct, step as i64 * copy_shift, None);
                *ct = b.add(*ct, r);
                step *= 2;
            }
        }
    }
    if period >= d_out {
        let window = d_out / copies;
        for (k, _) in x.cts.iter().enumerate() {
            for copy in 0..copies {
                // Copy `copy` holds the element of slot s at slot s - copy * copy_shift.
                let moved = (-(copy as i64) * copy_shift).rem_euclid(period as i64) as usize;
                for run in x.runs_of(k) {
                    let start = (run.slot_start + moved) % period;
                    for d in 0..window {
                        let values: Vec<f64> = (0..run.count)
                            .map(|q| {
                                let s = start + q * run.slot_step;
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
                        diags.entry((0, k, d as i64)).or_default().push(ConstRun {
                            start: (start + period - d) % period,
                            step: run.slot_step,
                            count: run.count,
                            values,
                        });
                    }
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
                    diags.entry((0, k, d as i64)).or_default().push(ConstRun {
                        start: 0,
                        step: 1,
                        count: rows,
                        values,
                    });
                }
            }
        }
    }
    let mut y = emit_diagonal_sum(b, &inputs, 1, diags, len, label)?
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

/// Most copies of a Dense input worth making: 8 cut a 512-row layer's diagonals from 512 to 64 for
/// 3 rotate-and-adds.
const MAX_DENSE_COPIES: usize = 8;

/// How many shifted copies of the input `x` (period P, data at its layout's slots) a Dense with
/// output period `d_out <= P` can use, and the shift t between consecutive copies: copy r holds the
/// element of slot s at slot `s - r t` (mod P), `t = w - P / R` with `w = d_out / R`, so copy r sits
/// `r (P / R - w)` slots above the data and its rows are offset by `r w` (P / R is a multiple of
/// `d_out`). The largest R (a power of two, at most [`MAX_DENSE_COPIES`]) whose copies share no
/// slot in any ciphertext; (1, 0) when none fits. Each doubling of R costs one rotate-and-add per
/// ciphertext and halves the diagonals (and the BSGS rotations by about 1/sqrt 2).
fn dense_copies(x: &GridLayout, d_out: usize) -> (usize, i64) {
    let period = x.replica_period;
    let mut copies = MAX_DENSE_COPIES.min(d_out);
    while copies > 1 {
        let zone = period / copies;
        let shift = (d_out / copies) as i64 - zone as i64;
        if zone.is_multiple_of(d_out) && copies_disjoint(x, copies, shift) {
            return (copies, shift);
        }
        copies /= 2;
    }
    (1, 0)
}

/// Whether `copies` copies of every ciphertext of `x`, copy r moved by `-r * shift` slots modulo
/// the period, occupy pairwise different slots.
fn copies_disjoint(x: &GridLayout, copies: usize, shift: i64) -> bool {
    let period = x.replica_period as i64;
    for k in 0..x.cts.len() {
        let mut used = vec![false; x.replica_period];
        for run in x.runs_of(k) {
            for q in 0..run.count {
                let s = (run.slot_start + q * run.slot_step) as i64;
                for r in 0..copies as i64 {
                    let at = (s - r * shift).rem_euclid(period) as usize;
                    if std::mem::replace(&mut used[at], true) {
                        return false;
                    }
                }
            }
        }
    }
    true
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
