//! The paper's frequency-domain ("HFT") convolution on the plan's ciphertext ops.
//!
//! Each input channel is a grid of `ly` rows by `lx` columns (powers of two, at least the padded
//! image) inside a block of `block = pow2(ly * row_step)` slots; element (y, x) of the grid sits at slot
//! `block_start + y * row_step + x * col_step` (the *lattice*), every other slot of the block is zero.
//! Several blocks share a ciphertext; all transforms below act on every block at once and never move
//! a value from one block to another, so the blocks transform independently.
//!
//! Per convolution:
//! 1. gather: the input channels are moved into their grid blocks by masked rotations (one rotation
//!    and one 0/1 mask per distinct shift). When a block's content is a single shifted and masked
//!    copy of one input ciphertext (the input already is a grid, e.g. the output of another HFT
//!    convolution), the mask is folded into the first DFT level, which costs no level of its own;
//! 2. the forward 2-D DFT, decimation in frequency: radix-2 stages along x (rotations by
//!    +-h*col_step) and along y (+-h*row_step), three diagonals each, giving the spectrum in
//!    bit-reversed order along both axes; [`STAGES_PER_LEVEL`] consecutive stages are merged into
//!    one level (the composed map is still sparse: 2^(m+1)-1 diagonals along one axis) and emitted
//!    with baby-step giant-step over hoisted rotations;
//! 3. the pointwise product with the filters' spectra (the flipped kernel zero-padded to the grid,
//!    2-D DFT in f64, bit-reversed like the data), summed over input channels in the frequency
//!    domain: channel c of input ciphertext i reaches output block b by one rotation of i by a whole
//!    number of blocks (hoisted per input ciphertext), then one plaintext product per (input
//!    ciphertext, block shift, output ciphertext);
//! 4. the inverse 2-D DFT, decimation in time (bit-reversed in, natural order out), with the 0/1
//!    mask of the valid (strided) output slots folded into its last level;
//! 5. the real part `z + conj(z)` (one conjugation; the 1/2, like the DFT's 1/(lx*ly), is folded
//!    into the spectra) and the bias on the valid slots;
//! 6. stride by rotation: with stride s the valid outputs fill one of s_y * s_x interleaved lanes of
//!    each block, so up to s_y * s_x output ciphertexts are rotated onto distinct lanes and added
//!    into one (no level: every other slot is zero), which divides the ciphertexts that the next
//!    layers process.
//!
//! Cyclic correlation over the grid equals the convolution at every valid output as long as the
//! grid holds the padded image (`ly >= H + pad_top + pad_bottom`, `lx >= W + pad_left + pad_right`):
//! output (u, v) reads grid rows u + ky*dy <= H + pads - 1 < ly, so no valid output wraps around.
//! (The paper pads rows to 256 >= W + k - 1, which also holds the full linear convolution; the
//! valid outputs need only the padded image, and for the policy's layers both give the same powers
//! of two.) The result is a gapped [`GridLayout`]: `row_step = sy * row_step`, `col_step = sx *
//! col_step`, zero on every slot that is not a valid output.
//!
//! Depth: the gather (0 if folded) + ceil(stages / STAGES_PER_LEVEL) + 1 (spectrum) +
//! ceil(stages / STAGES_PER_LEVEL), stages = log2(lx) + log2(ly).

use std::collections::{BTreeMap, BTreeSet};

use fhec_ir::plan::{ConstData, ConstRun, CtId, CtOp, PtId, C64};
use fhec_ir::Tensor;

use super::builder::CircuitBuilder;
use super::conv::ConvGeometry;
use super::layout::{ChannelPlace, GridLayout};
use crate::error::CompileError;

/// Radix-2 stages merged into one level. A merged level of m stages along one axis has 2^(m+1)-1
/// diagonals; with baby-step giant-step it needs 2 (m=1), 4 (m=2), 6 (m=3), 10 (m=4) rotations, so
/// three stages per level cost no more rotations than unmerged stages and take a third of the depth.
pub const STAGES_PER_LEVEL: usize = 3;

/// A linear map on the slot vector given by its nonzero generalised diagonals:
/// `y = sum_k diags[k] * rot(x, k)` (rot to the left, as `CtOp::Rotate`). Each diagonal is periodic:
/// slot s uses element `s % len`, and `len` divides the slot count.
#[derive(Clone, Debug, PartialEq)]
pub struct SlotTransform {
    pub slots: usize,
    /// Rotation offset (normalised into 0..slots) -> diagonal.
    pub diags: BTreeMap<usize, Vec<C64>>,
}

