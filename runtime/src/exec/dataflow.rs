//! The dependency structure of a plan, for running independent instructions at the same time.
//!
//! A plan is a straight-line SSA program, so instruction `i` can run as soon as the instructions that
//! define its operands have run. Two refinements: a rotation in a hoist group waits for the group's first
//! rotation of the same value (which computes all of them with one key-switch decomposition), and a
//! value is freed only once the plan frees it (`free_after`) *and* every instruction that reads it has
//! run (out of order, a later reader can finish before an earlier one).

use std::collections::HashMap;

use fhec_ir::plan::{CtId, CtOp, Plan, PtId};

use crate::exec::fusion::Fusion;

/// Per-plan dependency facts, computed once by the executor.
#[derive(Debug)]
pub(crate) struct Dataflow {
    /// Per instruction, the earlier instructions it waits for.
    pub deps: Vec<Vec<usize>>,
    /// Per instruction, the later rotations of its hoist group it evaluates with it (empty unless it
    /// leads a group).
    pub followers: Vec<Vec<usize>>,
    /// Whether the instruction is a hoisted rotation whose result its group's leader computes.
    pub is_follower: Vec<bool>,
    /// Per value, how many operand slots of instructions read it (`reads`).
    pub uses: HashMap<CtId, usize>,
    /// Per constant, how many instructions encode it (`constants`).
    pub constant_uses: HashMap<PtId, usize>,
    /// Per instruction, the values it reads when it runs: its operands, except under fusion (a fused
    /// sum's members read nothing, its root every product's operand; a fused product's root reads
    /// the product's operands and the addend).
    pub reads: Vec<Vec<CtId>>,
    /// Per instruction, the constants it encodes (the same exception).
    pub constants: Vec<Vec<PtId>>,
    /// The fused multiply-accumulate trees (`exec::fusion`; none from `Dataflow::new`).
    pub fusion: Fusion,
    /// The most ciphertexts alive at once (values plus hoisted results) when the plan runs in order.
    pub sequential_peak: usize,
    /// Per instruction, the bytes its computation adds to the live ciphertexts: its result at the
    /// plan's level (three polynomials for an unrelinearised product), with a hoist leader's the
    /// results of its whole group (followers then only move them: 0).
    pub result_bytes: Vec<u64>,
    /// The most bytes of ciphertexts alive at once when the plan runs in order (the same counting).
    pub sequential_peak_bytes: u64,
    /// Every value is defined once. Out-of-order execution is sound only then; otherwise the executor
    /// runs the plan in order.
    pub single_assignment: bool,
}

impl Dataflow {
    /// Every instruction on its own.
    pub fn new(plan: &Plan) -> Self {
        Self::with(plan, Fusion::none(plan))
    }

    /// With the plan's multiply-accumulate trees fused, and its product chains if `products`
    /// (`Fusion::find`).
    pub fn fused(plan: &Plan, products: bool) -> Self {
        Self::with(plan, Fusion::find(plan, products))
    }

