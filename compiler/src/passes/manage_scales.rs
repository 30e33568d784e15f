//! `manage-scales`: waterline rescaling, level assignment and bootstrap placement, by a {level, scale}
//! simulation over the unmanaged plan (the EVA / Lattigo-simulator approach).
//!
//! - Waterline: every fresh value has scale 2^log_default_scale (the waterline). A product is left at
//!   the doubled scale and rescaled lazily, only when it is next multiplied, added to a constant, added
//!   to a value at the waterline, bootstrapped or output; so a sum of products costs one rescale.
//!   Plaintext and scalar factors are encoded at the scale of the prime they will be divided by, so a
//!   rescale brings the value back exactly to the waterline.
//! - Levels: the circuit's multiplicative depth is counted first; without bootstrapping the inputs are
//!   encrypted at exactly that level (no level is carried uselessly) and a circuit deeper than the chain
//!   is refused, naming the node where depth runs out. Operands at different levels are aligned by
//!   dropping the higher one.
//! - Bootstrapping (when the parameters declare it): greedy. A value about to be multiplied with no
//!   level left to rescale the product is bootstrapped first; with several operands, each one low on
//!   levels is refreshed. This keeps the count minimal along a chain; `place_bootstraps` then searches
//!   forced refreshes at layer and stage boundaries, and the level the inputs are encrypted at (no
//!   higher than the first refresh needs), by predicted time.
//! - ReLU variants (`CompileState::relu_variants`): a CompG ReLU's last stage comes twice, fused with the
//!   product by `(M/2) u` and unfused; at its first instruction the schedule keeps the side that ends
//!   at the higher level there (`Schedule::fused_leaves_more`) and never emits the other.

use std::collections::{BTreeMap, HashMap, HashSet};

use fhec_ir::plan::period::PeriodTracker;
use fhec_ir::plan::{CtId, CtOp, Instr};

use super::bootstrap_inputs::{scale_bootstrap_inputs, BOUND_FRAMES};
use crate::bootstrap_cost::{choose_slots, sparse_savings, RUNTIME_RUNS_SPARSE};
use crate::cost::{instrs_seconds, CostTable};
use crate::state::{PlacementSummary, ReluVariant};

use crate::error::CompileError;
use crate::pass::Pass;
use crate::state::CompileState;

#[derive(Debug)]
pub struct ManageScales;

#[derive(Clone, Copy, Debug)]
struct M {
    id: CtId,
    level: u32,
    scale: f64,
}

const EPS: f64 = 1e-6;

struct Emitter<'a> {
    out: Vec<Instr>,
    next: u32,
    log_q: &'a [u32],
    delta: f64,
    rescaled: HashMap<CtId, M>,
    dropped: HashMap<(CtId, u32), M>,
    booted: HashMap<CtId, M>,
    /// Hinted (unmanaged) values refreshed at their hint.
    refreshed_hints: HashSet<CtId>,
    bootstrap: Option<fhec_ir::plan::BootstrapSpec>,
    node: Option<u32>,
    node_name: String,
    needed: u32,
    available: u32,
    /// The proven slot period of every emitted value (`fhec_ir::plan::period`).
    periods: PeriodTracker,
    /// The plan's slot count and ring degree (log2).
    slots: usize,
    log_n: u32,
    /// The slot count chosen for each sparse-slot bootstrap (by its output value).
    sparse_slots: BTreeMap<CtId, usize>,
}