fn tile(v: &[C64], len: usize) -> Vec<C64> {
    (0..len).map(|i| v[i % v.len()]).collect()
}

impl SlotTransform {
    pub fn new(slots: usize) -> Self {
        Self {
            slots,
            diags: BTreeMap::new(),
        }
    }

    /// Adds `value` at slot `slot` (mod the diagonal's period `len`) of the diagonal at `offset`.
    fn add_entry(&mut self, offset: i64, len: usize, slot: usize, value: C64) {
        let k = offset.rem_euclid(self.slots as i64) as usize;
        let d = self.diags.entry(k).or_insert_with(|| vec![C64::ZERO; len]);
        if d.len() < len {
            *d = tile(d, len);
        }
        let n = d.len();
        d[slot % n] = d[slot % n] + value;
    }

    /// The map `self(first(x))`: diagonal `A_a * rot(B_b, a)` at offset a + b.
    pub fn after(&self, first: &SlotTransform) -> SlotTransform {
        let mut out = SlotTransform::new(self.slots);
        for (&a, da) in &self.diags {
            for (&bo, db) in &first.diags {
                let len = da.len().max(db.len());
                let prod: Vec<C64> = (0..len)
                    .map(|i| da[i % da.len()] * db[(i + a) % db.len()])
                    .collect();
                let k = (a + bo) % self.slots;
                match out.diags.get_mut(&k) {
                    Some(d) => {
                        if d.len() < len {
                            *d = tile(d, len);
                        }
                        let n = d.len();
                        for (i, v) in tile(&prod, n).into_iter().enumerate() {
                            d[i] = d[i] + v;
                        }
                    }
                    None => {
                        out.diags.insert(k, prod);
                    }
                }
            }
        }
        out.diags.retain(|_, d| d.iter().any(|v| *v != C64::ZERO));
        out
    }

    /// Applies the map to a slot vector in f64 (for tests and debugging).
    pub fn apply(&self, x: &[C64]) -> Vec<C64> {
        let n = x.len();
        let mut y = vec![C64::ZERO; n];
        for (&k, d) in &self.diags {
            for (i, yi) in y.iter_mut().enumerate() {
                *yi = *yi + d[i % d.len()] * x[(i + k) % n];
            }
        }
        y
    }

    /// Offsets as signed rotations in (-slots/2, slots/2].
    fn signed_offsets(&self) -> Vec<(usize, i64)> {
        let n = self.slots as i64;
        self.diags
            .keys()
            .map(|&k| {
                let s = k as i64;
                (k, if s > n / 2 { s - n } else { s })
            })
            .collect()
    }

    /// The baby step (a power of two) minimising baby + giant rotations, and that count.
    pub fn bsgs(&self) -> (i64, usize) {
        let offs = self.signed_offsets();
        let mut best = (1i64, usize::MAX);
        let mut bs = 1i64;
        while bs <= self.slots as i64 {
            let babies: BTreeSet<i64> = offs.iter().map(|(_, k)| k.rem_euclid(bs)).collect();
            let giants: BTreeSet<i64> = offs.iter().map(|(_, k)| k - k.rem_euclid(bs)).collect();
            let cost = babies.iter().filter(|s| **s != 0).count()
                + giants.iter().filter(|g| **g != 0).count();
            if cost < best.1 {
                best = (bs, cost);
            }
            bs *= 2;
        }
        best
    }

    /// Emits `self(x)` with baby-step giant-step: the baby rotations of x form one hoisting group,
    /// the diagonals of each giant step are pre-rotated in plaintext, and each giant sum is rotated
    /// once. None if the map is zero.
    pub fn emit(&self, b: &mut CircuitBuilder, x: CtId, label: &str) -> Option<CtId> {
        self.emit_shared(b, x, label, &mut Vec::new())
    }