    fn with(plan: &Plan, fusion: Fusion) -> Self {
        let n = plan.instrs.len();
        let mut reads: Vec<Vec<CtId>> = Vec::with_capacity(n);
        let mut constants: Vec<Vec<PtId>> = Vec::with_capacity(n);
        for (index, ins) in plan.instrs.iter().enumerate() {
            if fusion.is_member(index) {
                reads.push(Vec::new());
                constants.push(Vec::new());
            } else if let Some(sum) = fusion.sum_at(index) {
                let leaves = sum.leaves.iter().map(|&l| &plan.instrs[l].op);
                reads.push(leaves.clone().flat_map(CtOp::operands).collect());
                constants.push(leaves.filter_map(CtOp::constant).collect());
            } else if let Some(p) = fusion.product_at(index) {
                // The product's operands and the addition's other operand.
                let mut r = plan.instrs[p.mul].op.operands();
                if let Some(a) = p.add {
                    let relinearised = plan.instrs[p.relin].out;
                    r.extend(
                        plan.instrs[a]
                            .op
                            .operands()
                            .into_iter()
                            .filter(|&v| v != relinearised),
                    );
                }
                reads.push(r);
                constants.push(Vec::new());
            } else {
                reads.push(ins.op.operands());
                constants.push(ins.op.constant().into_iter().collect());
            }
        }
        let mut deps = vec![Vec::new(); n];
        let mut followers = vec![Vec::new(); n];
        let mut is_follower = vec![false; n];
        let mut uses: HashMap<CtId, usize> = HashMap::new();
        let mut constant_uses: HashMap<PtId, usize> = HashMap::new();
        let mut def: HashMap<CtId, usize> = HashMap::new();
        let mut leader_of: HashMap<(u32, CtId), usize> = HashMap::new();
        let mut single_assignment = true;
        for (index, ins) in plan.instrs.iter().enumerate() {
            // Operands defined later (or never) get no dependency: the run then reports the plan as
            // malformed at this instruction, exactly as in order.
            let mut d: Vec<usize> = ins
                .op
                .operands()
                .into_iter()
                .filter_map(|v| def.get(&v).copied())
                .collect();
            if let CtOp::Rotate {
                x, hoist: Some(g), ..
            } = ins.op
            {
                match leader_of.get(&(g, x)) {
                    Some(&leader) => {
                        followers[leader].push(index);
                        is_follower[index] = true;
                        d.push(leader);
                    }
                    None => {
                        leader_of.insert((g, x), index);
                    }
                }
            }
            d.sort_unstable();
            d.dedup();
            deps[index] = d;
            for &v in &reads[index] {
                *uses.entry(v).or_default() += 1;
            }
            for &c in &constants[index] {
                *constant_uses.entry(c).or_default() += 1;
            }
            if def.insert(ins.out, index).is_some() {
                single_assignment = false;
            }
        }
        let ring_n = 1u64 << plan.params.log_n;
        let own_bytes: Vec<u64> = plan
            .instrs
            .iter()
            .enumerate()
            .map(|(index, ins)| {
                // A fused sum's members never hold a ciphertext.
                if fusion.is_member(index) {
                    return 0;
                }
                let polys = if matches!(ins.op, CtOp::MulCt { .. }) {
                    3
                } else {
                    2
                };
                polys * (u64::from(ins.level) + 1) * ring_n * 8
            })
            .collect();
        let result_bytes: Vec<u64> = (0..n)
            .map(|i| {
                if is_follower[i] {
                    0
                } else {
                    own_bytes[i] + followers[i].iter().map(|&j| own_bytes[j]).sum::<u64>()
                }
            })
            .collect();
        let (sequential_peak, sequential_peak_bytes) =
            sequential_peak(plan, &followers, &is_follower, &own_bytes, &fusion);
        Self {
            deps,
            followers,
            is_follower,
            uses,
            constant_uses,
            reads,
            constants,
            fusion,
            sequential_peak,
            result_bytes,
            sequential_peak_bytes,
            single_assignment,
        }
    }

    /// Instructions that only move a ciphertext (an input, or a rotation its hoist leader computed) or
    /// do nothing (a fused sum's member): they cost nothing and do not count against the batch width.
    pub fn is_move(&self, plan: &Plan, index: usize) -> bool {
        self.is_follower[index]
            || self.fusion.is_member(index)
            || matches!(plan.instrs[index].op, CtOp::Input { .. })
    }
}

/// Live ciphertexts of the in-order run, counted as the executor counts them: after each instruction's
/// result is stored and before its `free_after` values are dropped. Returns the count and the bytes.
fn sequential_peak(
    plan: &Plan,
    followers: &[Vec<usize>],
    is_follower: &[bool],
    own_bytes: &[u64],
    fusion: &Fusion,
) -> (usize, u64) {
    let mut live: HashMap<CtId, u64> = HashMap::new();
    let (mut live_bytes, mut hoisted, mut hoisted_bytes) = (0u64, 0usize, 0u64);
    let (mut peak, mut peak_bytes) = (0, 0);
    // A fused sum's (or product's) members free nothing themselves: their root reads what they free, so
    // it goes then.
    let mut deferred: HashMap<usize, Vec<CtId>> = HashMap::new();
    for (index, ins) in plan.instrs.iter().enumerate() {
        if is_follower[index] {
            hoisted = hoisted.saturating_sub(1);
            hoisted_bytes = hoisted_bytes.saturating_sub(own_bytes[index]);
        }
        hoisted += followers[index].len();
        hoisted_bytes += followers[index].iter().map(|&j| own_bytes[j]).sum::<u64>();
        // A fused sum's or product's members hold nothing.
        if let Some(root) = fusion.root_of(index) {
            deferred
                .entry(root)
                .or_default()
                .extend(ins.free_after.iter().copied());
            continue;
        }
        {
            if let Some(old) = live.insert(ins.out, own_bytes[index]) {
                live_bytes -= old;
            }
            live_bytes += own_bytes[index];
            peak = peak.max(live.len() + hoisted);
            peak_bytes = peak_bytes.max(live_bytes + hoisted_bytes);
        }
        let later = deferred.remove(&index).unwrap_or_default();
        for v in ins.free_after.iter().chain(&later) {
            if let Some(b) = live.remove(v) {
                live_bytes -= b;
            }
        }
    }
    (peak, peak_bytes)
}