impl Emitter<'_> {
    fn emit(&mut self, op: CtOp, level: u32, scale: f64) -> M {
        let id = CtId(self.next);
        self.next += 1;
        // Every operand was emitted before (the emitter only refers to its own values), so this
        // cannot fail; a value it could not place just gets the whole vector as its period.
        if self.periods.record(self.out.len(), id, &op).is_err() {
            debug_assert!(false, "{} of {id} refers to an unemitted value", op.name());
        }
        self.out.push(Instr {
            out: id,
            op,
            level,
            log_scale: scale,
            node: self.node,
            free_after: Vec::new(),
        });
        M { id, level, scale }
    }

    fn depth_error(&self) -> CompileError {
        CompileError::DepthExhausted {
            node: self.node_name.clone(),
            needed: self.needed,
            available: self.available,
        }
    }

    fn rescale(&mut self, m: M) -> Result<M, CompileError> {
        if m.scale <= self.delta + 0.5 {
            return Ok(m);
        }
        if let Some(r) = self.rescaled.get(&m.id) {
            return Ok(*r);
        }
        if m.level == 0 {
            return Err(self.depth_error());
        }
        let q = f64::from(self.log_q[m.level as usize]);
        let r = self.emit(CtOp::Rescale { x: m.id }, m.level - 1, m.scale - q);
        self.rescaled.insert(m.id, r);
        Ok(r)
    }

    fn drop_to(&mut self, m: M, level: u32) -> M {
        if m.level <= level {
            return m;
        }
        if let Some(d) = self.dropped.get(&(m.id, level)) {
            return *d;
        }
        let d = self.emit(
            CtOp::DropLevel {
                x: m.id,
                levels: m.level - level,
            },
            level,
            m.scale,
        );
        self.dropped.insert((m.id, level), d);
        d
    }

    fn boot(&mut self, m: M) -> Result<M, CompileError> {
        let Some(spec) = self.bootstrap.clone() else {
            return Err(self.depth_error());
        };
        if let Some(b) = self.booted.get(&m.id) {
            return Ok(*b);
        }
        if m.level < spec.min_input_level {
            return Err(self.depth_error());
        }
        // A value repeating every p slots is refreshed by the circuit of the smallest offered slot
        // count p divides (`bootstrap_cost`), when that is below the plan's.
        let period = self.periods.get(m.id).unwrap_or(self.slots);
        let slots = choose_slots(period, self.slots, self.log_n).filter(|_| RUNTIME_RUNS_SPARSE);
        let b = self.emit(
            CtOp::bootstrap_over(m.id, slots),
            spec.output_level,
            self.delta,
        );
        if let Some(n) = slots {
            self.sparse_slots.insert(b.id, n);
        }
        self.booted.insert(m.id, b);
        Ok(b)
    }

    /// The lowest level a multiplication operand may have (one level to rescale the product, plus what
    /// a later bootstrap needs).
    fn min_mul_level(&self) -> u32 {
        1 + self.bootstrap.as_ref().map_or(0, |s| s.min_input_level)
    }

    fn mul_operand(&mut self, m: M) -> Result<M, CompileError> {
        let m = self.rescale(m)?;
        if m.level < self.min_mul_level() {
            return self.boot(m);
        }
        Ok(m)
    }
}

/// Multiplicative depth of every value of the unmanaged plan, and the first instruction reaching each
/// depth (for diagnostics).
fn depths(instrs: &[Instr]) -> (HashMap<CtId, u32>, Vec<usize>) {
    let mut d: HashMap<CtId, u32> = HashMap::new();
    let mut first_at: Vec<usize> = vec![0];
    for (k, ins) in instrs.iter().enumerate() {
        let base = ins
            .op
            .operands()
            .iter()
            .map(|v| d.get(v).copied().unwrap_or(0))
            .max()
            .unwrap_or(0);
        let here = match ins.op {
            CtOp::MulPlain { .. } | CtOp::MulConst { .. } | CtOp::MulCt { .. } => base + 1,
            _ => base,
        };
        while first_at.len() <= here as usize {
            first_at.push(k);
        }
        d.insert(ins.out, here);
    }
    (d, first_at)
}

/// One scheduling's emitter and each unmanaged value's managed counterpart.
type Scheduled<'a> = (Emitter<'a>, HashMap<CtId, M>);

/// The inputs of one scheduling of the unmanaged plan: the same for every placement tried.
struct Schedule<'a> {
    instrs: &'a [Instr],
    nodes: &'a [String],
    hints: &'a BTreeMap<CtId, u32>,
    log_q: &'a [u32],
    delta: f64,
    bootstrap: Option<fhec_ir::plan::BootstrapSpec>,
    input_level: u32,
    needed: u32,
    available: u32,
    /// A tracker over the plan's inputs and constants, cloned (empty) for each scheduling.
    periods: PeriodTracker,
    slots: usize,
    log_n: u32,
    variants: &'a [ReluVariant],
    /// Each instruction (by output id) of a ReLU variant: (variant, on the fused side).
    variant_of: HashMap<CtId, (usize, bool)>,
}