    /// [`Self::emit`] with the diagonals' constants shared between applications of the same map to
    /// different ciphertexts: an empty `shared` is filled with the constants made, a filled one is
    /// used instead of making them again (the emission order is deterministic).
    pub fn emit_shared(
        &self,
        b: &mut CircuitBuilder,
        x: CtId,
        label: &str,
        shared: &mut Vec<PtId>,
    ) -> Option<CtId> {
        let reuse = shared.len() == self.diags.len();
        if !reuse {
            shared.clear();
        }
        let mut next = 0usize;
        let (bs, _) = self.bsgs();
        let offs = self.signed_offsets();
        let hoist = b.new_hoist_group();
        let mut baby: BTreeMap<i64, CtId> = BTreeMap::new();
        let mut giants: BTreeMap<i64, Vec<(usize, i64)>> = BTreeMap::new();
        for &(k, signed) in &offs {
            let s = signed.rem_euclid(bs);
            giants.entry(signed - s).or_default().push((k, s));
            if let std::collections::btree_map::Entry::Vacant(e) = baby.entry(s) {
                e.insert(b.rotate(x, s, Some(hoist)));
            }
        }
        let mut outer = Vec::new();
        for (g, members) in giants {
            let mut terms = Vec::new();
            for (k, s) in members {
                let c = match shared.get(next) {
                    Some(&c) if reuse => c,
                    _ => {
                        let d = &self.diags[&k];
                        let n = d.len() as i64;
                        // rot(D * rot(x, s), g) = D' * rot(x, s + g) with D'[j + g] = D[j].
                        let pre: Vec<C64> =
                            (0..n).map(|j| d[(j - g).rem_euclid(n) as usize]).collect();
                        let c = b.constant(format!("{label}.d{k}"), const_data(&pre));
                        shared.push(c);
                        c
                    }
                };
                next += 1;
                terms.push(b.mul_plain(baby[&s], c));
            }
            if let Some(inner) = b.sum(terms) {
                outer.push(b.rotate(inner, g, None));
            }
        }
        b.sum(outer)
    }
}

/// Real constants are stored as real (half the bytes, and the executor encodes them so), as strided
/// runs when that is smaller (the gather's 0/1 masks, the output masks folded into the last inverse
/// level on gapped outputs): one run per maximal stretch of nonzero slots, a single value when the
/// stretch is constant.
fn const_data(v: &[C64]) -> ConstData {
    if v.iter().any(|c| c.im != 0.0) {
        return ConstData::Complex {
            re: v.iter().map(|c| c.re).collect(),
            im: v.iter().map(|c| c.im).collect(),
        };
    }
    let mut runs = Vec::new();
    let mut i = 0;
    while i < v.len() {
        if v[i].re == 0.0 {
            i += 1;
            continue;
        }
        let start = i;
        while i < v.len() && v[i].re != 0.0 {
            i += 1;
        }
        let values: Vec<f64> = v[start..i].iter().map(|c| c.re).collect();
        let uniform = values.iter().all(|x| *x == values[0]);
        runs.push(ConstRun {
            start,
            step: 1,
            count: i - start,
            values: if uniform { vec![values[0]] } else { values },
        });
    }
    let run_bytes: usize = runs.iter().map(|r| 32 + 8 * r.values.len()).sum();
    if !runs.is_empty() && run_bytes < 8 * v.len() {
        ConstData::Runs { len: v.len(), runs }
    } else {
        ConstData::Real(v.iter().map(|c| c.re).collect())
    }
}

/// Where the grids live: lattice steps, grid size, block size, and grids per ciphertext.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GridGeometry {
    pub slots: usize,
    pub lx: usize,
    pub ly: usize,
    pub col_step: usize,
    pub row_step: usize,
}

impl GridGeometry {
    /// Slots per grid block: the grid's rows rounded up to a power of two, so blocks tile the
    /// ciphertext and a rotation by whole blocks permutes them.
    pub fn block(&self) -> usize {
        (self.ly * self.row_step).next_power_of_two()
    }
    pub fn per_ct(&self) -> usize {
        self.slots / self.block()
    }
    /// Slot (within a block) of grid element (y, x).
    pub fn pos(&self, y: usize, x: usize) -> usize {
        y * self.row_step + x * self.col_step
    }
    pub fn stages(&self) -> usize {
        (self.lx.trailing_zeros() + self.ly.trailing_zeros()) as usize
    }

