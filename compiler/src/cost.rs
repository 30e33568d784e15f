//! The cost table: predicted seconds per ciphertext op and bytes per key and ciphertext, at the chosen
//! ring degree. This is the one place the numbers live.
//!
//! Anchors (session 8): our runtime's own `fhec infer --json` `op_seconds` (bundled small model,
//! BOOT_N16_L14, one frame, 2 threads, the dataflow schedule; coordinator's base run of 173c390,
//! /work/coordlogs/s8/base_bundled1.json, 78.4 s a frame) divided by the plan's count of each op
//! weighted by its primes (sum over instructions of level + 1, `op_census` of the plan):
//!
//! | op (2^16)                     | measured s | sum (l+1) | per prime     | as a rotation |
//! |-------------------------------|------------|-----------|---------------|---------------|
//! | rotate (110 of 275 hoisted)   | 5.77       | 1456 (*)  | 3.96 ms       | 1             |
//! | relinearise + tensor product  | 5.50       | 2190      | 2.51 ms       | 0.58 + 1/20   |
//! | plaintext product (+ encode)  | 3.95 + 7.60| 16008     | 0.68 ms       | 1/5.8         |
//! | scalar product                | (in 3.95)  | 2686      | 0.21 ms       | 1/19          |
//! | additions                     | 2.01       | 18400     | 0.11 ms       | 1/36          |
//! | rescale                       | 1.38       | 2801      | 0.49 ms       | 1/8           |
//! | bootstrap, full slots         | 47.25 / (4 + 6 x 0.69 sparse) = 5.80 s a bootstrap          |
//!
//! (*) hoisted rotations counted at 0.4. Key reads (3.8 s) and the circuit key swap (1.0 s) are
//! per key, not per op, and are left out. Before session 8 the table was OpenFHE's single-thread
//! figures (rotate 643 ms at 30 levels, bootstrap ~40 s): a bootstrap then weighed ~3.3x the rest
//! of the run where it measures 1.5x, because plaintext products with their encodes measure 7x and
//! additions 5.5x the old fractions of a rotation; the placement search's trade of levels against
//! refreshes was priced 2.2x towards fewer bootstraps. The figures are now seconds of `fhec infer`'s
//! run on this 2-core machine (the report's "predicted" line), not single-threaded ones.
//!
//! Key switching (rotation, relinearisation) is linear in the number of primes of the ciphertext, and
//! so, here, is every other op (each is a pass over, or an NTT of, `2 (l + 1)` residue polynomials).
//! Other N scale by N log N. The 2nd and later rotations of a hoisted group reuse the decomposition
//! and cost 0.4 of a rotation.

use fhec_ir::ckks_params::CkksParamsLiteral;
use fhec_ir::plan::{CtOp, Plan};

/// Seconds of a rotation per prime of its input at N = 2^16 (the measured anchor above).
const ROTATE_PER_PRIME_2_16: f64 = 3.96e-3;

/// Seconds of a full-slot bootstrap at N = 2^16 (measured above; `bootstrap_cost` prices sparse ones).
const BOOTSTRAP_2_16: f64 = 5.80;

/// N log N relative to 2^16.
fn ring_scale(log_n: u32) -> f64 {
    let scale = |ln: u32| f64::from(1u32 << ln.min(20)) * f64::from(ln);
    scale(log_n) / scale(16)
}

/// Predicted costs for one parameter set.
#[derive(Clone, Debug, PartialEq)]
pub struct CostTable {
    pub log_n: u32,
    /// Seconds of a rotation at level l is `rotate_per_prime * (l + 1)`.
    pub rotate_per_prime: f64,
    pub bootstrap_seconds: f64,
}

impl CostTable {
    pub fn new(params: &CkksParamsLiteral) -> Self {
        Self {
            log_n: params.log_n,
            rotate_per_prime: ROTATE_PER_PRIME_2_16 * ring_scale(params.log_n),
            bootstrap_seconds: BOOTSTRAP_2_16 * ring_scale(params.log_n),
        }
    }

    pub fn rotate(&self, level: u32) -> f64 {
        self.rotate_per_prime * f64::from(level + 1)
    }