impl Schedule<'_> {
    /// The lowest input level a placement may try: enough for one product and a refresh after it.
    fn min_input_level(&self) -> u32 {
        1 + self.bootstrap.as_ref().map_or(0, |s| s.min_input_level)
    }
}

/// The instructions of each ReLU variant's two sides, by output id: the id ranges `lower` recorded,
/// plus the products `relinearize` moved to fresh ids (their relinearisation kept the original id).
fn variant_members(instrs: &[Instr], variants: &[ReluVariant]) -> HashMap<CtId, (usize, bool)> {
    let mut of = HashMap::new();
    let side = |id: CtId| {
        variants.iter().enumerate().find_map(|(k, v)| {
            if (v.fused.0..v.fused.1).contains(&id.0) {
                Some((k, true))
            } else if (v.unfused.0..v.unfused.1).contains(&id.0) {
                Some((k, false))
            } else {
                None
            }
        })
    };
    if variants.is_empty() {
        return of;
    }
    for ins in instrs {
        if let Some(tag) = side(ins.out) {
            of.insert(ins.out, tag);
            if let CtOp::Relinearize { x } = ins.op {
                of.insert(x, tag);
            }
        }
    }
    of
}

/// Refreshes hinted value `v` before its first use when its consumer needs more levels than are left
/// (or its group is forced); the hint is consumed.
fn apply_hint(
    em: &mut Emitter<'_>,
    cur: &mut HashMap<CtId, M>,
    hints: &mut BTreeMap<CtId, u32>,
    forced: &HashSet<CtId>,
    v: CtId,
) -> Result<(), CompileError> {
    let Some(spec) = em.bootstrap.clone() else {
        return Ok(());
    };
    let Some(need) = hints.remove(&v) else {
        return Ok(());
    };
    let Some(m) = cur.get(&v).copied() else {
        return Ok(());
    };
    let m = em.rescale(m)?;
    let short = need < spec.output_level && m.level < need + spec.min_input_level;
    if short || (forced.contains(&v) && m.level < spec.output_level) {
        let b = em.boot(m)?;
        em.refreshed_hints.insert(v);
        cur.insert(v, b);
    } else {
        cur.insert(v, m);
    }
    Ok(())
}

impl<'a> Schedule<'a> {
    /// Emits the managed instructions: the greedy schedule, plus a refresh at every hinted value in
    /// `forced` (unmanaged ids) that has used any level since its last refresh. Returns the emitter
    /// and each unmanaged value's managed counterpart.
    fn emit(
        &self,
        forced: &HashSet<CtId>,
    ) -> Result<(Emitter<'a>, HashMap<CtId, M>), CompileError> {
        self.emit_at(forced, self.input_level)
    }