    /// One radix-2 stage along x (`axis_x`) or y with butterfly half-size `h`: forward
    /// decimation-in-frequency (natural in, bit-reversed out) or inverse decimation-in-time.
    fn stage(&self, axis_x: bool, h: usize, inverse: bool) -> SlotTransform {
        let mut t = SlotTransform::new(self.slots);
        let step = if axis_x { self.col_step } else { self.row_step };
        let shift = (h * step) as i64;
        let len = self.block();
        let sign = if inverse { 1.0 } else { -1.0 };
        for y in 0..self.ly {
            for x in 0..self.lx {
                let p = self.pos(y, x);
                let i = if axis_x { x } else { y };
                let j = i % h;
                let tw = C64::cis(sign * std::f64::consts::PI * j as f64 / h as f64);
                let one = C64::real(1.0);
                let lower = i & h == 0;
                match (inverse, lower) {
                    // DIF: lower = a + b; upper = (a - b) * w.
                    (false, true) => {
                        t.add_entry(0, len, p, one);
                        t.add_entry(shift, len, p, one);
                    }
                    (false, false) => {
                        t.add_entry(-shift, len, p, tw);
                        t.add_entry(0, len, p, -tw);
                    }
                    // DIT: lower = a + w b; upper = a - w b.
                    (true, true) => {
                        t.add_entry(0, len, p, one);
                        t.add_entry(shift, len, p, tw);
                    }
                    (true, false) => {
                        t.add_entry(-shift, len, p, one);
                        t.add_entry(0, len, p, -tw);
                    }
                }
            }
        }
        t
    }

    /// The radix-2 stages of the forward (DIF) or inverse (DIT) 2-D DFT, in application order.
    pub fn stages_list(&self, inverse: bool) -> Vec<SlotTransform> {
        let halves = |n: usize| -> Vec<usize> {
            let mut v: Vec<usize> = (0..n.trailing_zeros()).map(|e| 1usize << e).collect();
            if !inverse {
                v.reverse();
            }
            v
        };
        let mut out: Vec<SlotTransform> = halves(self.lx)
            .into_iter()
            .map(|h| self.stage(true, h, inverse))
            .collect();
        out.extend(
            halves(self.ly)
                .into_iter()
                .map(|h| self.stage(false, h, inverse)),
        );
        out
    }

    /// The levels of the forward or inverse 2-D DFT: [`STAGES_PER_LEVEL`] stages composed per level.
    pub fn dft_levels(&self, inverse: bool) -> Vec<SlotTransform> {
        self.stages_list(inverse)
            .chunks(STAGES_PER_LEVEL)
            .filter_map(|chunk| {
                let mut it = chunk.iter();
                let first = it.next()?.clone();
                Some(it.fold(first, |acc, s| s.after(&acc)))
            })
            .collect()
    }
}

/// Bit reversal of `i` over `bits` bits.
fn bitrev(i: usize, bits: u32) -> usize {
    if bits == 0 {
        0
    } else {
        i.reverse_bits() >> (usize::BITS - bits)
    }
}

/// Emits the forward 2-D DFT of every grid of `x` (natural order in, bit-reversed spectrum out).
pub fn emit_forward_dft(
    b: &mut CircuitBuilder,
    x: CtId,
    grid: &GridGeometry,
    label: &str,
) -> Option<CtId> {
    let mut v = x;
    for (l, t) in grid.dft_levels(false).iter().enumerate() {
        v = t.emit(b, v, &format!("{label}.dft{l}"))?;
    }
    Some(v)
}

fn too_large(name: &str, grid: &GridGeometry, what: &str) -> CompileError {
    CompileError::TooLarge {
        node: name.to_string(),
        elements: grid.block(),
        slots: grid.slots,
        what: format!(
            "HFT grid of {} x {} at row step {} ({what})",
            grid.ly, grid.lx, grid.row_step
        ),
    }
}

/// The gather of one destination ciphertext: per input ciphertext, the shifts and 0/1 masks.
type Gather = BTreeMap<usize, SlotTransform>;

/// Most mask values a gather may hold (distinct shifts x slots): 2^25, half a GiB of transient
/// vectors. A dense CHW input needs one shift per (channel, row); an input whose columns are gapped
/// in a way the grid cannot adopt needs one per element, which this bound refuses.
pub const GATHER_MAX_VALUES: usize = 1 << 25;