    /// Predicted seconds of one instruction whose input is at `level`; `hoisted` for a non-first
    /// rotation of a hoisted group.
    pub fn op_seconds(&self, op: &CtOp, level: u32, hoisted: bool) -> f64 {
        let r = self.rotate(level);
        match op {
            CtOp::Input { .. } => 0.0,
            CtOp::Rotate { .. } | CtOp::Conjugate { .. } => {
                if hoisted {
                    0.4 * r
                } else {
                    r
                }
            }
            CtOp::Relinearize { .. } => 0.58 * r,
            CtOp::MulCt { .. } => r / 20.0,
            // The plaintext is encoded at the product's level (an NTT per prime): most of its cost.
            CtOp::MulPlain { .. } => r / 5.8,
            CtOp::AddPlain { .. } => r / 5.8,
            CtOp::MulConst { .. } => r / 19.0,
            CtOp::Add { .. } | CtOp::Sub { .. } | CtOp::Neg { .. } | CtOp::AddConst { .. } => {
                r / 36.0
            }
            CtOp::Rescale { .. } => r / 8.0,
            CtOp::DropLevel { .. } => 0.0,
            CtOp::Bootstrap { .. } => self.bootstrap_seconds,
        }
    }

    /// Bytes of a ciphertext at level l: two polynomials of N coefficients in l+1 primes, 8 bytes each.
    pub fn ciphertext_bytes(&self, level: u32) -> u64 {
        2 * (1u64 << self.log_n) * u64::from(level + 1) * 8
    }
}

/// Bytes of one key-switching key (rotation or relinearisation) at the top level: see
/// [`switching_key_bytes_at`].
pub fn switching_key_bytes(params: &CkksParamsLiteral) -> u64 {
    switching_key_bytes_at(params, params.log_q.len().saturating_sub(1) as u32)
}

/// Bytes of one key-switching key cut to `level`, as the runtime holds it: one digit per `alpha`
/// of the level's l + 1 primes (`alpha = ceil((L + 1) / dnum)`), each digit a pair of polynomials
/// of N coefficients over the l + 1 q primes and every p prime, 8 bytes a coefficient.
pub fn switching_key_bytes_at(params: &CkksParamsLiteral, level: u32) -> u64 {
    let chain = params.log_q.len().max(1) as u64;
    let alpha = chain.div_ceil(u64::from(params.dnum.max(1)));
    let q_len = (u64::from(level) + 1).min(chain);
    q_len.div_ceil(alpha) * 2 * (q_len + params.log_p.len() as u64) * (1u64 << params.log_n) * 8
}

/// What the bootstrapping circuit adds to a plan's keys: the left rotations its Galois keys serve
/// and, for each switching key, the highest level the circuit uses it at (a key cut to level l
/// serves every level <= l). The circuit (its DFT factorisation) belongs to the runtime, so whoever
/// targets a bootstrapping preset supplies them (`fhec_runtime::exec::bootstrap_key_levels`).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct BootstrapKeys {
    /// Rotation steps with the level the circuit uses each at.
    pub rotations: Vec<(i64, u32)>,
    pub conjugation_level: u32,
    pub relinearization_level: u32,
}

impl BootstrapKeys {
    /// The circuit's keys all at level `top` (what a plan's keygen made before the circuit's keys
    /// were cut to their levels).
    pub fn at_level(rotations: &[i64], top: u32) -> Self {
        Self {
            rotations: rotations.iter().map(|&k| (k, top)).collect(),
            conjugation_level: top,
            relinearization_level: top,
        }
    }

    /// Adds the keys of another circuit (a plan with bootstraps of several slot counts holds every
    /// circuit's keys, each at the highest level any of them uses it).
    pub fn merge(&mut self, other: &BootstrapKeys) {
        self.rotations.extend_from_slice(&other.rotations);
        self.conjugation_level = self.conjugation_level.max(other.conjugation_level);
        self.relinearization_level = self.relinearization_level.max(other.relinearization_level);
    }
}

/// The evaluation keys a plan's key generation makes and the memory they hold, counted as the
/// runtime's key generation makes them (`fhec_runtime::exec::key_counts`):
/// - a key the plan alone uses is cut to the highest level the plan uses it at (a declared rotation
///   no instruction uses is a full key);
/// - rotations are keyed by Galois element (steps modulo N/2), rotation 0 needs none;
/// - a bootstrapping plan also holds the circuit's rotation keys, conjugation and relinearisation
///   at full level, and the two encapsulation keys, of which the switch back from the sparse
///   secret is a full switching key (the sparse one is small and not counted, as in the runtime).
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct KeyMemory {
    /// Distinct rotation keys, the plan's and the bootstrapping circuit's.
    pub rotations: usize,
    /// Of those, the ones only the circuit needs (0 when `bootstrap_rotations_counted` is false).
    pub bootstrap_rotations: usize,
    pub conjugation: bool,
    pub relinearization: bool,
    /// The encapsulation keys of a bootstrapping plan (0 or 2).
    pub encapsulation: usize,
    /// Bytes of the switching keys.
    pub bytes: u64,
    /// False when the plan bootstraps but the circuit's rotations were not supplied (its rotation
    /// keys are then missing from the count).
    pub bootstrap_rotations_counted: bool,
}