    /// [`Self::emit`] with the inputs encrypted at `input_level` rather than the highest level.
    fn emit_at(
        &self,
        forced: &HashSet<CtId>,
        input_level: u32,
    ) -> Result<(Emitter<'a>, HashMap<CtId, M>), CompileError> {
        let delta = self.delta;
        let mut em = Emitter {
            out: Vec::with_capacity(self.instrs.len() * 2),
            next: 0,
            log_q: self.log_q,
            delta,
            rescaled: HashMap::new(),
            dropped: HashMap::new(),
            booted: HashMap::new(),
            refreshed_hints: HashSet::new(),
            bootstrap: self.bootstrap.clone(),
            node: None,
            node_name: String::new(),
            needed: self.needed,
            available: self.available,
            periods: self.periods.clone(),
            slots: self.slots,
            log_n: self.log_n,
            sparse_slots: BTreeMap::new(),
        };
        let mut cur: HashMap<CtId, M> = HashMap::with_capacity(self.instrs.len());
        let mut hints = self.hints.clone();
        // Per ReLU variant: whether its fused side is kept (decided at its first instruction).
        let mut keep_fused: HashMap<usize, bool> = HashMap::new();
        for ins in self.instrs {
            if let Some(&(k, fused_side)) = self.variant_of.get(&ins.out) {
                let keep = match keep_fused.get(&k) {
                    Some(&keep) => keep,
                    None => {
                        em.node = ins.node;
                        let keep =
                            self.fused_leaves_more(k, &mut em, &mut cur, &mut hints, forced)?;
                        keep_fused.insert(k, keep);
                        keep
                    }
                };
                if keep != fused_side {
                    continue;
                }
            }
            // Refresh a node's input before the node when its lowering needs more levels than are left
            // (only with bootstrapping; the hint is consumed at the first use).
            em.node = ins.node;
            for v in ins.op.operands() {
                apply_hint(&mut em, &mut cur, &mut hints, forced, v)?;
            }
            em.node = ins.node;
            em.node_name = ins
                .node
                .and_then(|n| self.nodes.get(n as usize))
                .cloned()
                .unwrap_or_default();
            let get = |v: CtId| {
                cur.get(&v).copied().ok_or(CompileError::Invalid {
                    what: "manage-scales".into(),
                    message: format!("{v} used before definition"),
                })
            };
            let m = match ins.op {
                CtOp::Input { input, ct } => em.emit(CtOp::Input { input, ct }, input_level, delta),
                CtOp::Rotate { x, steps, hoist } => {
                    // A hoisted group rotates one input many times: rescale it once first, rather than
                    // every rotated copy later.
                    let a = if hoist.is_some() {
                        em.rescale(get(x)?)?
                    } else {
                        get(x)?
                    };
                    em.emit(
                        CtOp::Rotate {
                            x: a.id,
                            steps,
                            hoist,
                        },
                        a.level,
                        a.scale,
                    )
                }
                CtOp::Conjugate { x } => {
                    let a = get(x)?;
                    em.emit(CtOp::Conjugate { x: a.id }, a.level, a.scale)
                }
                CtOp::Neg { x } => {
                    let a = get(x)?;
                    em.emit(CtOp::Neg { x: a.id }, a.level, a.scale)
                }
                CtOp::Relinearize { x } => {
                    let a = get(x)?;
                    em.emit(CtOp::Relinearize { x: a.id }, a.level, a.scale)
                }
                CtOp::AddPlain { x, c } => {
                    let a = em.rescale(get(x)?)?;
                    em.emit(CtOp::AddPlain { x: a.id, c }, a.level, a.scale)
                }
                CtOp::AddConst { x, value } => {
                    let a = em.rescale(get(x)?)?;
                    em.emit(CtOp::AddConst { x: a.id, value }, a.level, a.scale)
                }
                CtOp::Add { a, b } | CtOp::Sub { a, b } => {
                    let (mut ma, mut mb) = (get(a)?, get(b)?);
                    if (ma.scale - mb.scale).abs() > EPS {
                        ma = em.rescale(ma)?;
                        mb = em.rescale(mb)?;
                    }
                    if (ma.scale - mb.scale).abs() > EPS {
                        return Err(CompileError::ScaleMismatch {
                            node: em.node_name.clone(),
                            a: ma.scale,
                            b: mb.scale,
                        });
                    }
                    let level = ma.level.min(mb.level);
                    let (ma, mb) = (em.drop_to(ma, level), em.drop_to(mb, level));
                    let op = if matches!(ins.op, CtOp::Add { .. }) {
                        CtOp::Add { a: ma.id, b: mb.id }
                    } else {
                        CtOp::Sub { a: ma.id, b: mb.id }
                    };
                    em.emit(op, level, ma.scale)
                }
                CtOp::MulPlain { x, c, .. } => {
                    let a = em.mul_operand(get(x)?)?;
                    let pt = f64::from(em.log_q[a.level as usize]);
                    em.emit(
                        CtOp::MulPlain {
                            x: a.id,
                            c,
                            pt_log_scale: pt,
                        },
                        a.level,
                        a.scale + pt,
                    )
                }
                CtOp::MulConst { x, value, .. } => {
                    let a = em.mul_operand(get(x)?)?;
                    let pt = f64::from(em.log_q[a.level as usize]);
                    em.emit(
                        CtOp::MulConst {
                            x: a.id,
                            value,
                            pt_log_scale: pt,
                        },
                        a.level,
                        a.scale + pt,
                    )
                }
                CtOp::MulCt { a, b } => {
                    let mut ma = em.rescale(get(a)?)?;
                    let mut mb = em.rescale(get(b)?)?;
                    let min = em.min_mul_level();
                    if ma.level < min || mb.level < min {
                        // Refresh every operand that is low, so the product starts high.
                        let half = em.bootstrap.as_ref().map_or(0, |s| s.output_level / 2);
                        if ma.level < half.max(min) {
                            ma = em.boot(ma)?;
                        }
                        if mb.level < half.max(min) {
                            mb = em.boot(mb)?;
                        }
                    }
                    let level = ma.level.min(mb.level);
                    let (ma, mb) = (em.drop_to(ma, level), em.drop_to(mb, level));
                    em.emit(
                        CtOp::MulCt { a: ma.id, b: mb.id },
                        level,
                        ma.scale + mb.scale,
                    )
                }
                CtOp::Rescale { .. } | CtOp::DropLevel { .. } | CtOp::Bootstrap { .. } => {
                    return Err(CompileError::Invalid {
                        what: "manage-scales".into(),
                        message: format!(
                            "the plan already holds a {} (it is managed)",
                            ins.op.name()
                        ),
                    })
                }
            };
            cur.insert(ins.out, m);
            if let Some(&(k, false)) = self.variant_of.get(&ins.out) {
                if let Some(v) = self.variants.get(k).filter(|v| v.unfused_out == ins.out) {
                    cur.insert(v.fused_out, m);
                }
            }
        }
        Ok((em, cur))
    }