/// The gathers placing input channel c at block c % per_ct of grid ciphertext c / per_ct.
fn gathers(
    input: &GridLayout,
    g: &ConvGeometry,
    grid: &GridGeometry,
    name: &str,
) -> Result<Vec<Gather>, CompileError> {
    let per = grid.per_ct();
    let n_ct = input.channels.div_ceil(per);
    let slots = grid.slots;
    let mut moves = Vec::with_capacity(input.numel());
    let mut shifts = BTreeSet::new();
    for c in 0..input.channels {
        for y in 0..input.height {
            for x in 0..input.width {
                let (src_ct, src) = input.slot(c, y, x);
                let dst = (c % per) * grid.block() + grid.pos(y + g.pads[0], x + g.pads[1]);
                let k = (src as i64 - dst as i64).rem_euclid(slots as i64);
                shifts.insert((c / per, src_ct, k));
                moves.push((c / per, src_ct, k, dst));
            }
        }
    }
    if shifts.len().saturating_mul(slots) > GATHER_MAX_VALUES {
        return Err(CompileError::Unsupported {
            node: name.to_string(),
            op: "Conv",
            reason: format!(
                "the HFT lowering would gather the input by {} distinct masked rotations (its layout, \
                 row step {} and column step {}, is not a row grid); use --conv packed for this layer",
                shifts.len(),
                input.row_step,
                input.col_step
            ),
        });
    }
    let mut out: Vec<Gather> = vec![BTreeMap::new(); n_ct];
    for (dest, src_ct, k, dst) in moves {
        out[dest]
            .entry(src_ct)
            .or_insert_with(|| SlotTransform::new(slots))
            .add_entry(k, slots, dst, C64::real(1.0));
    }
    Ok(out)
}

/// True if every destination is one shifted, masked copy of one input ciphertext (foldable).
fn all_foldable(gs: &[Gather]) -> bool {
    gs.iter()
        .all(|g| g.len() == 1 && g.values().all(|t| t.diags.len() == 1))
}

/// Masked rotations of a gather.
fn gather_groups(gs: &[Gather]) -> usize {
    gs.iter()
        .flat_map(|g| g.values())
        .map(|t| t.diags.len())
        .sum()
}

/// Chooses the grid: the input's own lattice when it is already a grid (a padded row fits between
/// rows): folded when each block is one shifted copy, else gathered by
/// one masked rotation per channel; otherwise a dense grid of pitch lx, whichever needs fewer
/// masked rotations.
fn choose_grid(
    input: &GridLayout,
    g: &ConvGeometry,
    slots: usize,
    name: &str,
) -> Result<(GridGeometry, Vec<Gather>), CompileError> {
    let lx = (g.in_w + g.pads[1] + g.pads[3]).next_power_of_two();
    let ly = (g.in_h + g.pads[0] + g.pads[2]).next_power_of_two();
    let (rs, cs) = (input.row_step, input.col_step);
    let mut own_choice = None;
    if cs > 0 && lx * cs <= rs && (ly * rs).next_power_of_two() <= slots {
        let own = GridGeometry {
            slots,
            lx,
            ly,
            col_step: cs,
            row_step: rs,
        };
        if let Ok(gs) = gathers(input, g, &own, name) {
            if all_foldable(&gs) || gather_groups(&gs) <= input.channels {
                return Ok((own, gs));
            }
            own_choice = Some((own, gs));
        }
    }
    let dense = GridGeometry {
        slots,
        lx,
        ly,
        col_step: 1,
        row_step: lx,
    };
    if dense.block() > slots {
        return own_choice.ok_or_else(|| too_large(name, &dense, "the padded input channel"));
    }
    match (gathers(input, g, &dense, name), own_choice) {
        (Ok(gs), Some(own)) if gather_groups(&own.1) < gather_groups(&gs) => Ok(own),
        (Ok(gs), _) => Ok((dense, gs)),
        (Err(_), Some(own)) => Ok(own),
        (Err(e), None) => Err(e),
    }
}