impl KeyMemory {
    /// All keys, the public key included (what `KeyCounts::total` counts).
    pub fn total(&self) -> usize {
        1 + self.rotations
            + usize::from(self.conjugation)
            + usize::from(self.relinearization)
            + self.encapsulation
    }
}

/// The keys of `plan` (see [`KeyMemory`]); `bootstrap`: the circuit's rotations, for a plan that
/// bootstraps.
pub fn key_memory(plan: &Plan, bootstrap: Option<&BootstrapKeys>) -> KeyMemory {
    use std::collections::BTreeMap;
    let params = &plan.params;
    let top = plan.max_level();
    // A Galois element 5^k mod 2N depends on k modulo N/2 (the order of 5).
    let order = (1i64 << params.log_n.min(62)) / 2;
    let element = |k: i64| k.rem_euclid(order.max(1));
    let mut rotation_level: BTreeMap<i64, u32> = BTreeMap::new();
    let (mut conjugation, mut relin): (Option<u32>, Option<u32>) = (None, None);
    let raise =
        |slot: &mut Option<u32>, level: u32| *slot = Some(slot.map_or(level, |l| l.max(level)));
    for ins in &plan.instrs {
        let level = ins.level.min(top);
        match ins.op {
            CtOp::Rotate { steps, .. } => {
                let l = rotation_level.entry(element(steps)).or_insert(level);
                *l = (*l).max(level);
            }
            CtOp::Conjugate { .. } => raise(&mut conjugation, level),
            CtOp::Relinearize { .. } | CtOp::MulCt { .. } => raise(&mut relin, level),
            _ => {}
        }
    }
    let declared: std::collections::BTreeSet<i64> =
        plan.rotations.iter().map(|&k| element(k)).collect();
    let bootstraps = plan
        .instrs
        .iter()
        .any(|i| matches!(i.op, CtOp::Bootstrap { .. }));
    let mut bootstrap_rotations = 0;
    if bootstraps {
        // Counted as the runtime's keygen makes them: each of the circuit's keys at the higher of
        // the circuit's and the plan's level; a rotation is the circuit's alone when no instruction
        // uses it and the plan does not declare it.
        if let Some(b) = bootstrap {
            for &(k, level) in &b.rotations {
                let (e, level) = (element(k), level.min(top));
                if e == 0 {
                    continue;
                }
                match rotation_level.get_mut(&e) {
                    Some(l) => *l = (*l).max(level),
                    None => {
                        rotation_level.insert(e, level);
                        bootstrap_rotations += usize::from(!declared.contains(&e));
                    }
                }
            }
            raise(&mut conjugation, b.conjugation_level.min(top));
            raise(&mut relin, b.relinearization_level.min(top));
        } else {
            conjugation = Some(top);
            relin = Some(top);
        }
    }
    // Declared rotations nothing uses still get a full key, as the plan lists them.
    for &e in &declared {
        rotation_level.entry(e).or_insert(top);
    }
    if plan.needs_conjugation && conjugation.is_none() {
        conjugation = Some(top);
    }
    rotation_level.remove(&0);
    let key = |l: u32| switching_key_bytes_at(params, l);
    let mut bytes: u64 = rotation_level.values().map(|&l| key(l)).sum();
    bytes += conjugation.map_or(0, key) + relin.map_or(0, key);
    if bootstraps {
        bytes += key(top);
    }
    KeyMemory {
        rotations: rotation_level.len(),
        bootstrap_rotations,
        conjugation: conjugation.is_some(),
        relinearization: relin.is_some(),
        encapsulation: if bootstraps { 2 } else { 0 },
        bytes,
        bootstrap_rotations_counted: !bootstraps || bootstrap.is_some(),
    }
}