    /// Whether ReLU variant `k`'s fused last stage ends higher than its unfused twin, at the levels
    /// reached here: the fused stage's leaves multiply the last stage's input `x` by products of the
    /// ReLU input `u` by constants (one level below `u`), so it ends at `min(L_u - 1, L_x) - d`; the
    /// unfused one at `min(L_u - 1, L_x - d) - 1` (d the stage's depth). Fused wins when `u` is above
    /// `x`, which it is unless a refresh inside the ReLU lifted `x` over it; on a tie the unfused one
    /// is kept (fewer products). The last stage input's hint is applied first (its refresh, if due).
    fn fused_leaves_more(
        &self,
        k: usize,
        em: &mut Emitter<'_>,
        cur: &mut HashMap<CtId, M>,
        hints: &mut BTreeMap<CtId, u32>,
        forced: &HashSet<CtId>,
    ) -> Result<bool, CompileError> {
        let Some(v) = self.variants.get(k) else {
            return Ok(true);
        };
        apply_hint(em, cur, hints, forced, v.last_stage_input)?;
        let level =
            |m: Option<&M>| m.map(|m| i64::from(m.level) - i64::from(m.scale > self.delta + 0.5));
        let (Some(lu), Some(lx)) = (
            level(cur.get(&v.input)),
            level(cur.get(&v.last_stage_input)),
        ) else {
            return Ok(true);
        };
        let d = i64::from(v.last_stage_depth);
        let fused = (lu - 1).min(lx) - d;
        let unfused = (lu - 1).min(lx - d) - 1;
        Ok(fused > unfused)
    }
}

/// The level inputs start at with bootstrapping: as high as the chain's primes match the waterline.
/// Above that a bootstrapping chain holds the bootstrap's own (larger) primes, and a rescale by one of
/// them would leave a product below the waterline.
pub fn bootstrapping_input_level(params: &fhec_ir::ckks_params::CkksParamsLiteral) -> u32 {
    let available = u32::try_from(params.max_level()).unwrap_or(u32::MAX);
    (1..=available)
        .take_while(|&l| params.log_q.get(l as usize) == Some(&params.log_default_scale))
        .last()
        .unwrap_or(available)
}

/// Sweeps of the placement search (each tries every group once; the bundled models settle in 2).
const PLACEMENT_SWEEPS: usize = 3;

/// The hinted values grouped by (first consumer's node, unmanaged depth), in order of first use: the
/// ciphertexts of one tensor at one layer or stage boundary, which a placement refreshes together.
fn hint_groups(instrs: &[Instr], hints: &BTreeMap<CtId, u32>) -> Vec<Vec<CtId>> {
    let (depth, _) = depths(instrs);
    let mut index: HashMap<(Option<u32>, u32), usize> = HashMap::new();
    let mut groups: Vec<Vec<CtId>> = Vec::new();
    let mut seen: HashSet<CtId> = HashSet::new();
    for ins in instrs {
        for v in ins.op.operands() {
            if !hints.contains_key(&v) || !seen.insert(v) {
                continue;
            }
            let key = (ins.node, depth.get(&v).copied().unwrap_or(0));
            let k = *index.entry(key).or_insert_with(|| {
                groups.push(Vec::new());
                groups.len() - 1
            });
            groups[k].push(v);
        }
    }
    groups
}