/// The 2-D DFT (f64, direct per tap: the kernels are sparse) of the flipped kernel of (o, c) on the
/// grid, in bit-reversed order along both axes, times `scale`, placed on the lattice of one block.
fn spectrum(
    g: &ConvGeometry,
    weight: &Tensor,
    grid: &GridGeometry,
    o: usize,
    c: usize,
    scale: f64,
) -> Vec<C64> {
    let (lx, ly) = (grid.lx, grid.ly);
    let (bx, by) = (lx.trailing_zeros(), ly.trailing_zeros());
    let ex: Vec<C64> = (0..lx)
        .map(|k| C64::cis(-2.0 * std::f64::consts::PI * k as f64 / lx as f64))
        .collect();
    let ey: Vec<C64> = (0..ly)
        .map(|k| C64::cis(-2.0 * std::f64::consts::PI * k as f64 / ly as f64))
        .collect();
    let mut spec = vec![C64::ZERO; ly * lx];
    for ky in 0..g.k_h {
        for kx in 0..g.k_w {
            let w = weight.data[((o * g.in_c + c) * g.k_h + ky) * g.k_w + kx];
            if w == 0.0 {
                continue;
            }
            // Flipped kernel: tap (ky, kx) at grid (-ky*dy, -kx*dx) mod the grid.
            let a = (ly - (ky * g.dilation[0]) % ly) % ly;
            let bb = (lx - (kx * g.dilation[1]) % lx) % lx;
            for u in 0..ly {
                let fy = ey[(u * a) % ly].scale(w * scale);
                for v in 0..lx {
                    spec[u * lx + v] = spec[u * lx + v] + fy * ex[(v * bb) % lx];
                }
            }
        }
    }
    let mut out = vec![C64::ZERO; grid.block()];
    for y in 0..ly {
        for x in 0..lx {
            out[grid.pos(y, x)] = spec[bitrev(y, by) * lx + bitrev(x, bx)];
        }
    }
    out
}