/// Predicted totals of a managed plan.
#[derive(Clone, Debug, PartialEq)]
pub struct PlanCost {
    pub seconds: f64,
    pub keys: KeyMemory,
    /// Peak bytes of live ciphertexts plus the keys plus one encoded plaintext.
    pub peak_bytes: u64,
    pub rotations: usize,
    pub ct_ct_mults: usize,
    pub ct_pt_mults: usize,
    pub bootstraps: usize,
    pub rescales: usize,
}

/// [`plan_cost_with`] without the bootstrapping circuit's keys.
pub fn plan_cost(plan: &Plan) -> PlanCost {
    plan_cost_with(plan, None)
}

/// Predicted seconds of managed instructions run in order, each priced at the level of its first
/// operand (a 2nd or later rotation of a hoisted group at 0.4). The objective of the bootstrap
/// placement search, and [`plan_cost_with`]'s time.
pub fn instrs_seconds(table: &CostTable, instrs: &[fhec_ir::plan::Instr]) -> f64 {
    let ids = instrs
        .iter()
        .map(|i| i.out.0 as usize + 1)
        .max()
        .unwrap_or(0);
    // Levels by id (ids are dense from manage-scales on): a vector instead of a map, as the
    // placement search prices the whole plan once per placement tried.
    let mut levels: Vec<Option<u32>> = vec![None; ids];
    let mut seen_hoist = std::collections::BTreeSet::new();
    let mut seconds = 0.0;
    for ins in instrs {
        let in_level = ins
            .op
            .operands()
            .first()
            .and_then(|v| levels.get(v.0 as usize).copied().flatten())
            .unwrap_or(ins.level);
        let hoisted = match ins.op {
            CtOp::Rotate { hoist: Some(h), .. } => !seen_hoist.insert(h),
            _ => false,
        };
        seconds += table.op_seconds(&ins.op, in_level, hoisted);
        if let Some(l) = levels.get_mut(ins.out.0 as usize) {
            *l = Some(ins.level);
        }
    }
    seconds
}

/// Predicted time, keys and peak memory of a managed plan; `bootstrap`: the circuit's rotations
/// for a plan that bootstraps (see [`key_memory`]).
pub fn plan_cost_with(plan: &Plan, bootstrap: Option<&BootstrapKeys>) -> PlanCost {
    let t = CostTable::new(&plan.params);
    let mut levels: std::collections::HashMap<fhec_ir::plan::CtId, u32> =
        std::collections::HashMap::new();
    let seconds = instrs_seconds(&t, &plan.instrs);
    let (mut live, mut peak) = (0u64, 0u64);
    let (mut rotations, mut ctct, mut ctpt, mut boots, mut rescales) = (0, 0, 0, 0, 0);
    for ins in &plan.instrs {
        match ins.op {
            CtOp::Rotate { .. } | CtOp::Conjugate { .. } => rotations += 1,
            CtOp::MulCt { .. } => ctct += 1,
            CtOp::MulPlain { .. } | CtOp::MulConst { .. } => ctpt += 1,
            CtOp::Bootstrap { .. } => boots += 1,
            CtOp::Rescale { .. } => rescales += 1,
            _ => {}
        }
        levels.insert(ins.out, ins.level);
        live += t.ciphertext_bytes(ins.level);
        peak = peak.max(live);
        for v in &ins.free_after {
            if let Some(l) = levels.get(v) {
                live = live.saturating_sub(t.ciphertext_bytes(*l));
            }
        }
    }
    let keys = key_memory(plan, bootstrap);
    let plaintext = (1u64 << plan.params.log_n) * plan.params.log_q.len() as u64 * 8;
    PlanCost {
        seconds,
        peak_bytes: peak + keys.bytes + plaintext,
        keys,
        rotations,
        ct_ct_mults: ctct,
        ct_pt_mults: ctpt,
        bootstraps: boots,
        rescales,
    }
}

/// Predicted cost of a lowering's unmanaged instructions (before `manage-scales`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LoweringCost {
    pub seconds: f64,
    pub rotations: usize,
    pub ct_pt_mults: usize,
    pub ct_ct_mults: usize,
    /// Rescales the waterline rule will insert (see [`lowering_cost`]).
    pub rescales: usize,
    /// Multiplicative depth from the inputs to the deepest output.
    pub depth: u32,
    pub instructions: usize,
    /// Bytes of the constants' values as the binary plan stores them ([`constant_bytes`]).
    pub constant_bytes: u64,
}