/// The placement search's objective: the predicted seconds of the emitted instructions, each sparse-slot
/// bootstrap at its circuit's price (`bootstrap_cost`) rather than the full one's.
fn placement_seconds(table: &CostTable, em: &Emitter<'_>) -> f64 {
    // Priced as the plan will run them: all on the one sparse circuit of the largest count
    // (`share_one_sparse_circuit`).
    let largest = em.sparse_slots.values().copied().max().unwrap_or(0);
    let shared = std::iter::repeat_n(largest, em.sparse_slots.len());
    instrs_seconds(table, &em.out) - sparse_savings(table, shared)
}

fn bootstraps_in(instrs: &[Instr]) -> usize {
    instrs
        .iter()
        .filter(|i| matches!(i.op, CtOp::Bootstrap { .. }))
        .count()
}

/// Bootstrap placement by predicted time. The greedy schedule refreshes a value as late as possible,
/// which minimises the refreshes along a chain of equal width but not where the ciphertext count
/// changes: a refresh of 2 ciphertexts at the end of a ReLU may be replaced by an earlier one that
/// leaves the levels for the next layer, whose single output ciphertext is then refreshed instead.
/// The search (coordinate descent) tries, group by group in plan order, forcing a refresh at a hint
/// group the current placement does not refresh (the greedy rule then places the rest), keeps it when
/// the predicted seconds (`cost.rs`: a bootstrap plus every op at its level) drop, and sweeps again
/// until nothing improves. Each trial is one scheduling pass over the plan.
fn place_bootstraps<'a>(
    ctx: &Schedule<'a>,
    table: &CostTable,
) -> Result<(Scheduled<'a>, PlacementSummary), CompileError> {
    let groups = hint_groups(ctx.instrs, ctx.hints);
    let mut forced: HashSet<CtId> = HashSet::new();
    let mut input_level = ctx.input_level;
    let mut best = ctx.emit(&forced)?;
    let mut best_seconds = placement_seconds(table, &best.0);
    let mut summary = PlacementSummary {
        greedy_seconds: best_seconds,
        greedy_bootstraps: bootstraps_in(&best.0.out),
        seconds: best_seconds,
        bootstraps: 0,
        forced_groups: 0,
        groups: groups.len(),
        tried: 1,
        top_input_level: ctx.input_level,
        input_level,
    };
    for _ in 0..INPUT_LEVEL_ROUNDS {
        for _ in 0..PLACEMENT_SWEEPS {
            let mut improved = false;
            for group in &groups {
                if group.iter().all(|v| best.0.refreshed_hints.contains(v)) {
                    continue;
                }
                let mut trial = forced.clone();
                trial.extend(group.iter().copied());
                summary.tried += 1;
                // A placement that runs out of depth somewhere is not a candidate.
                let Ok(candidate) = ctx.emit_at(&trial, input_level) else {
                    continue;
                };
                let seconds = placement_seconds(table, &candidate.0);
                if seconds < best_seconds * (1.0 - 1e-9) {
                    best = candidate;
                    best_seconds = seconds;
                    forced = trial;
                    summary.forced_groups += 1;
                    improved = true;
                }
            }
            if !improved {
                break;
            }
        }
        // The input level: the highest one is what the greedy rule assumes, but where the first
        // refresh comes before the inputs' levels are used up (a ReLU stage that does not fit in
        // what is left), the levels above it are only carried, and every op before that refresh
        // (the first convolution, the first stages) pays for them. Each lower level is priced with
        // the placement found; a lower one is kept only when it is strictly cheaper.
        let mut lowered = false;
        for level in (ctx.min_input_level()..input_level).rev() {
            summary.tried += 1;
            let Ok(candidate) = ctx.emit_at(&forced, level) else {
                continue;
            };
            let seconds = placement_seconds(table, &candidate.0);
            if seconds < best_seconds * (1.0 - 1e-9) {
                best = candidate;
                best_seconds = seconds;
                input_level = level;
                lowered = true;
            }
        }
        if !lowered {
            break;
        }
    }
    summary.input_level = input_level;
    summary.seconds = best_seconds;
    summary.bootstraps = bootstraps_in(&best.0.out);
    Ok((best, summary))
}