/// Lowers one convolution by the frequency-domain method (module doc). `input` holds the [C, H, W]
/// input; the result is the [O, out_h, out_w] output in a gapped grid layout, zero elsewhere.
pub fn lower_conv_hft(
    b: &mut CircuitBuilder,
    input: &GridLayout,
    geometry: &ConvGeometry,
    weight: &Tensor,
    bias: &[f64],
    name: &str,
) -> Result<GridLayout, CompileError> {
    let g = geometry;
    let slots = b.plan.slots;
    let invalid = |message: String| CompileError::Invalid {
        what: format!("HFT convolution \"{name}\""),
        message,
    };
    if input.channels != g.in_c || input.height != g.in_h || input.width != g.in_w {
        return Err(invalid(format!(
            "input layout is {}x{}x{}, the convolution expects {}x{}x{}",
            input.channels, input.height, input.width, g.in_c, g.in_h, g.in_w
        )));
    }
    if weight.shape != [g.out_c, g.in_c, g.k_h, g.k_w] {
        return Err(invalid(format!(
            "weight shape {:?} is not [{}, {}, {}, {}]",
            weight.shape, g.out_c, g.in_c, g.k_h, g.k_w
        )));
    }
    if g.stride.contains(&0) || g.dilation.contains(&0) {
        return Err(invalid("stride and dilation must be at least 1".into()));
    }
    let (grid, gathers) = choose_grid(input, g, slots, name)?;
    let per = grid.per_ct();
    let block = grid.block();
    let (oh, ow) = (g.out_h(), g.out_w());
    let n_out = g.out_c.div_ceil(per);
    let fwd = grid.dft_levels(false);
    let inv = grid.dft_levels(true);

    // 1-2. Gather and forward DFT per grid ciphertext. The DFT levels' constants are the same for
    // every ciphertext (a folded first level carries its ciphertext's mask and is not shared).
    let mut fwd_consts: Vec<Vec<PtId>> = vec![Vec::new(); fwd.len()];
    let mut spectra_in: Vec<CtId> = Vec::new();
    for (i, gather) in gathers.iter().enumerate() {
        let label = format!("{name}.in{i}");
        let folded = match (gather.iter().next(), gather.len()) {
            (Some((&src, t)), 1) if t.diags.len() == 1 => Some((src, t)),
            _ => None,
        };
        let mut levels = fwd.iter();
        let mut x = match folded {
            Some((src, t)) => {
                let first = levels.next().map_or_else(|| t.clone(), |l| l.after(t));
                first
                    .emit(b, input.cts[src], &format!("{label}.dft0"))
                    .ok_or_else(|| invalid("an input grid is empty".into()))?
            }
            None => {
                let mut parts = Vec::new();
                for (&src, t) in gather {
                    parts.extend(t.emit(b, input.cts[src], &format!("{label}.gather{src}")));
                }
                let gathered = b
                    .sum(parts)
                    .ok_or_else(|| invalid("an input grid is empty".into()))?;
                match levels.next() {
                    Some(first) => first
                        .emit_shared(b, gathered, &format!("{name}.dft0"), &mut fwd_consts[0])
                        .ok_or_else(|| invalid("an input grid is empty".into()))?,
                    None => gathered,
                }
            }
        };
        for (l, t) in levels.enumerate() {
            x = t
                .emit_shared(
                    b,
                    x,
                    &format!("{name}.dft{}", l + 1),
                    &mut fwd_consts[l + 1],
                )
                .ok_or_else(|| invalid("a DFT level is zero".into()))?;
        }
        spectra_in.push(x);
    }

    // 3. Spectra: output block b of output ciphertext j gets channel (j*per + b), input ciphertext i
    //    rotated by r blocks brings input channel i*per + (b + r) % per there.
    let scale = 0.5 / (grid.lx * grid.ly) as f64;
    let mut products: Vec<Vec<CtId>> = vec![Vec::new(); n_out];
    for (i, &xi) in spectra_in.iter().enumerate() {
        let hoist = b.new_hoist_group();
        for r in 0..per {
            let mut rotated = None;
            for (j, terms) in products.iter_mut().enumerate() {
                let mut f = vec![C64::ZERO; slots];
                let mut any = false;
                for blk in 0..per {
                    let (o, c) = (j * per + blk, i * per + (blk + r) % per);
                    if o >= g.out_c || c >= g.in_c {
                        continue;
                    }
                    let s = spectrum(g, weight, &grid, o, c, scale);
                    f[blk * block..(blk + 1) * block].copy_from_slice(&s);
                    any = true;
                }
                if !any || f.iter().all(|v| *v == C64::ZERO) {
                    continue;
                }
                let xr =
                    *rotated.get_or_insert_with(|| b.rotate(xi, (r * block) as i64, Some(hoist)));
                let cst = b.constant(format!("{name}.spec{i}.{r}.{j}"), const_data(&f));
                terms.push(b.mul_plain(xr, cst));
            }
        }
    }

    // 4-5. Inverse DFT with the output mask in its last level, real part, bias. The levels and their
    // constants are shared between output ciphertexts; the last level (with the mask) between those
    // with the same number of valid blocks.
    let mut inv_consts: Vec<Vec<PtId>> = vec![Vec::new(); inv.len()];
    let mut last_levels: BTreeMap<usize, (SlotTransform, Vec<PtId>)> = BTreeMap::new();
    let mut out_cts = Vec::with_capacity(n_out);
    for (j, terms) in products.into_iter().enumerate() {
        let label = format!("{name}.out{j}");
        // Bias of the valid outputs of this ciphertext's channels.
        let valid = per.min(g.out_c - j * per);
        let mut bias_slots = vec![0.0; slots];
        for blk in 0..valid {
            for yy in 0..oh {
                for xx in 0..ow {
                    let s = blk * block + grid.pos(yy * g.stride[0], xx * g.stride[1]);
                    bias_slots[s] = bias.get(j * per + blk).copied().unwrap_or(0.0);
                }
            }
        }
        let mut z = match b.sum(terms) {
            Some(y) => {
                let (last, last_consts) = last_levels.entry(valid).or_insert_with(|| {
                    let mut mask = SlotTransform::new(slots);
                    for blk in 0..valid {
                        for yy in 0..oh {
                            for xx in 0..ow {
                                let s = blk * block + grid.pos(yy * g.stride[0], xx * g.stride[1]);
                                mask.add_entry(0, slots, s, C64::real(1.0));
                            }
                        }
                    }
                    // A 1x1 grid has no DFT level: the mask is then a level of its own.
                    let last = match inv.last() {
                        Some(l) => mask.after(l),
                        None => mask,
                    };
                    (last, Vec::new())
                });
                let mut z = y;
                let n_inv = inv.len();
                for (l, t) in inv.iter().take(n_inv.saturating_sub(1)).enumerate() {
                    z = t
                        .emit_shared(b, z, &format!("{name}.idft{l}"), &mut inv_consts[l])
                        .ok_or_else(|| invalid("an inverse DFT level is zero".into()))?;
                }
                let last_label = format!("{name}.idft{}.valid{valid}", n_inv.saturating_sub(1));
                z = last
                    .emit_shared(b, z, &last_label, last_consts)
                    .ok_or_else(|| invalid("an inverse DFT level is zero".into()))?;
                let zc = b.emit(CtOp::Conjugate { x: z });
                b.plan.needs_conjugation = true;
                b.add(z, zc)
            }
            None => {
                // Every filter of these output channels is zero: x * 0 keeps a ciphertext.
                let c = b.constant(format!("{label}.zero"), ConstData::Real(vec![0.0; slots]));
                let any = spectra_in
                    .first()
                    .copied()
                    .ok_or_else(|| invalid("the input has no channels".into()))?;
                b.mul_plain(any, c)
            }
        };
        if bias_slots.iter().any(|v| *v != 0.0) {
            let v: Vec<C64> = bias_slots.into_iter().map(C64::real).collect();
            let c = b.constant(format!("{label}.bias"), const_data(&v));
            z = b.add_plain(z, c);
        }
        out_cts.push(z);
    }
    // 6. Stride by rotation: a strided output leaves sy * sx interleaved lattices ("lanes") of each
    //    block free, and every output ciphertext is zero off its valid slots, so groups of output
    //    ciphertexts merge into one by rotating each onto its own lane and adding (no level).
    let mut lanes = Vec::new();
    for dy in 0..g.stride[0] {
        for dx in 0..g.stride[1] {
            if (oh.saturating_sub(1)) * g.stride[0] + dy < grid.ly
                && (ow.saturating_sub(1)) * g.stride[1] + dx < grid.lx
            {
                lanes.push(grid.pos(dy, dx));
            }
        }
    }
    let n_lanes = lanes.len().max(1);
    let mut merged = Vec::with_capacity(out_cts.len().div_ceil(n_lanes));
    for group in out_cts.chunks(n_lanes) {
        let shifted: Vec<CtId> = group
            .iter()
            .zip(&lanes)
            .map(|(&ct, &lane)| b.rotate(ct, -(lane as i64), None))
            .collect();
        merged.extend(b.sum(shifted));
    }
    let layout = GridLayout {
        cts: merged,
        channels: g.out_c,
        height: oh,
        width: ow,
        row_step: g.stride[0] * grid.row_step,
        col_step: g.stride[1] * grid.col_step,
        places: (0..g.out_c)
            .map(|o| {
                let j = o / per;
                ChannelPlace {
                    ct: j / n_lanes,
                    base: (o % per) * block + lanes.get(j % n_lanes).copied().unwrap_or(0),
                }
            })
            .collect(),
        replica_period: slots,
    };
    layout.validate(slots).map_err(invalid)?;
    Ok(layout)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, reason = "tests may unwrap (team rule)")]