/// Bytes of the plaintext constants' values as the binary plan's data section stores them: 8 per
/// real value, 16 per complex one, and per run four u64 (start, step, count, values) and its values.
pub fn constant_bytes(constants: &[fhec_ir::plan::Constant]) -> u64 {
    use fhec_ir::plan::ConstData;
    constants
        .iter()
        .map(|c| match &c.data {
            ConstData::Real(v) => v.len() as u64 * 8,
            ConstData::Complex { re, im } => (re.len() + im.len()) as u64 * 8,
            ConstData::Runs { runs, .. } => {
                runs.iter().map(|r| 32 + r.values.len() as u64 * 8).sum()
            }
        })
        .sum()
}

/// Prices unmanaged instructions as `manage-scales` will schedule them: an instruction runs at
/// `start_level` minus the products on the path to its input (every plaintext or ciphertext product
/// costs a level), the 2nd and later rotations of a hoisting group at 0.4 of a rotation, and one
/// rescale per product-derived value that is multiplied again, rotated as a hoisted input, or left
/// at the end (the lazy waterline rule). Relinearisations follow ciphertext products (one each).
pub fn lowering_cost(
    instrs: &[fhec_ir::plan::Instr],
    constants: &[fhec_ir::plan::Constant],
    table: &CostTable,
    start_level: u32,
) -> LoweringCost {
    use std::collections::{BTreeSet, HashMap};
    let mut depth: HashMap<fhec_ir::plan::CtId, u32> = HashMap::new();
    let mut pending: BTreeSet<fhec_ir::plan::CtId> = BTreeSet::new();
    let mut rescaled: BTreeSet<fhec_ir::plan::CtId> = BTreeSet::new();
    let mut seen_hoist = BTreeSet::new();
    let mut cost = LoweringCost {
        constant_bytes: constant_bytes(constants),
        ..LoweringCost::default()
    };
    let level_at = |d: u32| start_level.saturating_sub(d);
    for ins in instrs {
        let ops = ins.op.operands();
        let d_in = ops
            .iter()
            .map(|v| depth.get(v).copied().unwrap_or(0))
            .max()
            .unwrap_or(0);
        let hoisted = match ins.op {
            CtOp::Rotate { hoist: Some(h), .. } => !seen_hoist.insert(h),
            _ => false,
        };
        let multiplies = matches!(
            ins.op,
            CtOp::MulPlain { .. } | CtOp::MulConst { .. } | CtOp::MulCt { .. }
        );
        let hoisted_input = matches!(ins.op, CtOp::Rotate { hoist: Some(_), .. });
        if multiplies || hoisted_input {
            for v in &ops {
                if pending.contains(v) && rescaled.insert(*v) {
                    cost.rescales += 1;
                    cost.seconds +=
                        table.op_seconds(&CtOp::Rescale { x: *v }, level_at(d_in), false);
                }
            }
        }
        cost.seconds += table.op_seconds(&ins.op, level_at(d_in), hoisted);
        let d_out = d_in + u32::from(multiplies);
        match ins.op {
            CtOp::Input { .. } => {}
            CtOp::Rotate { .. } | CtOp::Conjugate { .. } => cost.rotations += 1,
            CtOp::MulPlain { .. } | CtOp::MulConst { .. } => cost.ct_pt_mults += 1,
            CtOp::MulCt { .. } => {
                cost.ct_ct_mults += 1;
                cost.seconds +=
                    table.op_seconds(&CtOp::Relinearize { x: ins.out }, level_at(d_in), false);
            }
            _ => {}
        }
        if !matches!(ins.op, CtOp::Input { .. }) {
            cost.instructions += 1;
        }
        let pending_out = multiplies
            || (!hoisted_input
                && ops
                    .iter()
                    .any(|v| pending.contains(v) && !rescaled.contains(v)));
        if pending_out {
            pending.insert(ins.out);
        }
        depth.insert(ins.out, d_out);
        cost.depth = cost.depth.max(d_out);
    }
    // Values still pending at the end that nothing used: the outputs, rescaled once each.
    let used: BTreeSet<fhec_ir::plan::CtId> = instrs.iter().flat_map(|i| i.op.operands()).collect();
    for v in pending
        .iter()
        .filter(|v| !used.contains(v) && !rescaled.contains(v))
    {
        let d = depth.get(v).copied().unwrap_or(0);
        cost.rescales += 1;
        cost.seconds += table.op_seconds(&CtOp::Rescale { x: *v }, level_at(d), false);
    }
    cost
}