/// Rounds of the placement search and the input level scan (the scan changes what the sweeps see;
/// the bundled models settle after one lowering).
const INPUT_LEVEL_ROUNDS: usize = 2;

impl Pass for ManageScales {
    fn name(&self) -> &'static str {
        "manage-scales"
    }
    fn doc(&self) -> &'static str {
        "waterline rescaling, level assignment and bootstrap placement by {level, scale} simulation"
    }
    fn run(&self, state: &mut CompileState) -> Result<(), CompileError> {
        if state.managed {
            return Ok(());
        }
        let plan = state.plan.as_mut().ok_or(CompileError::MissingState {
            pass: "manage-scales",
            what: "a plan",
            needs: "lower",
        })?;
        let params = plan.params.clone();
        let delta = f64::from(params.log_default_scale);
        let available = plan.max_level();
        let variant_of = variant_members(&plan.instrs, &state.relu_variants);
        // The circuit's depth with every ReLU's fused side (never the deeper one where the levels
        // are not cut by refreshes).
        let fused_only: Vec<Instr> = plan
            .instrs
            .iter()
            .filter(|i| !matches!(variant_of.get(&i.out), Some((_, false))))
            .cloned()
            .collect();
        let (depth, _) = depths(&fused_only);
        drop(fused_only);
        let (_, first_at) = depths(&plan.instrs);
        let needed = depth.values().copied().max().unwrap_or(0);
        state.depth_needed = Some(needed);
        let node_name = |k: usize| -> String {
            plan.instrs
                .get(k)
                .and_then(|i| i.node)
                .and_then(|n| plan.nodes.get(n as usize))
                .cloned()
                .unwrap_or_default()
        };
        if plan.bootstrap.is_none() && needed > available {
            let k = first_at.get(available as usize + 1).copied().unwrap_or(0);
            return Err(CompileError::DepthExhausted {
                node: node_name(k),
                needed,
                available,
            });
        }
        let instrs = std::mem::take(&mut plan.instrs);
        let input_level = if plan.bootstrap.is_some() {
            bootstrapping_input_level(&params)
        } else {
            needed
        };
        let ctx = Schedule {
            instrs: &instrs,
            nodes: &plan.nodes,
            hints: &state.level_hints,
            log_q: &params.log_q,
            delta,
            bootstrap: plan.bootstrap.clone(),
            input_level,
            needed,
            available,
            periods: PeriodTracker::new(&plan.inputs, &plan.constants, plan.slots),
            slots: plan.slots,
            log_n: params.log_n,
            variants: &state.relu_variants,
            variant_of,
        };
        let (mut em, cur) = match &plan.bootstrap {
            Some(_) => {
                let (scheduled, summary) = place_bootstraps(&ctx, &CostTable::new(&params))?;
                state.placement = Some(summary);
                scheduled
            }
            None => ctx.emit(&HashSet::new())?,
        };
        // Signatures: inputs at the input level; outputs brought down to the waterline.
        for sig in &mut plan.inputs {
            for c in &mut sig.cts {
                let m = cur.get(&c.value).copied().ok_or(CompileError::Invalid {
                    what: "input".into(),
                    message: "undefined".into(),
                })?;
                (c.value, c.level, c.log_scale) = (m.id, m.level, m.scale);
            }
        }
        for sig in &mut plan.outputs {
            for c in &mut sig.cts {
                let m = cur.get(&c.value).copied().ok_or(CompileError::Invalid {
                    what: "output".into(),
                    message: "undefined".into(),
                })?;
                em.node = None;
                em.node_name = sig.name.clone();
                let m = em.rescale(m)?;
                (c.value, c.level, c.log_scale) = (m.id, m.level, m.scale);
            }
        }
        for blk in &mut plan.blocks {
            for c in &mut blk.tensor.cts {
                if let Some(m) = cur.get(&c.value) {
                    (c.value, c.level, c.log_scale) = (m.id, m.level, m.scale);
                }
            }
        }
        for d in &mut plan.domains {
            if let Some(m) = cur.get(&d.value) {
                d.value = m.id;
            }
        }
        crate::bootstrap_cost::share_one_sparse_circuit(&mut em.out);
        plan.instrs = em.out;
        if plan.bootstrap.is_some() {
            let frames: Vec<Vec<Vec<f64>>> = state
                .calibration
                .iter()
                .take(BOUND_FRAMES)
                .map(|f| f.iter().map(|t| t.data.clone()).collect())
                .collect();
            state.bootstrap_inputs = Some(scale_bootstrap_inputs(
                plan,
                &frames,
                state.options.range_margin,
            )?);
        }
        state.managed = true;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use fhec_ir::plan::BootstrapSpec;

    /// Input, then two stages of 12 scalar products each, the second hinted to need 12 levels (as a
    /// lowering hints a ReLU stage's input), on a chain of 40-bit primes (levels 0..=17) refreshing to
    /// 14 from level 0.
    fn two_stage_chain() -> (Vec<Instr>, BTreeMap<CtId, u32>, Vec<u32>) {
        let ins = |out: u32, op: CtOp| Instr {
            out: CtId(out),
            op,
            level: 0,
            log_scale: 0.0,
            node: Some(0),
            free_after: Vec::new(),
        };
        let mut instrs = vec![ins(0, CtOp::Input { input: 0, ct: 0 })];
        for k in 1..=24u32 {
            instrs.push(ins(
                k,
                CtOp::MulConst {
                    x: CtId(k - 1),
                    value: 0.5,
                    pt_log_scale: 0.0,
                },
            ));
        }
        let hints = BTreeMap::from([(CtId(12), 12u32)]);
        (instrs, hints, vec![40; 18])
    }

    #[test]
    fn the_inputs_start_no_higher_than_the_first_refresh_needs() {
        let (instrs, hints, log_q) = two_stage_chain();
        let nodes = vec!["chain".to_string()];
        let params = fhec_ir::ckks_params::CkksParamsLiteral::preset("N16_L30").unwrap();
        let ctx = Schedule {
            instrs: &instrs,
            nodes: &nodes,
            hints: &hints,
            log_q: &log_q,
            delta: 40.0,
            bootstrap: Some(BootstrapSpec::new(14, 0, 1.0)),
            input_level: 17,
            needed: 24,
            available: 17,
            periods: PeriodTracker::new(&[], &[], 1 << 15),
            slots: 1 << 15,
            log_n: 16,
            variants: &[],
            variant_of: HashMap::new(),
        };
        let table = CostTable::new(&params);
        let top = ctx.emit(&HashSet::new()).unwrap();
        let ((em, _), summary) = place_bootstraps(&ctx, &table).unwrap();
        // At level 17 the first stage ends at 5 and the hint refreshes there, 5 levels unused. By
        // hand: from level L the first stage's products run at L..1 and the refresh comes at level 0
        // (L <= 12); the 12 - L products left of it and the second stage's 12 then fit the refresh's
        // 14 levels, one refresh in all, when 24 - L <= 14, i.e. L >= 10. Every scalar product is
        // cheaper a level lower, so 10 is the cheapest level with the one refresh.
        assert_eq!(bootstraps_in(&top.0.out), 1);
        assert_eq!(summary.top_input_level, 17);
        assert_eq!(summary.input_level, 10, "{summary:?}");
        assert_eq!(bootstraps_in(&em.out), 1);
        assert!(
            summary.seconds < placement_seconds(&table, &top.0),
            "{summary:?}"
        );
        let input = em.out.iter().find(|i| matches!(i.op, CtOp::Input { .. }));
        assert_eq!(input.map(|i| i.level), Some(10));
        // The refresh takes the value at level 0, and no product runs below level 1 (a rescale).
        let levels: HashMap<CtId, u32> = em.out.iter().map(|i| (i.out, i.level)).collect();
        for i in &em.out {
            match i.op {
                CtOp::Bootstrap { x, .. } => assert_eq!(levels[&x], 0),
                CtOp::MulConst { .. } => assert!(i.level >= 1, "{i:?}"),
                _ => {}
            }
        }
    }
}