mod tests {
    use super::*;

    fn random_transform(slots: usize, seed: u64, offsets: &[i64], period: usize) -> SlotTransform {
        let mut t = SlotTransform::new(slots);
        let v = crate::testutil::pseudo_random(seed, 2 * period * offsets.len());
        for (n, &k) in offsets.iter().enumerate() {
            for i in 0..period {
                let c = C64::new(v[2 * (n * period + i)], v[2 * (n * period + i) + 1]);
                t.add_entry(k, period, i, c);
            }
        }
        t
    }

    #[test]
    fn composition_equals_applying_in_turn() {
        // Periods shorter than the slot count and negative offsets included.
        let slots = 64;
        let a = random_transform(slots, 1, &[0, 3, -5, 17], 16);
        let b = random_transform(slots, 2, &[0, -1, 8], 64);
        let x: Vec<C64> = crate::testutil::pseudo_random(3, slots)
            .into_iter()
            .map(C64::real)
            .collect();
        let want = a.apply(&b.apply(&x));
        let got = a.after(&b).apply(&x);
        for (g, w) in got.iter().zip(&want) {
            // Sums of 12 products of values below 1: f64 rounding near 1e-15.
            assert!((*g - *w).abs() < 1e-12, "{g:?} vs {w:?}");
        }
    }

    #[test]
    fn merged_radix8_level_needs_six_rotations() {
        // Three radix-2 stages along x (h = 4, 2, 1 on a 1 x 8 grid): 15 diagonals, BSGS 3 + 3.
        let grid = GridGeometry {
            slots: 64,
            lx: 8,
            ly: 1,
            col_step: 1,
            row_step: 8,
        };
        let levels = grid.dft_levels(false);
        assert_eq!(levels.len(), 1);
        assert_eq!(levels[0].diags.len(), 15);
        assert_eq!(levels[0].bsgs().1, 6);
    }
}
